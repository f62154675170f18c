//! What the DARE methods (`dare_linear`, `dare_ties`) with density < 1 need before a batch's
//! merge: per tensor, each input's mask (`math::merge::DareMask`, the pinned DARE mask v1),
//! where each chunk starts in the tensor (the mask is drawn per flat element index), and with
//! `rescale` each input's factor ‖δ‖₁ / ‖kept δ‖₁ over the tensor, from one pass over its
//! chunks (the exact norms of `math::merge::DareNorms`, so the factor does not depend on how
//! the pass is split between threads).
//!
//! As for trimming, the pass reads without verifying hashes (the merge pass verifies the same
//! bytes before any output is sent), and an input's chunk equal to the base's adds nothing
//! (δ = 0) and is not read.

use std::collections::hash_map::{Entry, HashMap};

use super::trim::{parallel, Deltas};
use super::{MergeJob, Piece};
use crate::codebook::Result;
use crate::math::merge::{keep_threshold, DareChunk, DareMask, DareNorms};

/// One tensor's DARE state for the merge pass.
pub(super) struct DareTensor {
    masks: Vec<DareMask>,
    /// Per input; 1 without `rescale`.
    factors: Vec<f64>,
    /// The flat index of each chunk's first element, and the tensor's element count last.
    starts: Vec<u64>,
}

impl DareTensor {
    /// The state of the piece `offset` elements into chunk `j`.
    pub(super) fn chunk(&self, j: usize, offset: usize) -> DareChunk<'_> {
        DareChunk {
            masks: &self.masks,
            factors: &self.factors,
            first: self.starts[j] + offset as u64,
        }
    }
}

/// Each (tensor, input)'s norms, as one thread has them.
type Norms = HashMap<(usize, usize), DareNorms>;

impl MergeJob {
    /// The DARE state of every float tensor among `pieces`.
    pub(super) fn dare_tensors(
        &self,
        pieces: &[Piece],
        (density, rescale, seed): (f64, bool, u64),
        threads: usize,
    ) -> Result<HashMap<usize, DareTensor>> {
        let k = self.selected.len();
        let mut tensors = HashMap::new();
        for p in pieces {
            let (Piece::Merge { tensor, .. } | Piece::Copy { tensor, .. }) = *p;
            let plan = &self.plan[tensor];
            if plan.float.is_none() || tensors.contains_key(&tensor) {
                continue;
            }
            tensors.insert(
                tensor,
                DareTensor {
                    masks: DareMask::per_input(seed, k, &plan.name),
                    factors: vec![1.0; k],
                    starts: self.chunk_starts(tensor)?,
                },
            );
        }
        if rescale {
            for ((t, i), norms) in self.dare_norms(pieces, &tensors, density, threads)? {
                if let Some(d) = tensors.get_mut(&t) {
                    d.factors[i] = norms.factor();
                }
            }
        }
        Ok(tensors)
    }

    /// The flat index of the first element of each chunk of float tensor `t`, then its count.
    pub(super) fn chunk_starts(&self, t: usize) -> Result<Vec<u64>> {
        let plan = &self.plan[t];
        let size = plan.float.expect("float tensors").size() as u64;
        let mut starts = Vec::with_capacity(plan.chunks[0].len() + 1);
        let mut at = 0;
        starts.push(at);
        for c in &plan.chunks[0] {
            at += self.svc.chunks().len(c)? / size;
            starts.push(at);
        }
        Ok(starts)
    }

    /// Each (tensor, input)'s norms over the merged chunks among `pieces` (a copied chunk is
    /// the base's in every input: δ = 0 adds nothing).
    fn dare_norms(
        &self,
        pieces: &[Piece],
        tensors: &HashMap<usize, DareTensor>,
        density: f64,
        threads: usize,
    ) -> Result<Norms> {
        let units = Piece::merged(pieces);
        let threshold = keep_threshold(density);
        let inputs: Vec<usize> = (0..self.selected.len()).collect();
        let per_thread = parallel(threads, units.len(), Norms::new, |acc, u| {
            let (t, j) = units[u];
            let d = &tensors[&t];
            let numel = d.starts[j + 1] - d.starts[j];
            let mut read = vec![0u64; inputs.len()];
            self.each_delta(t, j, numel, &inputs, &mut |i, deltas| {
                let Deltas::Piece(dtype, x, b) = deltas else {
                    return Ok(());
                };
                let first = d.starts[j] + read[i];
                read[i] += (x.len() / dtype.size()) as u64;
                let norms = acc.entry((t, i)).or_insert_with(|| DareNorms::new(dtype));
                norms.feed(dtype, &d.masks[i], threshold, first, x, b)
            })
        })?;
        let mut total = Norms::new();
        for (key, norms) in per_thread.into_iter().flatten() {
            match total.entry(key) {
                Entry::Occupied(mut sum) => sum.get_mut().absorb(&norms),
                Entry::Vacant(slot) => {
                    slot.insert(norms);
                }
            }
        }
        Ok(total)
    }
}
