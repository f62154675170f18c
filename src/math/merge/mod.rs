//! The merge rules, applied element by element to chunks of one tensor, and the bounded-memory
//! trimming that `ties` needs.
//!
//! The server streams a tensor in element-aligned pieces and calls [`merge_chunk`] with the K
//! selected inputs x_1..x_K for the same element range, in selection order, and their weights
//! w_1..w_K. Per element:
//!
//! - `sign_consistent` (the rule of the CodeMerge paper, "CodeMerge: Codebook-Guided Model
//!   Merging for Robust Test-Time Adaptation in Autonomous Driving", arXiv 2505.16524): each x_i
//!   votes for its sign class, positive, negative or zero (−0.0 is zero). The class with the
//!   most votes wins; among classes with equal votes, the one whose first member comes first in
//!   selection order. A sign wins: the sum of w_i x_i over its members, divided by the sum of
//!   their w_i with `renormalize` (0 when those weights sum to 0). Zero wins: 0.
//! - `linear`: the sum of w_i x_i.
//! - `ties` (TIES-merging with mergekit's semantics), from the base Θ0: δ_i = x_i − Θ0; each
//!   checkpoint keeps its `density` share of largest |δ| ([`TrimFinder`], [`TrimBand`]); the
//!   elected sign is that of the sum of the kept w_i δ_i (+ for an exact 0); the result is
//!   Θ0 + scale · the sum of w_i δ_i over the kept non-zero δ_i of the elected sign, divided by
//!   the sum of their w_i with `renormalize` (by 1 when those sum to 0). Nothing survives: Θ0
//!   bit for bit.
//! - The task-vector family ([`TaskVector`], mergekit 0.1.5's generalised task arithmetic),
//!   from the base Θ0: δ_i = x_i − Θ0, sparsified ([`Sparsify`]), then weighted: d_i = w_i δ_i.
//!   `task_arithmetic`: Θ0 + scale · Σ d_i, divided by Σ w_i with `normalize` (by 1 when
//!   |Σ w_i| < 1e-8, as mergekit). `dare_linear`: the same after DARE's drop (`dare`: each δ_i
//!   element kept with probability `density` by the pinned DARE mask v1, the kept ones rescaled
//!   by ‖δ_i‖₁ / ‖kept δ_i‖₁ over the tensor with `rescale`). `dare_ties`: the same drop, then
//!   TIES's election: the sign of Σ d_i (+ for an exact 0), and Θ0 + scale · the sum of the
//!   non-zero d_i of that sign, divided by the sum of their w_i with `normalize` (by 1 when
//!   those sum to 0). `breadcrumbs` (Model Breadcrumbs, mergekit's `magnitude_outliers`):
//!   per tensor of n elements, t = ⌊density·n⌋, o = ⌊gamma·n⌋, each δ_i's min(o, n − t)
//!   largest |δ| dropped and the next t kept (density 1: δ_i as it is), then the plain sum;
//!   `breadcrumbs_ties`: the same cuts, then TIES's election as for `dare_ties`. The two cuts
//!   ([`TrimShare::Breadcrumbs`]) are found like `ties`'s, and equal |δ| at a cut go the same
//!   way: ranked from the largest down, the lower flat index first (so of equal magnitudes
//!   straddling the upper cut the lower indices are dropped, straddling the lower cut the
//!   lower indices kept). mergekit ranks with torch's default sort, which is not stable: its
//!   order among equal magnitudes is torch's own, so at such ties the two may keep different
//!   elements of the same magnitude, as for TIES. `della`, `della_linear`: DELLA's drop
//!   ([`della`]: kept with a chance by the rank of |δ| in its row, the pinned DELLA mask v1,
//!   the L1 rescaling with `rescale`), then TIES's election (`della`) or the plain sum.
//!   Every d_i zero (or dropped): Θ0 bit for bit.
//! - `sce` (mergekit's SCE, [`sce`]), from the base Θ0: the `select_topk` share of elements
//!   with the largest non-zero variance of δ across the inputs, weights from each input's
//!   mean selected δ², TIES's sign election by the plain sum, and the weighted mean of the
//!   agreeing δ_i added to Θ0; the selection's weights do not enter.
//! - Bit-identical inputs (`sign_consistent`, `linear`): when all K inputs hold the same bits at
//!   an element, that value comes out exactly, whatever the weights.
//!
//! Precision: all sums are f64, rounded once to the tensor's dtype (round-to-nearest-even), so
//! F32 results are essentially exact whatever the weights. The one exception is the
//! difference δ of `ties` and the task-vector family, taken in the dtype's working precision as
//! torch and mergekit do: f32 for F32, F16 and BF16 (exact for F16/BF16 operands unless their
//! exponents are very far apart, and then correctly rounded), f64 for F64. Trimming ranks
//! exactly those δ, and DARE's norms sum exactly those |δ|. (mergekit keeps BF16 deltas, the
//! DARE rescaling and the sums in BF16; codemerge keeps them in f64 until the one rounding.)
//!
//! Where things are: `kernels` (the block loops, one per rule), `task` (the task-vector
//! family's block), `sce` (SCE's keys, weights and block), `dare` (the DARE mask v1 and the exact norms), `della` (DELLA's ranks and
//! mask), `avx2` (the one block
//! written with intrinsics), `bits` (how an element is read), `trim` (the cuts),
//! `crate::math::simd` (the choice of instruction set).

#[cfg(target_arch = "x86_64")]
mod avx2;
mod bits;
mod dare;
mod della;
mod geometric;
mod kernels;
mod sce;
mod task;
mod trim;

#[cfg(test)]
mod rank_tests;
#[cfg(test)]
mod sce_tests;
#[cfg(test)]
mod task_tests;
#[cfg(test)]
mod tests;

pub use dare::{keep_threshold, name_hash, DareMask, DareNorms, L1Sum, DARE_MASK};
pub use della::{
    check_della, della_keeps, DellaDrop, DellaGroups, DellaNorms, DELLA_MASK, DELLA_SLAB_MAX,
};
pub use geometric::{
    check_karcher, column_stride, combine_rows, row_len, Coefficients, ExactSum, Geometric, Gram,
    Lines, RowChunk, RowCoefficients, RowGram, Space, MAX_KARCHER_ITER,
};
pub use sce::{
    check_select_topk, sce_band_cut, sce_chunk, sce_keys, sce_share, sce_squares, sce_weights,
    SceChunk,
};
pub use trim::{
    key_bits, trim_keys, TrimBand, TrimCut, TrimFinder, TrimPass, TrimPlan, TrimShare, TrimState,
    TRIM_BUCKETS,
};

use super::dtype::FloatDtype;
use super::simd;
use super::MathError;

/// A merge rule (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// The paper's rule on the weights themselves.
    SignConsistent { renormalize: bool },
    /// Weighted sum.
    Linear,
    /// TIES-merging with mergekit's semantics; needs a base.
    Ties {
        density: f64,
        scale: f64,
        renormalize: bool,
    },
    /// mergekit's task-vector family (`task_arithmetic`, `dare_linear`, `dare_ties`); needs a
    /// base.
    TaskVector(TaskVector),
    /// mergekit's geometric merges (`slerp`, `nuslerp`, `multislerp`, `karcher`,
    /// `model_stock`): a pass for each tensor's Gram matrix, then a combination ([`geometric`]).
    Geometric(Geometric),
    /// mergekit's SCE ([`sce`]); needs a base.
    Sce { select_topk: f64 },
}

/// A method of mergekit's generalised task arithmetic: each δ_i sparsified, weighted, then
/// summed (optionally after TIES's sign election), normalised, scaled and added to the base.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskVector {
    pub sparsify: Sparsify,
    /// TIES's sign election by the sum of the w_i δ_i, and the disjoint sum of the agreeing
    /// ones; else the plain sum.
    pub consensus: bool,
    /// The scale of the merged task vector (mergekit's `lambda`).
    pub scale: f64,
    /// Divide by the sum of the weights (with consensus: of the agreeing ones), mergekit's
    /// `normalize`.
    pub normalize: bool,
}

/// How each task vector is thinned before it is weighted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sparsify {
    /// Every δ_i as it is (`task_arithmetic`).
    None,
    /// DARE's random drop with the pinned mask ([`dare`]): keep each element with probability
    /// `density`, masks drawn from `seed`, kept values rescaled to the L1 norm with `rescale`.
    Dare {
        density: f64,
        rescale: bool,
        seed: u64,
    },
    /// Model Breadcrumbs (mergekit's `magnitude_outliers`, [`breadcrumbs`]): per tensor, drop
    /// the `gamma` share of largest |δ| and keep the `density` share below them.
    Breadcrumbs { density: f64, gamma: f64 },
    /// DELLA's magnitude-ranked drop (mergekit's `della_magprune`, [`della`]): keep
    /// probabilities from density − epsilon to density + epsilon by the rank of |δ|, masks
    /// drawn from `seed`, kept values rescaled to the L1 norm with `rescale`.
    Della {
        density: f64,
        epsilon: f64,
        rescale: bool,
        seed: u64,
    },
}

impl Method {
    /// Whether the method works on deltas against a base.
    pub fn needs_base(&self) -> bool {
        match self {
            Method::Geometric(g) => g.needs_base(),
            _ => matches!(
                self,
                Method::Ties { .. } | Method::TaskVector(_) | Method::Sce { .. }
            ),
        }
    }

    /// The magnitude cuts a tensor needs before its merge, per input: `ties`'s one (density
    /// < 1), or breadcrumbs' two, the one below the kept band then the one above it
    /// (density < 1); [`ChunkState::trims`] holds their states in that order, K per cut.
    pub fn trim_shares(&self) -> Vec<TrimShare> {
        match *self {
            Method::Ties { density, .. } if density < 1.0 => vec![TrimShare::Density(density)],
            Method::TaskVector(TaskVector {
                sparsify: Sparsify::Breadcrumbs { density, gamma },
                ..
            }) if density < 1.0 => [false, true]
                .map(|outliers| TrimShare::Breadcrumbs {
                    density,
                    gamma,
                    outliers,
                })
                .to_vec(),
            _ => Vec::new(),
        }
    }

    /// DELLA's ((density, epsilon, seed), rescale) when it drops anything (density < 1).
    pub fn della(&self) -> Option<((f64, f64, u64), bool)> {
        match *self {
            Method::TaskVector(TaskVector {
                sparsify:
                    Sparsify::Della {
                        density,
                        epsilon,
                        rescale,
                        seed,
                    },
                ..
            }) if density < 1.0 => Some(((density, epsilon, seed), rescale)),
            _ => None,
        }
    }

    /// DARE's (density, rescale, seed) when it drops anything (density < 1).
    pub fn dare(&self) -> Option<(f64, bool, u64)> {
        match *self {
            Method::TaskVector(TaskVector {
                sparsify:
                    Sparsify::Dare {
                        density,
                        rescale,
                        seed,
                    },
                ..
            }) if density < 1.0 => Some((density, rescale, seed)),
            _ => None,
        }
    }
}

/// What a chunk's merge needs beyond its bytes, for the methods that need it.
#[derive(Debug, Default)]
pub struct ChunkState<'a> {
    /// The methods with magnitude cuts ([`Method::trim_shares`]): one per input and cut,
    /// advanced by the call (pieces in flat order).
    pub trims: Option<&'a mut [TrimState]>,
    /// The DARE methods with density < 1.
    pub dare: Option<DareChunk<'a>>,
    /// The DELLA methods with density < 1.
    pub della: Option<DellaChunk<'a>>,
    /// The geometric methods: the tensor's coefficients.
    pub geometric: Option<&'a Coefficients>,
    /// Filter-wise `model_stock`: the rows' t and where the piece starts.
    pub rows: Option<RowChunk<'a>>,
    /// SCE: the tensor's weights and the chunk's cut state.
    pub sce: Option<SceChunk<'a>>,
}

impl<'a> ChunkState<'a> {
    pub fn trims(trims: &'a mut [TrimState]) -> Self {
        ChunkState {
            trims: Some(trims),
            ..Default::default()
        }
    }
}

/// Where a chunk sits in its tensor for the DARE mask, and each input's mask and rescaling.
#[derive(Clone, Copy, Debug)]
pub struct DareChunk<'a> {
    /// One per input, for this tensor ([`DareMask::per_input`]).
    pub masks: &'a [DareMask],
    /// One per input: [`DareNorms::factor`] over the whole tensor with `rescale`, else 1.
    pub factors: &'a [f64],
    /// Flat index in the tensor of the chunk's first element.
    pub first: u64,
}

/// Which elements of a piece each input keeps after DELLA's drop, and its rescaling.
#[derive(Clone, Copy, Debug)]
pub struct DellaChunk<'a> {
    /// One per input: bit `offset + e` says whether element e of the piece is kept
    /// ([`della_keeps`]).
    pub kept: &'a [Vec<u64>],
    /// One per input: [`DellaNorms::factor`] over the whole tensor with `rescale`, else 1.
    pub factors: &'a [f64],
    pub offset: usize,
}

fn check_density(density: f64) -> Result<(), MathError> {
    if !(density > 0.0 && density <= 1.0) {
        return Err(MathError::InvalidParameter {
            name: "density",
            value: density.to_string(),
            expected: "density must be in (0, 1]",
        });
    }
    Ok(())
}

/// Elements per block: K decoded blocks of f64 and the kernel's scratch stay in L1.
pub const BLOCK: usize = 256;

/// Elements the kernels handle at once: their accumulators are LANES-wide arrays that LLVM keeps
/// in vector registers (one zmm of i32, two of f64 with AVX-512) while the inner loop runs over
/// the K inputs.
const LANES: usize = 16;

/// Merges one chunk: `inputs` (selection order, equal lengths, element-aligned) with `weights`
/// into `out`. `base` is needed by the methods on deltas ([`Method::needs_base`]); `state`
/// carries what a trimming `ties` (one trim state per input, advanced by this call, pieces in
/// flat order) or a dropping DARE method needs.
pub fn merge_chunk(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    state: ChunkState,
    out: &mut [u8],
) -> Result<(), MathError> {
    check_weights(inputs.len(), weights)?;
    check_lengths(dtype, inputs, base, out)?;
    if let Method::Geometric(g) = method {
        if g.per_row() {
            let r = state.rows.ok_or(MathError::Protocol(
                "a per-row merge needs the rows' coefficients (ChunkState::rows)",
            ))?;
            return combine_rows(dtype, r, inputs, base, out);
        }
    }
    if let Method::Geometric(_) = method {
        let c = state.geometric.ok_or(MathError::Protocol(
            "a geometric merge needs the tensor's coefficients (ChunkState::geometric)",
        ))?;
        return geometric::combine_chunk(dtype, c, inputs, base, out);
    }
    if let Method::Sce { select_topk } = *method {
        check_select_topk(select_topk)?;
        let c = state.sce.ok_or(MathError::Protocol(
            "an sce merge needs the tensor's weights and cut state (ChunkState::sce)",
        ))?;
        return sce_chunk(dtype, inputs, base.ok_or(MathError::MissingBase)?, c, out);
    }
    let kernel = Kernel::new(method, inputs.len(), weights, base, state)?;
    dispatch(dtype, kernel, inputs, weights, out);
    Ok(())
}

/// At least one input, and one finite weight per input.
fn check_weights(k: usize, weights: &[f64]) -> Result<(), MathError> {
    if k == 0 {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: "0 checkpoints".into(),
            expected: "a merge needs at least one selected checkpoint",
        });
    }
    if weights.len() != k {
        return Err(MathError::LengthMismatch {
            what: "merge weights (one per selected checkpoint)",
            expected: k,
            actual: weights.len(),
        });
    }
    if let Some(index) = weights.iter().position(|w| !w.is_finite()) {
        return Err(MathError::NonFinite {
            what: "merge weights",
            index,
        });
    }
    Ok(())
}

/// The output is a whole number of elements, and every input and the base are as long.
fn check_lengths(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    base: Option<&[u8]>,
    out: &[u8],
) -> Result<(), MathError> {
    let size = dtype.size();
    if !out.len().is_multiple_of(size) {
        return Err(MathError::LengthMismatch {
            what: "output chunk bytes (a whole number of elements)",
            expected: out.len() - out.len() % size,
            actual: out.len(),
        });
    }
    for input in inputs.iter().chain(base.iter()) {
        if input.len() != out.len() {
            return Err(MathError::LengthMismatch {
                what: "merge input chunk bytes (every input, base and output alike)",
                expected: out.len(),
                actual: input.len(),
            });
        }
    }
    Ok(())
}

/// The server's procedure for one tensor (named `name`, which the DARE masks depend on), on
/// bytes in memory: the trimming cuts or the DARE norms over the whole tensor, then
/// [`merge_chunk`] per chunk of `chunk_elems` elements, each chunk with its own trim states (as
/// the server's parallel workers have them). For tests and benchmarks; the server streams the
/// chunks from its store instead.
pub fn merge_tensor(
    dtype: FloatDtype,
    method: &Method,
    name: &str,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let numel = (inputs.first().map_or(0, |x| x.len()) / dtype.size()) as u64;
    let tensor = (name, &[numel][..]);
    merge_shaped(dtype, method, tensor, inputs, weights, base, chunk_elems)
}

/// [`merge_tensor`] of a tensor of shape `shape` (which DELLA's ranks depend on).
pub fn merge_shaped(
    dtype: FloatDtype,
    method: &Method,
    (name, shape): (&str, &[u64]),
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    if let Method::Geometric(g) = method {
        if g.per_row() {
            return geometric::merge_rows(dtype, g, shape, inputs, weights, base, chunk_elems);
        }
    }
    if let Method::Geometric(g) = method {
        return geometric::merge_tensor(dtype, g, inputs, weights, base, chunk_elems);
    }
    if let Method::Sce { select_topk } = *method {
        let base = base.ok_or(MathError::MissingBase)?;
        return sce::merge_tensor(dtype, select_topk, inputs, base, chunk_elems);
    }
    let size = dtype.size();
    let len = inputs.first().map_or(0, |x| x.len());
    let chunk_elems = chunk_elems.max(1);
    let step = chunk_elems * size;
    let mut cuts: Vec<(TrimCut, u64)> = Vec::new();
    for share in method.trim_shares() {
        let base = base.ok_or(MathError::MissingBase)?;
        let found = radix_cuts(dtype, inputs, base, share, chunk_elems)?;
        cuts.extend(found.into_iter().map(|cut| (cut, 0)));
    }
    let dare = match (method.dare(), base) {
        (Some(dare), Some(base)) => Some(dare_tensor(dtype, dare, name, inputs, base, step)?),
        _ => None,
    };
    let della = match (method.della(), base) {
        (Some(della), Some(base)) => Some(della_tensor(dtype, della, (name, shape), inputs, base)?),
        _ => None,
    };
    let mut out = vec![0u8; len];
    for start in (0..len.max(1)).step_by(step) {
        let end = (start + step).min(len);
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[start..end]).collect();
        let kept = match &della {
            Some((drops, _)) => della_bits(dtype, drops, inputs, base, start..end)?,
            None => Vec::new(),
        };
        let base = base.map(|b| &b[start..end]);
        let mut trims = Vec::with_capacity(cuts.len());
        for ((cut, before), x) in cuts.iter_mut().zip(ins.iter().cycle()) {
            trims.push(cut.state(*before));
            *before += cut.count_equal(dtype, x, base.ok_or(MathError::MissingBase)?)?;
        }
        let state = ChunkState {
            trims: (!trims.is_empty()).then_some(&mut trims[..]),
            dare: dare.as_ref().map(|(masks, factors)| DareChunk {
                masks,
                factors,
                first: (start / size) as u64,
            }),
            della: della.as_ref().map(|(_, factors)| DellaChunk {
                kept: &kept,
                factors,
                offset: 0,
            }),
            geometric: None,
            rows: None,
            sce: None,
        };
        merge_chunk(
            dtype,
            method,
            &ins,
            weights,
            base,
            state,
            &mut out[start..end],
        )?;
    }
    Ok(out)
}

/// Each input's DELLA drop of tensor `name` and its rescaling factor (1 without `rescale`).
fn della_tensor(
    dtype: FloatDtype,
    (params, rescale): ((f64, f64, u64), bool),
    (name, shape): (&str, &[u64]),
    inputs: &[&[u8]],
    base: &[u8],
) -> Result<(Vec<DellaDrop>, Vec<f64>), MathError> {
    check_della(params.0, params.1)?;
    let drops = DellaDrop::per_input(params, inputs.len(), name, shape);
    let numel = (base.len() / dtype.size()) as u64;
    let mut factors = vec![1.0; inputs.len()];
    for (f, (drop, x)) in factors.iter_mut().zip(drops.iter().zip(inputs)) {
        if rescale {
            let mut norms = DellaNorms::new(dtype);
            let mut bits = Vec::new();
            let range = (0, numel);
            della_keeps(dtype, drop, 0, x, base, range, &mut bits, Some(&mut norms))?;
            *f = norms.factor();
        }
    }
    Ok((drops, factors))
}

/// Each input's DELLA bits of the elements in byte range `bytes` of the tensor, from the
/// whole slabs around them.
fn della_bits(
    dtype: FloatDtype,
    drops: &[DellaDrop],
    inputs: &[&[u8]],
    base: Option<&[u8]>,
    bytes: std::ops::Range<usize>,
) -> Result<Vec<Vec<u64>>, MathError> {
    let base = base.ok_or(MathError::MissingBase)?;
    let size = dtype.size() as u64;
    let (from, to) = (bytes.start as u64 / size, bytes.end as u64 / size);
    let numel = base.len() as u64 / size;
    let mut kept = Vec::with_capacity(drops.len());
    for (drop, x) in drops.iter().zip(inputs) {
        let slab = drop.groups.slab();
        let (first, last) = (from / slab * slab, to.div_ceil(slab) * slab);
        let r = (first * size) as usize..(last.min(numel) * size) as usize;
        let mut bits = Vec::new();
        let (x, b) = (&x[r.clone()], &base[r]);
        della_keeps(dtype, drop, first, x, b, (from, to), &mut bits, None)?;
        kept.push(bits);
    }
    Ok(kept)
}

/// Each input's DARE mask of tensor `name` and its rescaling factor (1 without `rescale`),
/// the norms fed in pieces of `step` bytes.
fn dare_tensor(
    dtype: FloatDtype,
    (density, rescale, seed): (f64, bool, u64),
    name: &str,
    inputs: &[&[u8]],
    base: &[u8],
    step: usize,
) -> Result<(Vec<DareMask>, Vec<f64>), MathError> {
    check_density(density)?;
    let masks = DareMask::per_input(seed, inputs.len(), name);
    let threshold = keep_threshold(density);
    let mut factors = vec![1.0; inputs.len()];
    for (f, (mask, x)) in factors
        .iter_mut()
        .zip(masks.iter().zip(inputs))
        .filter(|_| rescale)
    {
        let mut norms = DareNorms::new(dtype);
        for (j, (x, b)) in x.chunks(step).zip(base.chunks(step)).enumerate() {
            let first = (j * step / dtype.size()) as u64;
            norms.feed(dtype, mask, threshold, first, x, b)?;
        }
        *f = norms.factor();
    }
    Ok((masks, factors))
}

/// Each input's cut of `share` by the exact radix passes, fed in chunks of `chunk_elems`.
fn radix_cuts(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    base: &[u8],
    share: TrimShare,
    chunk_elems: usize,
) -> Result<Vec<TrimCut>, MathError> {
    let size = dtype.size();
    let (numel, step) = (
        inputs.first().map_or(0, |x| x.len()) / size,
        chunk_elems * size,
    );
    let mut cuts = Vec::with_capacity(inputs.len());
    for input in inputs {
        let mut f = TrimFinder::new(key_bits(dtype), numel as u64, share)?;
        while f.pass_needed() {
            for (x, b) in input.chunks(step).zip(base.chunks(step)) {
                f.feed(dtype, x, b)?;
            }
            f.end_pass()?;
        }
        cuts.push(f.finish()?);
    }
    Ok(cuts)
}

/// A validated method with what its kernel needs.
enum Kernel<'a> {
    SignConsistent {
        renormalize: bool,
    },
    Linear,
    Ties {
        base: &'a [u8],
        trims: Option<&'a mut [TrimState]>,
        scale: f64,
        renormalize: bool,
    },
    Task {
        base: &'a [u8],
        task: task::TaskKernel<'a>,
    },
}

impl<'a> Kernel<'a> {
    /// Checks what `method` needs for `k` inputs and takes it.
    fn new(
        method: &Method,
        k: usize,
        weights: &[f64],
        base: Option<&'a [u8]>,
        state: ChunkState<'a>,
    ) -> Result<Kernel<'a>, MathError> {
        match *method {
            Method::SignConsistent { renormalize } => Ok(Kernel::SignConsistent { renormalize }),
            Method::Linear => Ok(Kernel::Linear),
            Method::Ties {
                density,
                scale,
                renormalize,
            } => {
                check_density(density)?;
                check_scale(scale)?;
                let base = base.ok_or(MathError::MissingBase)?;
                let trims = ties_trims(density, k, state.trims)?;
                Ok(Kernel::Ties {
                    base,
                    trims,
                    scale,
                    renormalize,
                })
            }
            Method::TaskVector(tv) => {
                match tv.sparsify {
                    Sparsify::Dare { density, .. } => check_density(density)?,
                    Sparsify::Breadcrumbs { density, gamma } => {
                        TrimShare::Breadcrumbs {
                            density,
                            gamma,
                            outliers: true,
                        }
                        .check()?;
                    }
                    Sparsify::Della {
                        density, epsilon, ..
                    } => check_della(density, epsilon)?,
                    Sparsify::None => {}
                }
                check_scale(tv.scale)?;
                let base = base.ok_or(MathError::MissingBase)?;
                let cuts = method.trim_shares().len();
                let trims = cut_states(cuts, k, state.trims)?;
                let chunk = (state.dare, state.della);
                let task = task::TaskKernel::new(&tv, k, weights, chunk, trims)?;
                Ok(Kernel::Task { base, task })
            }
            Method::Geometric(_) => Err(MathError::Protocol(
                "geometric merges are combined by geometric::combine_chunk",
            )),
            Method::Sce { .. } => Err(MathError::Protocol("sce is merged by sce::sce_chunk")),
        }
    }
}

fn check_scale(scale: f64) -> Result<(), MathError> {
    if !scale.is_finite() {
        return Err(MathError::InvalidParameter {
            name: "scale",
            value: scale.to_string(),
            expected: "scale must be a finite number (default 1.0)",
        });
    }
    Ok(())
}

/// The trim states of a breadcrumbs kernel: `cuts` (0 or 2) per input.
fn cut_states(
    cuts: usize,
    k: usize,
    trims: Option<&mut [TrimState]>,
) -> Result<Option<&mut [TrimState]>, MathError> {
    match trims {
        None if cuts == 0 => Ok(None),
        Some(t) if t.len() == cuts * k => Ok(Some(t)),
        Some(t) => Err(MathError::LengthMismatch {
            what: "trim states (one per selected checkpoint and cut)",
            expected: cuts * k,
            actual: t.len(),
        }),
        None => Err(MathError::Protocol(
            "breadcrumbs with density < 1 needs two TrimStates per input (from TrimFinder)",
        )),
    }
}

/// The trim states a `ties` kernel takes: one per input when it trims (density < 1).
fn ties_trims(
    density: f64,
    k: usize,
    trims: Option<&mut [TrimState]>,
) -> Result<Option<&mut [TrimState]>, MathError> {
    match trims {
        Some(t) if t.len() != k => Err(MathError::LengthMismatch {
            what: "trim states (one per selected checkpoint)",
            expected: k,
            actual: t.len(),
        }),
        Some(t) => Ok(Some(t)),
        None if density >= 1.0 => Ok(None),
        None => Err(MathError::Protocol(
            "ties with density < 1 needs one TrimState per input (from TrimFinder)",
        )),
    }
}

simd::dispatch! {
    /// [`kernels::run`] compiled for AVX-512, AVX2 or the baseline, whichever the CPU has. No
    /// FMA: every copy does the same operations in the same order and gives the same bits.
    fn dispatch(
        dtype: FloatDtype,
        kernel: Kernel,
        inputs: &[&[u8]],
        weights: &[f64],
        out: &mut [u8],
    );
    ["avx512f"] => kernels::run_portable,
    ["avx2"] => kernels::run_avx2,
    _ => kernels::run_portable,
}
