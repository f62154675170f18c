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

use super::config::{validate_density, validate_scale, MethodName};
use super::glob::glob_match;
use super::query::{select_in, SelectRequest, Selected, WeightsSpec};
use super::records::Manifest;
use super::{load_json_chunk, Error, Pins, Result, Service, CHUNK_BYTES};
use crate::math::dtype::FloatDtype;
use crate::math::leverage::Normalization;
use crate::math::merge::{merge_chunk, Method, TrimFinder, TrimState};
use crate::safetensors::build_header;
use crate::store::ChunkId;

/// A selection (the fields of [`SelectRequest`], repeated: serde's `flatten` cannot be combined
/// with `deny_unknown_fields`, and a typo must be a 422, not silently ignored) plus the method.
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

/// Bytes of a download read and checked before its answer starts (see
/// [`CheckpointStream::prefetch`]).
const PREFETCH_BYTES: usize = 8 << 20;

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

    /// Reads (and hash-checks) the chunks of the first `max_bytes` now, so that a corrupted or
    /// missing chunk there is an error answer (500 `data_corrupted`) instead of a 200 cut off
    /// after its headers. Small checkpoints are thus checked whole before the answer starts.
    pub fn prefetch(&mut self, max_bytes: usize) -> Result<()> {
        let mut read = 0usize;
        for p in self.parts.iter_mut() {
            if read >= max_bytes {
                break;
            }
            if let Part::Chunk(id) = p {
                let b = Bytes::from(self.svc.chunks().get(id)?);
                read += b.len();
                *p = Part::Inline(b);
            }
        }
        Ok(())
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
        let mut stream = CheckpointStream::of(self, &manifest);
        drop(state);
        stream.prefetch(PREFETCH_BYTES)?;
        Ok(stream)
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let id = state
            .record
            .base
            .ok_or_else(|| Error::BaseNotFound(name.to_string()))?;
        let manifest: Manifest = load_json_chunk(self.chunks(), &id, "manifest")?;
        let mut stream = CheckpointStream::of(self, &manifest);
        drop(state);
        stream.prefetch(PREFETCH_BYTES)?;
        Ok(stream)
    }

    pub fn plan_merge(self: &Arc<Self>, name: &str, req: &MergeRequest) -> Result<MergeJob> {
        let cb = self.codebook(name)?;
        let mut state = self.lock_resident(&cb)?;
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
        // Pin every chunk the merge may read before the lock goes: a delete or an eviction
        // committed after this point must not take a file out from under the stream.
        let mut pins = self.pins();
        for (s, m) in selected.iter().zip(&inputs) {
            pins.extend(&m.chunk_set(state.entry(name, s.seq)?.manifest));
        }
        if let (Some(b), Some(id)) = (&base, state.record.base) {
            pins.extend(&b.chunk_set(id));
        }
        drop(state);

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
        let cache_key = {
            let mut h = blake3::Hasher::new();
            h.update(b"codemerge merge v1\0");
            for (s, m) in selected.iter().zip(&inputs) {
                h.update(&s.seq.to_le_bytes());
                h.update(&s.weight.to_bits().to_le_bytes());
                h.update(m.header.0.as_slice());
                for t in &m.tensors {
                    for c in &t.chunks {
                        h.update(&c.0);
                    }
                }
            }
            if let Some(b) = &base {
                for t in &b.tensors {
                    for c in &t.chunks {
                        h.update(&c.0);
                    }
                }
            }
            h.update(format!("{method:?}").as_bytes());
            h.update(&prefix);
            h.finalize().to_hex().to_string()
        };
        let cached = self.cache.get(&cache_key);
        Ok(MergeJob {
            cache_key,
            cached,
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
    /// What determines the output: the inputs' chunks in selection order, weights, method and
    /// its parameters, the base's chunks, and the output header.
    cache_key: String,
    /// A complete earlier output for the same key.
    cached: Option<std::fs::File>,
    _pins: Pins,
    pub selected: Vec<Selected>,
    pub method_name: MethodName,
    method: Method,
    prefix: Vec<u8>,
    plan: Vec<TensorPlan>,
    pub content_length: u64,
}

/// Streams a cached output file, checking that it still has the expected length.
fn stream_file(
    mut file: std::fs::File,
    len: u64,
    emit: &mut dyn FnMut(Bytes) -> bool,
) -> Result<()> {
    use std::io::Read;
    let mut left = len;
    while left > 0 {
        let mut buf = vec![0u8; (left as usize).min(CHUNK_BYTES)];
        file.read_exact(&mut buf).map_err(|e| {
            Error::Store(crate::store::StoreError::from_io(
                "reading the merge cache",
                e,
            ))
        })?;
        left -= buf.len() as u64;
        if !emit(Bytes::from(buf)) {
            break;
        }
    }
    Ok(())
}

/// One output chunk's inputs, read (and hash-verified) ahead of the arithmetic.
enum Task {
    /// Every input is this chunk: it is the output (the bit-identical rule, no arithmetic).
    Same(Vec<u8>),
    /// The K inputs (and the base, for ties) of one chunk of tensor `tensor`.
    Merge {
        tensor: usize,
        inputs: Vec<Vec<u8>>,
        base: Option<Vec<u8>>,
    },
    /// The trim states of tensor `tensor` (ties with density < 1), before its chunks.
    Trims { states: Vec<TrimState> },
}

/// Bytes of read-ahead between the reader thread and the arithmetic.
const READ_AHEAD_BYTES: usize = 48 << 20;

impl MergeJob {
    /// Produces the merged safetensors file in order; stops early (Ok) when `emit` says the
    /// client is gone.
    ///
    /// Two stages: a reader thread reads and verifies the K chunks of the next output chunks
    /// (and runs the trim passes of `ties`), while this thread merges the current one, split
    /// across the cores when no trim state orders the elements.
    pub fn run(mut self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        if let Some(file) = self.cached.take() {
            return stream_file(file, self.content_length, emit);
        }
        let svc = self.svc.clone();
        let mut writer = svc.cache.writer(&self.cache_key, self.content_length);
        let mut tee = |b: Bytes| {
            if let Some(w) = &mut writer {
                w.write(&b);
            }
            emit(b)
        };
        let complete = self.compute(&mut tee)?;
        if let (true, Some(w)) = (complete, writer) {
            w.finish();
        }
        Ok(())
    }

    /// The merge itself; Ok(false) when the client went away before the end.
    fn compute(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<bool> {
        if !emit(Bytes::from(self.prefix.clone())) {
            return Ok(false);
        }
        let weights: Vec<f64> = self.selected.iter().map(|s| s.weight).collect();
        let task_bytes = (self.selected.len() + 1) * CHUNK_BYTES;
        let depth = (READ_AHEAD_BYTES / task_bytes).clamp(1, 4);
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Task>>(depth);
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8);
        std::thread::scope(|scope| {
            let reader = scope.spawn(|| {
                let r = self.read_tasks(&tx);
                if let Err(e) = r {
                    let _ = tx.send(Err(e));
                }
                drop(tx);
            });
            let mut trims: Option<Vec<TrimState>> = None;
            let result = (|| -> Result<bool> {
                for task in rx.iter() {
                    let out = match task? {
                        Task::Same(bytes) => bytes,
                        Task::Trims { states } => {
                            trims = Some(states);
                            continue;
                        }
                        Task::Merge {
                            tensor,
                            inputs,
                            base,
                        } => {
                            let t = &self.plan[tensor];
                            let dtype = t.float.ok_or_else(|| {
                                Error::Internal("merge task for a copied tensor".into())
                            })?;
                            let refs: Vec<&[u8]> = inputs.iter().map(|b| b.as_slice()).collect();
                            let mut out = vec![0u8; refs[0].len()];
                            let split = if trims.is_some() { 1 } else { threads };
                            merge_parallel(
                                dtype,
                                &self.method,
                                &refs,
                                &weights,
                                base.as_deref(),
                                trims.as_deref_mut(),
                                &mut out,
                                split,
                            )
                            .map_err(|e| {
                                Error::Internal(format!("merging tensor `{}`: {e}", t.name))
                            })?;
                            out
                        }
                    };
                    if !emit(Bytes::from(out)) {
                        return Ok(false);
                    }
                }
                Ok(true)
            })();
            // Dropping the receiver stops the reader at its next send.
            drop(rx);
            let _ = reader.join();
            result
        })
    }

    /// The reader stage: every output chunk's inputs, in output order.
    fn read_tasks(&self, tx: &std::sync::mpsc::SyncSender<Result<Task>>) -> Result<()> {
        let chunks = self.svc.chunks();
        let is_ties = matches!(self.method, Method::Ties { .. });
        let send = |task: Task| tx.send(Ok(task)).is_ok();
        for (ti, t) in self.plan.iter().enumerate() {
            if t.float.is_none() {
                for id in &t.chunks[0] {
                    if !send(Task::Same(chunks.get(id)?)) {
                        return Ok(());
                    }
                }
                continue;
            }
            if let (Method::Ties { density, .. }, Some(dtype)) = (self.method, t.float) {
                if density < 1.0 {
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
                    if !send(Task::Trims { states }) {
                        return Ok(());
                    }
                }
            }
            for j in 0..t.chunks[0].len() {
                let first = t.chunks[0][j];
                let all_same = t.chunks.iter().all(|c| c[j] == first);
                // The bit-identical rule at chunk granularity: no arithmetic for frozen tensors.
                // For ties an unchanged chunk equals the base chunk: merged = base exactly.
                let base_id = t.base.as_ref().map(|b| b[j]);
                let same = if is_ties {
                    all_same && Some(first) == base_id
                } else {
                    all_same
                };
                let task = if same {
                    Task::Same(chunks.get(&first)?)
                } else {
                    let inputs = t
                        .chunks
                        .iter()
                        .map(|c| chunks.get(&c[j]))
                        .collect::<std::result::Result<Vec<_>, _>>()?;
                    let base = match base_id {
                        Some(b) if is_ties => Some(chunks.get(&b)?),
                        _ => None,
                    };
                    Task::Merge {
                        tensor: ti,
                        inputs,
                        base,
                    }
                };
                if !send(task) {
                    return Ok(());
                }
            }
        }
        Ok(())
    }
}

/// Merges one chunk on up to `split` threads, each taking a contiguous element range (the rules
/// are per element, so the halves are independent unless trim states order them: split = 1).
#[allow(clippy::too_many_arguments)]
fn merge_parallel(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    trims: Option<&mut [TrimState]>,
    out: &mut [u8],
    split: usize,
) -> std::result::Result<(), crate::math::MathError> {
    let size = dtype.size();
    let numel = out.len() / size;
    // Below ~64K elements a thread costs more than it saves.
    let parts = split.min(numel / 65_536).max(1);
    if parts == 1 {
        return merge_chunk(dtype, method, inputs, weights, base, trims, out);
    }
    let per = numel.div_ceil(parts) * size;
    std::thread::scope(|scope| {
        let mut handles = Vec::with_capacity(parts);
        for (p, out_part) in out.chunks_mut(per).enumerate() {
            let range = p * per..p * per + out_part.len();
            let ins: Vec<&[u8]> = inputs.iter().map(|i| &i[range.clone()]).collect();
            let b = base.map(|b| &b[range.clone()]);
            handles.push(
                scope.spawn(move || merge_chunk(dtype, method, &ins, weights, b, None, out_part)),
            );
        }
        handles.into_iter().try_for_each(|h| {
            h.join().unwrap_or(Err(crate::math::MathError::Protocol(
                "a merge thread panicked",
            )))
        })
    })
}
