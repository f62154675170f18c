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
use crate::math::merge::{key_bits, merge_chunk, Method, TrimState};
use crate::safetensors::build_header;
use crate::store::{Check, ChunkId, ChunkReader};

mod trim;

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
    pub trim: Option<String>,
    pub tensors: Option<Vec<String>>,
}

/// Where `ties` trims (request field `trim`): the floor(density * numel) largest |δ| of each
/// tensor (`tensor`, the default: mergekit's way), or of the checkpoint's merged float tensors
/// taken together (`model`: the TIES reference code's way, which flattens the model first).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrimScope {
    Tensor,
    Model,
}

impl TrimScope {
    fn parse(s: Option<&str>) -> Result<TrimScope> {
        match s {
            None | Some("tensor") => Ok(TrimScope::Tensor),
            Some("model") => Ok(TrimScope::Model),
            Some(other) => Err(Error::InvalidParameter(format!(
                "unknown trim `{other}`; use \"tensor\" (per tensor, the default) or \"model\" \
                 (one cut over all merged float tensors)"
            ))),
        }
    }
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
                let b = self.svc.verified_chunk(id)?;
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
                Part::Chunk(id) => self.svc.verified_chunk(id)?,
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
        let id = state.entry(name, seq)?.manifest;
        self.stream_manifest(state, id)
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let id = state
            .record
            .base
            .ok_or_else(|| Error::BaseNotFound(name.to_string()))?;
        self.stream_manifest(state, id)
    }

    /// The stored checkpoint of manifest `id`, pinned while `state` (the codebook's lock) is
    /// still held, its first bytes read and checked once the lock is released.
    fn stream_manifest(
        self: &Arc<Self>,
        state: std::sync::MutexGuard<'_, super::state::State>,
        id: ChunkId,
    ) -> Result<CheckpointStream> {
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
        let trim = TrimScope::parse(req.trim.as_deref())?;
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
        let mut manifest_ids = Vec::with_capacity(selected.len());
        for s in &selected {
            let id = state.entry(name, s.seq)?.manifest;
            inputs.push(load_json_chunk::<Manifest>(self.chunks(), &id, "manifest")?);
            manifest_ids.push(id);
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
        for (m, id) in inputs.iter().zip(&manifest_ids) {
            pins.extend(&m.chunk_set(*id));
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
        if trim == TrimScope::Model
            && matches!(method, Method::Ties { density, .. } if density < 1.0)
        {
            check_one_key_width(&plan)?;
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
            if matches!(method, Method::Ties { density, .. } if density < 1.0) {
                h.update(format!("{trim:?}").as_bytes());
            }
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
            trim,
            prefix,
            plan,
            content_length,
            buffers: Default::default(),
        })
    }
}

/// `trim: model` ranks the |δ| of every merged float tensor together, which needs one key
/// width: F64 magnitudes are not compared with F32/F16/BF16 ones.
fn check_one_key_width(plan: &[TensorPlan]) -> Result<()> {
    let mut floats = plan
        .iter()
        .filter_map(|t| t.float.map(|f| (t, key_bits(f))));
    let Some((first, bits)) = floats.next() else {
        return Ok(());
    };
    match floats.find(|(_, b)| *b != bits) {
        None => Ok(()),
        Some((other, _)) => Err(Error::InvalidParameter(format!(
            "trim \"model\" ranks all merged float tensors together, but F64 tensors cannot be \
             ranked with F32/F16/BF16 ones (`{}` is {}, `{}` is {}); use trim \"tensor\" or \
             restrict `tensors` to F64 or to the others",
            first.name, first.dtype, other.name, other.dtype
        ))),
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
    trim: TrimScope,
    prefix: Vec<u8>,
    plan: Vec<TensorPlan>,
    pub content_length: u64,
    /// Output chunk buffers, reused once sent.
    buffers: Arc<Buffers>,
}

/// Output chunk buffers of one merge, reused once the HTTP layer has sent them: a fresh 4 MiB
/// buffer costs a page fault and the zeroing of every page (on this kind of VM about as much
/// as merging into it). Holds at most [`Buffers::KEEP`] free buffers; dropped with the merge.
#[derive(Default)]
struct Buffers {
    free: std::sync::Mutex<Vec<Vec<u8>>>,
}

impl Buffers {
    /// About the buffers in flight with two workers: each one's [`AHEAD`] queue and the one it
    /// fills, the one being sent, and what the HTTP layer holds (at most 64 MiB kept free).
    const KEEP: usize = 16;

    /// A buffer of `len` bytes with unspecified contents (the caller writes all of them).
    fn take(&self, len: usize) -> Vec<u8> {
        let reused = self.free.lock().unwrap_or_else(|e| e.into_inner()).pop();
        let mut buf = reused.unwrap_or_default();
        if buf.len() != len {
            buf.clear();
            buf.resize(len, 0);
        }
        buf
    }

    /// `buf` as Bytes that come back here when the last reference is dropped.
    fn wrap(self: &Arc<Self>, buf: Vec<u8>) -> Bytes {
        struct Lent(Vec<u8>, std::sync::Weak<Buffers>);
        impl AsRef<[u8]> for Lent {
            fn as_ref(&self) -> &[u8] {
                &self.0
            }
        }
        impl Drop for Lent {
            fn drop(&mut self) {
                if let Some(pool) = self.1.upgrade() {
                    let mut free = pool.free.lock().unwrap_or_else(|e| e.into_inner());
                    if free.len() < Buffers::KEEP {
                        free.push(std::mem::take(&mut self.0));
                    }
                }
            }
        }
        Bytes::from_owner(Lent(buf, Arc::downgrade(self)))
    }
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

/// One output chunk, in output order.
#[derive(Clone, Copy, Debug)]
enum Piece {
    /// The first input's chunk is the output: a copied dtype, or every input is the same
    /// chunk (the bit-identical rule; for ties also the base's), so no arithmetic runs.
    Copy { tensor: usize, j: usize },
    /// Chunk `j` of float tensor `tensor` is merged.
    Merge { tensor: usize, j: usize },
}

/// Bytes of each input read at a time while merging a chunk: K + 1 pieces and the kernel's
/// blocks stay in the core's L2 cache, and the reads do not grow with K.
fn piece_bytes(inputs: usize) -> usize {
    let per = (1usize << 20) / (inputs + 1);
    // A multiple of 8 keeps every dtype's elements whole.
    per.clamp(16 << 10, 128 << 10) & !7
}

/// Tensors whose trimming passes run together (`ties`, density < 1, per tensor): fewer
/// barriers, and at most this many (group, input) histograms of 16 KiB per thread.
const TRIM_BATCH: usize = 16;

/// Pieces per worker whose chunks are asked for ahead of the one being merged (about
/// 2 x (K + 1) chunks of up to 4 MiB per worker on their way from the disk).
const PREFETCH_AHEAD: usize = 2;

/// Output chunks that each worker may have done ahead of the one being sent.
const AHEAD: usize = 2;

impl MergeJob {
    /// Produces the merged safetensors file in order; stops early (Ok) when `emit` says the
    /// client is gone.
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

    fn is_ties(&self) -> bool {
        matches!(self.method, Method::Ties { .. })
    }

    /// The output chunks of tensor `ti`, in order.
    fn pieces(&self, ti: usize) -> impl Iterator<Item = Piece> + '_ {
        let t = &self.plan[ti];
        (0..t.chunks[0].len()).map(move |j| {
            let first = t.chunks[0][j];
            let all_same = t.chunks.iter().all(|c| c[j] == first);
            // For ties an unchanged chunk must also be the base's: merged = base exactly.
            let same =
                all_same && (!self.is_ties() || t.base.as_ref().map(|b| b[j]) == Some(first));
            if t.float.is_none() || same {
                Piece::Copy { tensor: ti, j }
            } else {
                Piece::Merge { tensor: ti, j }
            }
        })
    }

    /// The merge itself; Ok(false) when the client went away before the end.
    ///
    /// Workers (one per core) take the output chunks in turn and each reads its chunk's K
    /// inputs piece by piece, verifying their hashes, and merges them; this thread sends the
    /// results in order. `ties` with density < 1 first finds the trimming cuts (per tensor, or
    /// once over the model) with passes that are parallel too.
    fn compute(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<bool> {
        if !emit(Bytes::from(self.prefix.clone())) {
            return Ok(false);
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8);
        let density = match self.method {
            Method::Ties { density, .. } if density < 1.0 => Some(density),
            _ => None,
        };
        let Some(density) = density else {
            let pieces: Vec<Piece> = (0..self.plan.len()).flat_map(|t| self.pieces(t)).collect();
            return self.run_pieces(&pieces, &HashMap::new(), threads, emit);
        };
        // Trimming per tensor runs the passes of up to TRIM_BATCH tensors at once, so the
        // threads meet at a barrier a few times per batch, not per tensor; `model` is one group.
        let tensors: Vec<usize> = (0..self.plan.len()).collect();
        let per = match self.trim {
            TrimScope::Model => tensors.len().max(1),
            TrimScope::Tensor => TRIM_BATCH,
        };
        let batches: Vec<Vec<Piece>> = tensors
            .chunks(per)
            .map(|ts| ts.iter().flat_map(|&t| self.pieces(t)).collect())
            .collect();
        // Trimming reads all of a batch before its merge starts: each batch's chunks are asked
        // for one batch ahead, so cold ones come from the disk while the one before is computed
        // (see `trim`, whose passes ask for nothing more).
        for &piece in batches.first().into_iter().flatten() {
            self.prefetch(piece);
        }
        for (b, batch) in batches.iter().enumerate() {
            for &piece in batches.get(b + 1).into_iter().flatten() {
                self.prefetch(piece);
            }
            let trims = self.trim_states(batch, density, threads)?;
            if !self.run_pieces(batch, &trims, threads, emit)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// Runs `pieces` on `threads` workers and emits their outputs in order. Worker w takes
    /// pieces w, w + threads, ... and is at most [`AHEAD`] outputs ahead of the sender, which
    /// bounds memory whatever the model size; when the sender stops (client gone, or an
    /// error), the workers stop at their next output.
    fn run_pieces(
        &self,
        pieces: &[Piece],
        trims: &HashMap<(usize, usize), Vec<TrimState>>,
        threads: usize,
        emit: &mut dyn FnMut(Bytes) -> bool,
    ) -> Result<bool> {
        let threads = threads.min(pieces.len()).max(1);
        let weights: Vec<f64> = self.selected.iter().map(|s| s.weight).collect();
        std::thread::scope(|scope| {
            let mut outputs = Vec::with_capacity(threads);
            for w in 0..threads {
                let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Bytes>>(AHEAD);
                outputs.push(rx);
                let weights = &weights;
                scope.spawn(move || {
                    for (i, piece) in pieces.iter().enumerate().skip(w).step_by(threads) {
                        // Chunks not in the page cache (a first merge after uploads, which
                        // bypass it) are read ahead while this piece is merged.
                        if let Some(next) = pieces.get(i + PREFETCH_AHEAD * threads) {
                            self.prefetch(*next);
                        }
                        let out = self.produce(*piece, trims, weights);
                        let failed = out.is_err();
                        if tx.send(out).is_err() || failed {
                            return;
                        }
                    }
                });
            }
            for i in 0..pieces.len() {
                let out = outputs[i % threads]
                    .recv()
                    .map_err(|_| Error::Internal("a merge worker stopped".into()))??;
                if !emit(out) {
                    return Ok(false);
                }
            }
            Ok(true)
        })
    }

    /// Asks the store to start reading what `piece` will read.
    fn prefetch(&self, piece: Piece) {
        let chunks = self.svc.chunks();
        match piece {
            Piece::Copy { tensor, j } => chunks.prefetch(&self.plan[tensor].chunks[0][j]),
            Piece::Merge { tensor, j } => {
                let t = &self.plan[tensor];
                for c in t.chunks.iter().chain(&t.base) {
                    chunks.prefetch(&c[j]);
                }
            }
        }
    }

    /// One output chunk.
    fn produce(
        &self,
        piece: Piece,
        trims: &HashMap<(usize, usize), Vec<TrimState>>,
        weights: &[f64],
    ) -> Result<Bytes> {
        let chunks = self.svc.chunks();
        let (ti, j) = match piece {
            Piece::Copy { tensor, j } => {
                return Ok(self.svc.verified_chunk(&self.plan[tensor].chunks[0][j])?);
            }
            Piece::Merge { tensor, j } => (tensor, j),
        };
        let t = &self.plan[ti];
        let dtype = t
            .float
            .ok_or_else(|| Error::Internal("merge of a copied tensor".into()))?;
        let mut readers = t
            .chunks
            .iter()
            .map(|c| ChunkReader::open(chunks, &c[j], Check::Recent(&self.svc.recent)))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        // Only ties plans carry the base's chunks.
        let mut base = match &t.base {
            Some(b) => Some(ChunkReader::open(
                chunks,
                &b[j],
                Check::Recent(&self.svc.recent),
            )?),
            None => None,
        };
        let len = readers[0].len();
        if readers.iter().chain(base.iter()).any(|r| r.len() != len) {
            return Err(Error::Internal(format!(
                "chunk {j} of tensor `{}` differs in length between the inputs",
                t.name
            )));
        }
        let piece = piece_bytes(readers.len()).min(len).max(1);
        let mut states = trims.get(&(ti, j)).cloned();
        let mut out = self.buffers.take(len);
        for off in (0..len).step_by(piece) {
            let n = piece.min(len - off);
            let ins = readers
                .iter_mut()
                .map(|r| r.piece(n))
                .collect::<std::result::Result<Vec<&[u8]>, _>>()?;
            let b = base.as_mut().map(|r| r.piece(n)).transpose()?;
            merge_chunk(
                dtype,
                &self.method,
                &ins,
                weights,
                b,
                states.as_deref_mut(),
                &mut out[off..off + n],
            )
            .map_err(|e| Error::Internal(format!("merging tensor `{}`: {e}", t.name)))?;
        }
        for r in readers.into_iter().chain(base) {
            r.finish()?;
        }
        Ok(self.buffers.wrap(out))
    }
}
