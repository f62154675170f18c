//! Running a [`MergeJob`]: the merged safetensors file, produced in order by one worker per
//! core (at most 8) and sent as it comes, or streamed from the merge cache when an earlier run
//! left the same output there.

use bytes::Bytes;

use super::{piece_bytes, MergeJob, Piece, Prepared, TrimScope};
use crate::codebook::{Error, Result, CHUNK_BYTES};
use crate::math::merge::{merge_chunk, ChunkState, Method, SceChunk};
use crate::store::{Check, ChunkReader, StoreError};

/// Tensors whose passes run together (magnitude cuts per tensor, DARE's and DELLA's norms): fewer
/// barriers, and at most this many (tensor, input) histograms of 16 KiB (trimming) or norms of
/// 16 KiB (DARE; 256 KiB for F64) per thread.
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

    /// The output chunks of tensor `ti`, in order.
    fn pieces(&self, ti: usize) -> impl Iterator<Item = Piece> + '_ {
        let t = &self.plan[ti];
        // A geometric merge combines whole tensors: only an unchanged tensor is copied.
        let geometric = matches!(self.method, Method::Geometric(_));
        let unchanged = geometric && self.tensor_unchanged(ti);
        (0..t.chunks[0].len()).map(move |j| {
            if geometric {
                return if t.float.is_none() || unchanged {
                    Piece::Copy { tensor: ti, j }
                } else {
                    Piece::Merge { tensor: ti, j }
                };
            }
            let first = t.chunks[0][j];
            let all_same = t.chunks.iter().all(|c| c[j] == first);
            // On deltas an unchanged chunk must also be the base's: merged = base exactly.
            let same = all_same
                && (!self.method.needs_base() || t.base.as_ref().map(|b| b[j]) == Some(first));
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
    /// once over the model), and the DARE methods with density < 1 their rescaling, with
    /// passes that are parallel too.
    fn compute(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<bool> {
        if !emit(Bytes::from(self.prefix.clone())) {
            return Ok(false);
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8);
        let tensors: Vec<usize> = (0..self.plan.len()).collect();
        // Passes per tensor run those of up to TRIM_BATCH tensors at once, so the threads meet
        // at a barrier a few times per batch, not per tensor; `model` is one group.
        let cuts = !self.method.trim_shares().is_empty();
        let drops = self.method.dare().is_some() || self.method.della().is_some();
        let per = match (cuts, drops, self.trim) {
            (false, false, _)
                if !matches!(self.method, Method::Geometric(_) | Method::Sce { .. }) =>
            {
                let pieces: Vec<Piece> = tensors.iter().flat_map(|&t| self.pieces(t)).collect();
                return self.run_pieces(&pieces, &Prepared::default(), threads, emit);
            }
            (true, _, TrimScope::Model) => tensors.len().max(1),
            // Its row sums take up to 16 MiB per tensor (`geometric`): one at a time.
            _ if matches!(self.method, Method::Geometric(g) if g.per_row()) => 1,
            _ => TRIM_BATCH,
        };
        let batches: Vec<Vec<Piece>> = tensors
            .chunks(per)
            .map(|ts| ts.iter().flat_map(|&t| self.pieces(t)).collect())
            .collect();
        // The passes read all of a batch before its merge starts: each batch's chunks are asked
        // for one batch ahead, so cold ones come from the disk while the one before is computed
        // (see `trim`, whose passes ask for nothing more).
        for &piece in batches.first().into_iter().flatten() {
            self.prefetch(piece);
        }
        for (b, batch) in batches.iter().enumerate() {
            for &piece in batches.get(b + 1).into_iter().flatten() {
                self.prefetch(piece);
            }
            let prepared = self.prepare(batch, threads)?;
            if !self.run_pieces(batch, &prepared, threads, emit)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// The passes a batch needs before its merge: the magnitude cuts (each cut's states after
    /// the previous one's, K per cut) or the DARE rescaling.
    fn prepare(&self, batch: &[Piece], threads: usize) -> Result<Prepared> {
        let mut prepared = Prepared::default();
        for share in self.method.trim_shares() {
            for (unit, states) in self.trim_states(batch, share, threads)? {
                prepared.trims.entry(unit).or_default().extend(states);
            }
        }
        if let Some(dare) = self.method.dare() {
            prepared.dare = self.dare_tensors(batch, dare, threads)?;
        }
        if let Some(della) = self.method.della() {
            prepared.della = self.della_tensors(batch, della, threads)?;
        }
        match &self.method {
            Method::Geometric(g) if g.per_row() => {
                prepared.rows = self.row_coefficients(batch, g, threads)?;
            }
            Method::Geometric(g) => {
                prepared.geometric = self.geometric_coefficients(batch, g, threads)?;
            }
            _ => {}
        }
        if let Method::Sce { select_topk } = self.method {
            prepared.sce = self.sce_tensors(batch, select_topk, threads)?;
        }
        Ok(prepared)
    }

    /// Runs `pieces` on `threads` workers and emits their outputs in order. Worker w takes
    /// pieces w, w + threads, ... and is at most [`AHEAD`] outputs ahead of the sender, which
    /// bounds memory whatever the model size; when the sender stops (client gone, or an
    /// error), the workers stop at their next output.
    fn run_pieces(
        &self,
        pieces: &[Piece],
        prepared: &Prepared,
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
                        let out = self.produce(*piece, prepared, weights);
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
    fn produce(&self, piece: Piece, prepared: &Prepared, weights: &[f64]) -> Result<Bytes> {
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
        // Only the plans of methods on deltas carry the base's chunks.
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
        let mut states = prepared.trims.get(&(ti, j)).cloned();
        let dare = prepared.dare.get(&ti);
        let della = prepared.della.get(&ti);
        let kept = della.map(|d| self.della_bits(ti, j, d)).transpose()?;
        let sce = prepared.sce.get(&ti);
        let mut sce_state = sce.map(|s| s.states[j].clone());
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
                ChunkState {
                    trims: states.as_deref_mut(),
                    dare: dare.map(|d| d.chunk(j, off / dtype.size())),
                    della: della
                        .zip(kept.as_ref())
                        .map(|(d, k)| d.chunk(k, off / dtype.size())),
                    geometric: prepared.geometric.get(&ti),
                    rows: prepared
                        .rows
                        .get(&ti)
                        .map(|r| r.chunk(j, off / dtype.size())),
                    sce: sce.zip(sce_state.as_mut()).map(|(s, state)| SceChunk {
                        weights: &s.weights,
                        state,
                    }),
                },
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
        file.read_exact(&mut buf)
            .map_err(|e| Error::Store(StoreError::from_io("reading the merge cache", e)))?;
        left -= buf.len() as u64;
        if !emit(Bytes::from(buf)) {
            break;
        }
    }
    Ok(())
}
