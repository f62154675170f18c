//! The merge plan and its execution, and the streaming of stored checkpoints.
//!
//! A plan is made under the codebook's lock (selection, manifests, pins on every chunk it will
//! read) and then runs without it, chunk by chunk: where all inputs share a chunk (a frozen
//! tensor) the chunk is sent as it is and no arithmetic runs; elsewhere the K chunks are read,
//! merged by `math::merge` and sent. Memory is a few chunks, whatever the model size.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use bytes::Bytes;
use serde::Deserialize;

use super::config::{validate_density, validate_scale, MethodName, WeightsKind};
use super::glob::glob_match;
use super::query::{select_in, SelectRequest, Selected, WeightsSpec};
use super::records::Manifest;
use super::{load_json_chunk, Error, Pins, Result, Service};
use crate::math::dtype::FloatDtype;
use crate::math::leverage::Normalization;
use crate::math::merge::{merge_chunk, Method, TrimFinder, TrimState};
use crate::safetensors::build_header;
use crate::store::ChunkId;

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MergeRequest {
    pub strategy: Option<String>,
    pub k: Option<usize>,
    pub seed: Option<u64>,
    pub seqs: Option<Vec<u64>>,
    pub weights: Option<WeightsSpec>,
    pub lambda: Option<f64>,
    pub normalization: Option<Normalization>,
    pub center: Option<bool>,
    pub method: Option<String>,
    pub renormalize: Option<bool>,
    pub density: Option<f64>,
    pub scale: Option<f64>,
    pub tensors: Option<Vec<String>>,
}

impl MergeRequest {
    fn selection(&self) -> SelectRequest {
        SelectRequest {
            strategy: self.strategy.clone(),
            k: self.k,
            seed: self.seed,
            seqs: self.seqs.clone(),
            weights: self.weights.clone(),
            lambda: self.lambda,
            normalization: self.normalization,
            center: self.center,
        }
    }
}

/// Bytes to send in order: literal bytes or a stored chunk.
enum Part {
    Inline(Bytes),
    Chunk(ChunkId),
}

/// A stored checkpoint ready to stream (entries' and the base's downloads).
pub struct CheckpointStream {
    pub content_length: u64,
    parts: Vec<Part>,
    svc: Arc<Service>,
    _pins: Pins,
}

impl CheckpointStream {
    fn of(svc: &Arc<Service>, manifest: &Manifest) -> CheckpointStream {
        let mut pins = svc.pins();
        let mut parts = vec![
            Part::Inline(Bytes::copy_from_slice(&manifest.header_bytes.to_le_bytes())),
            Part::Chunk(manifest.header),
        ];
        let mut ids = vec![manifest.header];
        for t in &manifest.tensors {
            for c in &t.chunks {
                parts.push(Part::Chunk(*c));
                ids.push(*c);
            }
        }
        pins.extend(&ids);
        CheckpointStream {
            content_length: manifest.logical_bytes(),
            parts,
            svc: svc.clone(),
            _pins: pins,
        }
    }

    /// Sends the file piece by piece; stops early (Ok) when `emit` says the client is gone.
    pub fn run(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        for p in &self.parts {
            let b = match p {
                Part::Inline(b) => b.clone(),
                Part::Chunk(id) => Bytes::from(self.svc.chunks().get(id)?),
            };
            if !emit(b) {
                return Ok(());
            }
        }
        Ok(())
    }
}

impl Service {
    pub fn checkpoint(self: &Arc<Self>, name: &str, seq: u64) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let entry = state.entry(name, seq)?;
        let manifest: Manifest = load_json_chunk(self.chunks(), &entry.manifest, "manifest")?;
        Ok(CheckpointStream::of(self, &manifest))
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let id = state
            .record
            .base
            .ok_or_else(|| Error::BaseNotFound(name.to_string()))?;
        let manifest: Manifest = load_json_chunk(self.chunks(), &id, "manifest")?;
        Ok(CheckpointStream::of(self, &manifest))
    }

    pub fn plan_merge(self: &Arc<Self>, name: &str, req: &MergeRequest) -> Result<MergeJob> {
        let cb = self.codebook(name)?;
        let mut state = cb.lock();
        let c = state.record.config.clone();
        let method_name = match &req.method {
            None => c.method,
            Some(m) => MethodName::parse(m).ok_or_else(|| {
                Error::UnsupportedMethod(format!(
                    "unknown method `{m}`; use sign_consistent, ties or linear"
                ))
            })?,
        };
        let renormalize = req
            .renormalize
            .or(c.renormalize)
            .unwrap_or(method_name.default_renormalize());
        let density = req.density.unwrap_or(c.density);
        validate_density(density).map_err(Error::InvalidParameter)?;
        let scale = req.scale.unwrap_or(c.scale);
        validate_scale(scale).map_err(Error::InvalidParameter)?;
        let method = match method_name {
            MethodName::SignConsistent => Method::SignConsistent { renormalize },
            MethodName::Linear => Method::Linear,
            MethodName::Ties => Method::Ties {
                density,
                scale,
                renormalize,
            },
        };
        if method_name == MethodName::Ties && state.record.base.is_none() {
            return Err(Error::BaseRequired(name.to_string()));
        }
        let mut sel_req = req.selection();
        if sel_req.weights.is_none()
            && sel_req.strategy.as_deref().unwrap_or("leverage") == "leverage"
        {
            sel_req.weights = Some(WeightsSpec::Kind(c.weights));
        }
        let selected = select_in(&mut state, name, &sel_req)?;
        let mut inputs = Vec::with_capacity(selected.len());
        for s in &selected {
            let e = state.entry(name, s.seq)?;
            inputs.push(load_json_chunk::<Manifest>(
                self.chunks(),
                &e.manifest,
                "manifest",
            )?);
        }
        let base = match (method_name, state.record.base) {
            (MethodName::Ties, Some(id)) => {
                Some(load_json_chunk::<Manifest>(self.chunks(), &id, "manifest")?)
            }
            _ => None,
        };
        let schema = state
            .schema
            .clone()
            .ok_or_else(|| Error::Empty(name.to_string()))?;
        drop(state);
        let _ = WeightsKind::Uniform;

        // Which tensors, in the schema's order, and where their chunks are.
        let patterns = req.tensors.clone().unwrap_or_default();
        let index = |m: &Manifest| -> HashMap<String, Vec<ChunkId>> {
            m.tensors
                .iter()
                .map(|t| (t.info.name.clone(), t.chunks.clone()))
                .collect()
        };
        let input_idx: Vec<_> = inputs.iter().map(index).collect();
        let base_idx = base.as_ref().map(index);
        let mut plan = Vec::new();
        let mut copied = Vec::new();
        let mut pins = self.pins();
        for t in &schema.tensors {
            if !patterns.is_empty() && !patterns.iter().any(|p| glob_match(p, &t.name)) {
                continue;
            }
            let float = FloatDtype::from_safetensors_name(&t.dtype);
            let chunks: Vec<Vec<ChunkId>> = input_idx
                .iter()
                .map(|m| {
                    m.get(&t.name).cloned().ok_or_else(|| {
                        Error::Internal(format!("manifest lacks tensor `{}`", t.name))
                    })
                })
                .collect::<Result<_>>()?;
            let base_chunks =
                match (&base_idx, float) {
                    (Some(b), Some(_)) => Some(b.get(&t.name).cloned().ok_or_else(|| {
                        Error::Internal(format!("base lacks tensor `{}`", t.name))
                    })?),
                    _ => None,
                };
            if float.is_none() {
                copied.push(t.name.clone());
                pins.extend(&chunks[0]);
            } else {
                for c in &chunks {
                    pins.extend(c);
                }
                if let Some(b) = &base_chunks {
                    pins.extend(b);
                }
            }
            plan.push(TensorPlan {
                name: t.name.clone(),
                dtype: t.dtype.clone(),
                shape: t.shape.clone(),
                float,
                chunks,
                base: base_chunks,
            });
        }
        if plan.is_empty() {
            return Err(Error::InvalidParameter(format!(
                "no tensor matches `tensors` = {patterns:?}"
            )));
        }

        let mut meta = BTreeMap::new();
        let seqs: Vec<u64> = selected.iter().map(|s| s.seq).collect();
        let weights: Vec<f64> = selected.iter().map(|s| s.weight).collect();
        meta.insert(
            "codemerge.selected".to_string(),
            serde_json::to_string(&seqs).unwrap_or_default(),
        );
        meta.insert(
            "codemerge.weights".to_string(),
            serde_json::to_string(&weights).unwrap_or_default(),
        );
        meta.insert(
            "codemerge.method".to_string(),
            method_name.as_str().to_string(),
        );
        meta.insert(
            "codemerge.copied".to_string(),
            serde_json::to_string(&copied).unwrap_or_default(),
        );
        let layout: Vec<(String, String, Vec<u64>)> = plan
            .iter()
            .map(|t| (t.name.clone(), t.dtype.clone(), t.shape.clone()))
            .collect();
        let (prefix, infos) =
            build_header(&layout, Some(&meta)).map_err(|e| Error::Internal(e.to_string()))?;
        let content_length = prefix.len() as u64 + infos.iter().map(|i| i.nbytes()).sum::<u64>();
        Ok(MergeJob {
            svc: self.clone(),
            _pins: pins,
            selected,
            method_name,
            method,
            prefix,
            plan,
            content_length,
        })
    }
}

struct TensorPlan {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    float: Option<FloatDtype>,
    /// Per selected input, in selection order.
    chunks: Vec<Vec<ChunkId>>,
    base: Option<Vec<ChunkId>>,
}

pub struct MergeJob {
    svc: Arc<Service>,
    _pins: Pins,
    pub selected: Vec<Selected>,
    pub method_name: MethodName,
    method: Method,
    prefix: Vec<u8>,
    plan: Vec<TensorPlan>,
    pub content_length: u64,
}

impl MergeJob {
    /// Produces the merged safetensors file in order; stops early (Ok) when `emit` says the
    /// client is gone.
    pub fn run(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        let chunks = self.svc.chunks();
        if !emit(Bytes::from(self.prefix.clone())) {
            return Ok(());
        }
        let weights: Vec<f64> = self.selected.iter().map(|s| s.weight).collect();
        let is_ties = matches!(self.method, Method::Ties { .. });
        for t in &self.plan {
            let Some(dtype) = t.float else {
                for id in &t.chunks[0] {
                    if !emit(Bytes::from(chunks.get(id)?)) {
                        return Ok(());
                    }
                }
                continue;
            };
            let n_chunks = t.chunks[0].len();
            let mut trims: Option<Vec<TrimState>> = None;
            if let Method::Ties { density, .. } = self.method {
                let base = t
                    .base
                    .as_ref()
                    .ok_or_else(|| Error::Internal("ties without base chunks".into()))?;
                let numel: u64 = t.shape.iter().product();
                let mut states = Vec::with_capacity(t.chunks.len());
                for input in &t.chunks {
                    let mut finder = TrimFinder::new(dtype, numel, density)?;
                    while finder.pass_needed() {
                        for (j, id) in input.iter().enumerate() {
                            finder.feed(&chunks.get(id)?, &chunks.get(&base[j])?)?;
                        }
                        finder.end_pass()?;
                    }
                    states.push(finder.finish()?);
                }
                trims = Some(states);
            }
            for j in 0..n_chunks {
                let first = t.chunks[0][j];
                let all_same = t.chunks.iter().all(|c| c[j] == first);
                // The bit-identical rule at chunk granularity: no arithmetic for frozen tensors.
                // For ties an unchanged chunk equals the base chunk: merged = base exactly.
                let shortcut = if is_ties {
                    let b = t.base.as_ref().map(|b| b[j]);
                    (all_same && Some(first) == b).then_some(first)
                } else {
                    all_same.then_some(first)
                };
                let out = match shortcut {
                    Some(id) => chunks.get(&id)?,
                    None => {
                        let bufs: Vec<Vec<u8>> = t
                            .chunks
                            .iter()
                            .map(|c| chunks.get(&c[j]))
                            .collect::<std::result::Result<_, _>>()?;
                        let refs: Vec<&[u8]> = bufs.iter().map(|b| b.as_slice()).collect();
                        let base_buf = match &t.base {
                            Some(b) if is_ties => Some(chunks.get(&b[j])?),
                            _ => None,
                        };
                        let mut out = vec![0u8; refs[0].len()];
                        merge_chunk(
                            dtype,
                            &self.method,
                            &refs,
                            &weights,
                            base_buf.as_deref(),
                            trims.as_deref_mut(),
                            &mut out,
                        )
                        .map_err(|e| {
                            Error::Internal(format!("merging tensor `{}`: {e}", t.name))
                        })?;
                        out
                    }
                };
                if !emit(Bytes::from(out)) {
                    return Ok(());
                }
            }
        }
        Ok(())
    }
}
