//! What the DELLA methods (`della`, `della_linear`) with density < 1 need: per tensor, each
//! input's drop (`math::merge::DellaDrop`, the pinned DELLA mask v1) and, with `rescale`, its
//! factor ‖δ‖₁ / ‖kept δ‖₁ over the tensor from one pass over its chunks (exact norms, so the
//! factor does not depend on how the pass is split); per merged chunk, the bits of the
//! elements each input keeps (with `rescale`, those the norms pass computed, kept for the
//! merge pass: ranking is most of DELLA's work, so each chunk is ranked once).
//!
//! An element's chance depends on the rank of its |δ| in its group (`math::merge::della`), and
//! a group's slab may straddle chunks: the bits of a chunk are computed from the whole slabs
//! around it, read with `ChunkStore::read_ranges` from the neighbouring chunks where they
//! reach past it (at most one slab, `DELLA_SLAB_MAX` elements, on each side). Reads for the
//! bits and the norms do not verify hashes: the merge pass reads every chunk it merges and
//! verifies it before any output is sent. A chunk whose inputs are all the base's is copied,
//! adds nothing to the norms (δ = 0) and is not read.

use std::borrow::Cow;
use std::collections::HashMap;

use super::trim::parallel;
use super::{MergeJob, Piece};
use crate::codebook::{Error, Result};
use crate::math::merge::{della_keeps, DellaChunk, DellaDrop, DellaNorms};
use crate::store::ChunkId;

/// One tensor's DELLA state for the merge pass.
pub(super) struct DellaTensor {
    drops: Vec<DellaDrop>,
    /// Per input; 1 without `rescale`.
    factors: Vec<f64>,
    /// The flat index of each chunk's first element, and the tensor's element count last.
    starts: Vec<u64>,
    /// With `rescale`: each merged chunk's kept bits, from the norms pass (which computes
    /// them anyway), so the merge pass does not rank the chunk's slabs again. One bit per
    /// element and input: under 1/32 of the batch's F32 inputs.
    kept: HashMap<usize, ChunkBits>,
}

/// Each (tensor, input)'s norms.
type Norms = HashMap<(usize, usize), DellaNorms>;

/// Each (tensor, chunk)'s kept bits.
type KeptBits = HashMap<(usize, usize), ChunkBits>;

/// One chunk's kept bits, per input, for [`DellaTensor::chunk`].
pub(super) type ChunkBits = Vec<Vec<u64>>;

impl DellaTensor {
    /// The state of the piece `offset` elements into a chunk whose bits are `kept`.
    pub(super) fn chunk<'a>(&'a self, kept: &'a ChunkBits, offset: usize) -> DellaChunk<'a> {
        DellaChunk {
            kept,
            factors: &self.factors,
            offset,
        }
    }
}

impl MergeJob {
    /// The DELLA state of every float tensor among `pieces`.
    pub(super) fn della_tensors(
        &self,
        pieces: &[Piece],
        (params, rescale): ((f64, f64, u64), bool),
        threads: usize,
    ) -> Result<HashMap<usize, DellaTensor>> {
        let k = self.selected.len();
        let mut tensors = HashMap::new();
        for p in pieces {
            let (Piece::Merge { tensor, .. } | Piece::Copy { tensor, .. }) = *p;
            let plan = &self.plan[tensor];
            if plan.float.is_none() || tensors.contains_key(&tensor) {
                continue;
            }
            let drops = DellaDrop::per_input(params, k, &plan.name, &plan.shape);
            tensors.insert(
                tensor,
                DellaTensor {
                    drops,
                    factors: vec![1.0; k],
                    starts: self.chunk_starts(tensor)?,
                    kept: HashMap::new(),
                },
            );
        }
        if rescale {
            let (norms, kept) = self.della_norms(pieces, &tensors, threads)?;
            for ((t, i), norms) in norms {
                if let Some(d) = tensors.get_mut(&t) {
                    d.factors[i] = norms.factor();
                }
            }
            for ((t, j), bits) in kept {
                if let Some(d) = tensors.get_mut(&t) {
                    d.kept.insert(j, bits);
                }
            }
        }
        Ok(tensors)
    }

    /// Each (tensor, input)'s norms over the merged chunks among `pieces`, and each merged
    /// (tensor, chunk)'s kept bits.
    fn della_norms(
        &self,
        pieces: &[Piece],
        tensors: &HashMap<usize, DellaTensor>,
        threads: usize,
    ) -> Result<(Norms, KeptBits)> {
        let units = Piece::merged(pieces);
        let k = self.selected.len();
        type Acc = (Norms, KeptBits);
        let per_thread = parallel(threads, units.len(), Acc::default, |(acc, kept), u| {
            let (t, j) = units[u];
            let mut bits = Vec::with_capacity(k);
            for i in 0..k {
                let dtype = self.plan[t].float.expect("float tensors");
                let norms = acc.entry((t, i)).or_insert_with(|| DellaNorms::new(dtype));
                bits.push(self.della_input_bits(t, j, i, &tensors[&t], Some(norms))?);
            }
            kept.insert((t, j), bits);
            Ok(())
        })?;
        let mut total = Norms::new();
        let mut all_kept = HashMap::new();
        for (norms, kept) in per_thread {
            all_kept.extend(kept); // one thread per unit
            for (key, norms) in norms {
                match total.get_mut(&key) {
                    Some(sum) => sum.absorb(&norms),
                    None => {
                        total.insert(key, norms);
                    }
                }
            }
        }
        Ok((total, all_kept))
    }

    /// The kept bits of chunk `j` of tensor `t`, per input: those the norms pass kept, or
    /// computed here (no `rescale`, so no norms pass).
    pub(super) fn della_bits<'a>(
        &self,
        t: usize,
        j: usize,
        d: &'a DellaTensor,
    ) -> Result<Cow<'a, ChunkBits>> {
        if let Some(bits) = d.kept.get(&j) {
            return Ok(Cow::Borrowed(bits));
        }
        let bits = (0..self.selected.len())
            .map(|i| self.della_input_bits(t, j, i, d, None))
            .collect::<Result<ChunkBits>>()?;
        Ok(Cow::Owned(bits))
    }

    /// Input i's kept bits of chunk `j` of tensor `t` (adding its norms to `norms`): from the
    /// whole slabs around the chunk. An input whose chunk is the base's keeps nothing that
    /// matters (δ = 0): its bits are all clear and its norms zero, without reading.
    fn della_input_bits(
        &self,
        t: usize,
        j: usize,
        i: usize,
        d: &DellaTensor,
        norms: Option<&mut DellaNorms>,
    ) -> Result<Vec<u64>> {
        let plan = &self.plan[t];
        let (dtype, base) = self.float_and_base(t)?;
        let (from, to) = (d.starts[j], d.starts[j + 1]);
        if plan.chunks[i][j] == base[j] {
            return Ok(vec![0; (to - from).div_ceil(64) as usize]);
        }
        let slab = d.drops[i].groups.slab();
        let numel = *d.starts.last().expect("a count");
        let (first, last) = (from / slab * slab, (to.div_ceil(slab) * slab).min(numel));
        let x = self.read_elements(&plan.chunks[i], &d.starts, dtype.size(), (first, last))?;
        let b = self.read_elements(base, &d.starts, dtype.size(), (first, last))?;
        let mut bits = Vec::new();
        della_keeps(
            dtype,
            &d.drops[i],
            first,
            &x,
            &b,
            (from, to),
            &mut bits,
            norms,
        )
        .map_err(|e| Error::Internal(format!("della over tensor `{}`: {e}", plan.name)))?;
        Ok(bits)
    }

    /// Elements `from..to` of a tensor stored in `chunks` (whose first elements are `starts`),
    /// read without verifying (see the module docs).
    fn read_elements(
        &self,
        chunks: &[ChunkId],
        starts: &[u64],
        size: usize,
        (from, to): (u64, u64),
    ) -> Result<Vec<u8>> {
        let mut out = Vec::with_capacity(((to - from) as usize) * size);
        for (c, id) in chunks.iter().enumerate() {
            let (a, b) = (starts[c].max(from), starts[c + 1].min(to));
            if a >= b {
                continue;
            }
            let range = ((a - starts[c]) * size as u64, ((b - a) as usize) * size);
            out.extend(self.svc.chunks().read_ranges(id, &[range])?);
        }
        Ok(out)
    }
}
