//! DELLA's magnitude-ranked drop (Deep et al., "DELLA-Merging: Reducing Interference in Model
//! Merging through Magnitude-Based Sampling", arXiv 2406.11617) as mergekit 0.1.5 applies it
//! (`della_magprune`): each element of a task vector δ_i is kept with a probability linear in
//! the rank of its |δ| among its group, from density − epsilon (the smallest) to
//! density + epsilon (the largest); with `rescale` the kept values are multiplied by
//! ‖δ_i‖₁ / ‖kept δ_i‖₁ over the tensor (mergekit's L1 rescaling, as for DARE; 1 when either
//! norm is below 1e-7). mergekit 0.1.5 spreads the probabilities over density ± epsilon (the
//! paper writes ± epsilon / 2); codemerge follows mergekit.
//!
//! Groups, as mergekit ranks them: along dim 1 of the tensor (`argsort(dim=1)`), so in a 2-D
//! tensor each row is a group; a 1-D tensor is one group; in an n-D tensor of shape
//! [A, B, C...] the B elements that share the other indices are one. A group of B elements
//! lies in one "slab" of B · C contiguous elements (C the product of the dims after 1), which
//! is what the server reads whole.
//!
//! Ranks, exact: r = (the number of |δ| in the group smaller than this one) + (e − 1) / 2,
//! with e the number equal to it (itself included), i.e. the mean of the 0-based ranks that a
//! sort would give the equal ones; the probability is
//! p = density − epsilon + 2 · epsilon · r / (B − 1), and p = density for a group of one
//! element (where mergekit divides 0 by 0). mergekit sorts with torch's argsort, which breaks
//! ties between equal magnitudes by position; the mean rank gives each of them the mean of
//! their mergekit probabilities, so the expected number kept in a group is mergekit's exactly,
//! and one element's probability differs from mergekit's by at most epsilon · (e − 1) / (B − 1)
//! (0 for distinct magnitudes). Ranks need a group's magnitudes together: slabs up to
//! [`DELLA_SLAB_MAX`] elements are ranked (a tensor with larger slabs is refused when the merge
//! is planned; a 2-D tensor's slab is one row).
//!
//! The draw is the pinned DELLA mask v1: input i's [`DareMask`] made from the seed
//! `Rng::stream(seed, DELLA_STREAM).next_u64()` (so DARE and DELLA draws of one request are
//! unrelated), element e (flat index) kept when (draw(e) >> 11) < ⌈p · 2^53⌉. Any change is a
//! new mask version (the golden values in the tests pin it). mergekit draws the mask and
//! rescales in f32 (BF16 for BF16); codemerge keeps probabilities and factors in f64.

use super::dare::{DareMask, L1Sum};
use super::trim::{key_bits, trim_keys};
use crate::math::dtype::FloatDtype;
use crate::math::rng::Rng;
use crate::math::MathError;

/// Name and version of the mask, recorded in the merged file's metadata.
pub const DELLA_MASK: &str = "della-mask/1";

/// The stream of the request's seed that DELLA's masks are drawn from.
const DELLA_STREAM: u64 = 0xDE11A;

/// Largest slab (elements ranked together, see the module docs) DELLA ranks: 256 Ki elements.
/// A thread ranking one holds its keys and a group's sorted (key, place) pairs (6 MiB), besides
/// the chunk and the slabs around it (about 6 MiB of F32 per input and the base): under 16 MiB
/// a thread, 128 MiB for the server's 8 merge threads, whatever the model. Rows of a 2-D tensor
/// (the usual slab) are far shorter.
pub const DELLA_SLAB_MAX: u64 = 1 << 18;

/// How a tensor's elements are grouped for ranking (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DellaGroups {
    /// Elements per group: the size of dim 1 (of dim 0 for a 1-D tensor).
    pub size: u64,
    /// The distance between a group's elements: the product of the dims after 1.
    pub stride: u64,
}

impl DellaGroups {
    pub fn of_shape(shape: &[u64]) -> DellaGroups {
        match shape {
            [] => DellaGroups { size: 1, stride: 1 },
            [n] => DellaGroups {
                size: *n,
                stride: 1,
            },
            [_, b, rest @ ..] => DellaGroups {
                size: *b,
                stride: rest.iter().product(),
            },
        }
    }

    /// Elements per slab: the contiguous run that holds whole groups.
    pub fn slab(&self) -> u64 {
        (self.size * self.stride).max(1)
    }
}

/// One input's DELLA drop over one tensor.
#[derive(Clone, Copy, Debug)]
pub struct DellaDrop {
    pub density: f64,
    pub epsilon: f64,
    pub groups: DellaGroups,
    pub mask: DareMask,
}

impl DellaDrop {
    /// One per input, in selection order, for tensor `name` of shape `shape`.
    pub fn per_input(
        (density, epsilon, seed): (f64, f64, u64),
        inputs: usize,
        name: &str,
        shape: &[u64],
    ) -> Vec<DellaDrop> {
        let della_seed = Rng::stream(seed, DELLA_STREAM).next_u64();
        DareMask::per_input(della_seed, inputs, name)
            .into_iter()
            .map(|mask| DellaDrop {
                density,
                epsilon,
                groups: DellaGroups::of_shape(shape),
                mask,
            })
            .collect()
    }

    /// The keep probability of 0-based mean rank `r` in a group.
    fn probability(&self, r: f64) -> f64 {
        let b = self.groups.size;
        if b <= 1 {
            return self.density;
        }
        (self.density - self.epsilon) + 2.0 * self.epsilon * (r / (b - 1) as f64)
    }
}

/// Density in (0, 1); epsilon finite, >= 0, with density ± epsilon inside (0, 1) (mergekit's
/// check). Density 1 keeps everything and is not checked further (mergekit returns δ).
pub fn check_della(density: f64, epsilon: f64) -> Result<(), MathError> {
    super::check_density(density)?;
    if density >= 1.0 {
        return Ok(());
    }
    if !(epsilon.is_finite()
        && epsilon >= 0.0
        && density - epsilon > 0.0
        && density + epsilon < 1.0)
    {
        return Err(MathError::InvalidParameter {
            name: "epsilon",
            value: epsilon.to_string(),
            expected: "epsilon must be >= 0 with density - epsilon > 0 and density + epsilon < 1",
        });
    }
    Ok(())
}

/// The exact ‖δ‖₁ and ‖kept δ‖₁ of one input over the elements fed.
#[derive(Clone, Debug, PartialEq)]
pub struct DellaNorms {
    pub all: L1Sum,
    pub kept: L1Sum,
}

impl DellaNorms {
    pub fn new(dtype: FloatDtype) -> DellaNorms {
        let bits = key_bits(dtype);
        DellaNorms {
            all: L1Sum::new(bits),
            kept: L1Sum::new(bits),
        }
    }

    pub fn absorb(&mut self, other: &DellaNorms) {
        self.all.absorb(&other.all);
        self.kept.absorb(&other.kept);
    }

    /// ‖δ‖₁ / ‖kept δ‖₁, or 1 when either is below mergekit's 1e-7.
    pub fn factor(&self) -> f64 {
        let (all, kept) = (self.all.value(), self.kept.value());
        if all < 1e-7 || kept < 1e-7 {
            1.0
        } else {
            all / kept
        }
    }
}

/// Which of the elements `from..to` (flat indices in the tensor) one input keeps: bit
/// e − from of `bits` (cleared and resized here), and their norms into `norms` when given.
/// `x` and `base` are the input's and the base's bytes of the whole slabs that hold them,
/// from element `slab_first` (a multiple of the slab) on.
#[allow(clippy::too_many_arguments)]
pub fn della_keeps(
    dtype: FloatDtype,
    drop: &DellaDrop,
    slab_first: u64,
    x: &[u8],
    base: &[u8],
    (from, to): (u64, u64),
    bits: &mut Vec<u64>,
    mut norms: Option<&mut DellaNorms>,
) -> Result<(), MathError> {
    let slab = drop.groups.slab();
    let numel = (x.len() / dtype.size()) as u64;
    if !slab_first.is_multiple_of(slab)
        || from < slab_first
        || to > slab_first + numel
        || from > to
        || slab > DELLA_SLAB_MAX
    {
        return Err(MathError::Protocol(
            "della_keeps needs whole slabs (at most DELLA_SLAB_MAX elements) around from..to",
        ));
    }
    bits.clear();
    bits.resize((to - from).div_ceil(64) as usize, 0);
    let mut keys = Vec::new();
    let mut order = RankOrder::default();
    let size = dtype.size();
    let stride = drop.groups.stride as usize;
    let first_slab = (from - slab_first) / slab;
    let last_slab = (to - slab_first).div_ceil(slab);
    let packed = key_bits(dtype) == 32;
    // The threshold of each half-integer mean rank r = h / 2 (h = 2 · run + len − 1), the
    // same expression as per element, computed once per call instead of per element (the
    // division and the rounding up were a third of the ranking's time).
    let threshold_of = |r: f64| (drop.probability(r) * (1u64 << 53) as f64).ceil() as u64;
    let halves = (2 * drop.groups.size).saturating_sub(1).max(1) as usize;
    let thresholds: Vec<u64> = (0..halves).map(|h| threshold_of(h as f64 / 2.0)).collect();
    for s in first_slab..last_slab {
        let start = s * slab;
        let end = (start + slab).min(numel);
        let bytes = start as usize * size..end as usize * size;
        keys.clear();
        trim_keys(dtype, &x[bytes.clone()], &base[bytes], &mut keys)?;
        for c in 0..stride.min(keys.len()) {
            let group = keys.iter().skip(c).step_by(stride);
            order.sort(group, packed);
            let mut run = 0;
            while run < order.len() {
                let key = order.key(run);
                let len = (run..order.len())
                    .take_while(|&p| order.key(p) == key)
                    .count();
                let h = 2 * run + len - 1;
                let threshold = match thresholds.get(h) {
                    Some(&t) => t,
                    None => threshold_of(run as f64 + (len - 1) as f64 / 2.0),
                };
                for p in run..run + len {
                    let b = order.place(p);
                    let e = slab_first + start + (b * stride + c) as u64;
                    if e < from || e >= to {
                        continue;
                    }
                    let keep = (drop.mask.draw(e) >> 11) < threshold;
                    let at = (e - from) as usize;
                    bits[at / 64] |= (keep as u64) << (at % 64);
                    if let Some(n) = norms.as_deref_mut() {
                        n.all.add_bits(key as u64);
                        if keep {
                            n.kept.add_bits(key as u64);
                        }
                    }
                }
                run += len;
            }
        }
    }
    Ok(())
}

/// A group's (key, place in the group) pairs sorted by key, then place: equal keys form runs
/// whose mean rank is their middle. Keys of 32-bit floats (below 2^31) are packed with their
/// place (below 2^18, [`DELLA_SLAB_MAX`]) into one u64, `key << 32 | place`, which sorts as
/// the pair does at about half the cost; F64 keys sort as pairs.
#[derive(Default)]
struct RankOrder {
    packed: Vec<u64>,
    pairs: Vec<(i64, u32)>,
    is_packed: bool,
}

impl RankOrder {
    fn sort<'a>(&mut self, group: impl Iterator<Item = &'a i64>, packed: bool) {
        self.is_packed = packed;
        if packed {
            self.packed.clear();
            let keyed = group
                .enumerate()
                .map(|(b, &k)| ((k as u64) << 32) | b as u64);
            self.packed.extend(keyed);
            self.packed.sort_unstable();
        } else {
            self.pairs.clear();
            self.pairs
                .extend(group.enumerate().map(|(b, &k)| (k, b as u32)));
            self.pairs.sort_unstable();
        }
    }

    fn len(&self) -> usize {
        if self.is_packed {
            self.packed.len()
        } else {
            self.pairs.len()
        }
    }

    #[inline(always)]
    fn key(&self, p: usize) -> i64 {
        if self.is_packed {
            (self.packed[p] >> 32) as i64
        } else {
            self.pairs[p].0
        }
    }

    #[inline(always)]
    fn place(&self, p: usize) -> usize {
        if self.is_packed {
            (self.packed[p] & u32::MAX as u64) as usize
        } else {
            self.pairs[p].1 as usize
        }
    }
}

/// Whether bit `at` of `bits` is set.
#[inline(always)]
pub(super) fn bit(bits: &[u64], at: usize) -> bool {
    (bits[at / 64] >> (at % 64)) & 1 == 1
}
