//! The block of mergekit's task-vector family (`task_arithmetic`, `dare_linear`, `dare_ties`,
//! `breadcrumbs`, `breadcrumbs_ties`; the rules are in the parent module's docs): per input,
//! δ_i in the working precision, the DARE mask and rescaling or breadcrumbs' two cuts, the
//! weight; then the plain sum or TIES's election and disjoint
//! sum, the normalisation and the scale. Like `kernels`, loops run over whole blocks with
//! the inputs outside and no data-dependent branches.

use super::bits::Bits;
use super::della::bit;
use super::kernels::{only, ties_result};
use super::{
    keep_threshold, DareChunk, DareMask, DellaChunk, Sparsify, TaskVector, TrimState, BLOCK,
};
use crate::math::MathError;

/// Below this |Σ w_i| mergekit divides by 1 instead (its linear guard).
const WEIGHT_SUM_EPS: f64 = 1e-8;

/// A validated task-vector method for one chunk.
pub(super) struct TaskKernel<'a> {
    consensus: bool,
    scale: f64,
    normalize: bool,
    /// Σ w_i (guarded), the divisor of the plain sum with `normalize`.
    weight_sum: f64,
    dare: Option<DareBlock<'a>>,
    della: Option<DellaChunk<'a>>,
    /// Breadcrumbs with density < 1: per input its state of the cut below the kept band
    /// (the first K), then of the one above it (the next K).
    crumbs: Option<&'a mut [TrimState]>,
}

/// The DARE drop of a chunk: masks, factors and where the chunk starts.
struct DareBlock<'a> {
    masks: &'a [DareMask],
    factors: &'a [f64],
    first: u64,
    threshold: u64,
}

impl<'a> TaskKernel<'a> {
    /// `chunk`: the chunk's DARE state, which a DARE method that drops (density < 1) needs.
    pub(super) fn new(
        tv: &TaskVector,
        k: usize,
        weights: &[f64],
        (chunk, della): (Option<DareChunk<'a>>, Option<DellaChunk<'a>>),
        crumbs: Option<&'a mut [TrimState]>,
    ) -> Result<TaskKernel<'a>, MathError> {
        let dare = match tv.sparsify {
            Sparsify::Dare { density, .. } if density < 1.0 => {
                Some(DareBlock::new(chunk, k, density)?)
            }
            _ => None,
        };
        let della = match tv.sparsify {
            Sparsify::Della { density, .. } if density < 1.0 => Some(della_chunk(della, k)?),
            _ => None,
        };
        let sum: f64 = weights.iter().sum();
        Ok(TaskKernel {
            consensus: tv.consensus,
            scale: tv.scale,
            normalize: tv.normalize,
            weight_sum: if sum.abs() < WEIGHT_SUM_EPS { 1.0 } else { sum },
            dare,
            della,
            crumbs,
        })
    }
}

impl TaskKernel<'_> {
    /// When nothing is dropped (no DARE, DELLA or breadcrumbs cut): whether the sum is
    /// TIES's election, `normalize`, the scale, and the plain sum's divisor; for the blocks
    /// that read their inputs in place (`avx2::task_in_place32`).
    pub(super) fn dense(&self) -> Option<(bool, bool, f64, f64)> {
        let dense = self.dare.is_none() && self.della.is_none() && self.crumbs.is_none();
        let div = if self.normalize { self.weight_sum } else { 1.0 };
        // `ties_result`'s guard, which the portable plain sum passes `div` through.
        let div = if div != 0.0 { div } else { 1.0 };
        dense.then_some((self.consensus, self.normalize, self.scale, div))
    }
}

/// The chunk's DELLA state, which a DELLA method that drops (density < 1) needs.
fn della_chunk(della: Option<DellaChunk>, k: usize) -> Result<DellaChunk, MathError> {
    let c = della.ok_or(MathError::Protocol(
        "a DELLA method with density < 1 needs the chunk's kept bits (ChunkState::della)",
    ))?;
    for (what, len) in [
        ("DELLA bits", c.kept.len()),
        ("DELLA factors", c.factors.len()),
    ] {
        if len != k {
            return Err(MathError::LengthMismatch {
                what,
                expected: k,
                actual: len,
            });
        }
    }
    Ok(c)
}

impl<'a> DareBlock<'a> {
    fn new(chunk: Option<DareChunk<'a>>, k: usize, density: f64) -> Result<Self, MathError> {
        let c = chunk.ok_or(MathError::Protocol(
            "a DARE method with density < 1 needs the chunk's masks (ChunkState::dare)",
        ))?;
        for (what, len) in [
            ("DARE masks", c.masks.len()),
            ("DARE factors", c.factors.len()),
        ] {
            if len != k {
                return Err(MathError::LengthMismatch {
                    what,
                    expected: k,
                    actual: len,
                });
            }
        }
        Ok(DareBlock {
            masks: c.masks,
            factors: c.factors,
            first: c.first,
            threshold: keep_threshold(density),
        })
    }
}

/// The first `n` elements of a block starting at element `start` of the chunk (the cuts'
/// states see exactly those); `wd` holds each input's w_i δ_i (dropped and rescaled) between
/// the passes.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn task_block<B: Bits>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    (start, n): (usize, usize),
    weights: &[f64],
    t: &mut TaskKernel,
    wd: &mut [[f64; BLOCK]],
    merged: &mut [f64; BLOCK],
) {
    let k = xs.len();
    for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
        let d = &mut wd[i];
        for e in 0..BLOCK {
            d[e] = x[e].delta(base[e]).0;
        }
        if let Some(c) = &t.della {
            let (kept, r, at) = (&c.kept[i], c.factors[i], c.offset + start);
            for (e, v) in d.iter_mut().enumerate().take(n) {
                // mergekit: (δ · mask) · (‖δ‖₁ / ‖δ · mask‖₁), then the weight.
                *v = only(bit(kept, at + e), *v) * r;
            }
        }
        if let Some(states) = t.crumbs.as_deref_mut() {
            let (below, above) = states.split_at_mut(k);
            crumbs_block(x, base, n, &mut below[i], &mut above[i], d);
        }
        if let Some(m) = &t.dare {
            let (mask, r, at) = (&m.masks[i], m.factors[i], m.first + start as u64);
            let mut kept = [false; BLOCK];
            mask.keep_block(at, m.threshold, &mut kept);
            for (v, &keep) in d.iter_mut().zip(&kept) {
                // mergekit: (δ · mask) · (‖δ‖₁ / ‖δ · mask‖₁), then the weight.
                *v = only(keep, *v) * r;
            }
        }
        for v in d.iter_mut() {
            *v *= w;
        }
    }
    match (t.consensus, t.normalize) {
        (true, true) => elected_sum::<B, true>(wd, base, weights, t.scale, merged),
        (true, false) => elected_sum::<B, false>(wd, base, weights, t.scale, merged),
        (false, normalize) => {
            let div = if normalize { t.weight_sum } else { 1.0 };
            plain_sum(wd, base, div, t.scale, merged)
        }
    }
}

/// Breadcrumbs' drop of one input's δ over the first `n` elements: kept when inside the cut
/// below the kept band and not inside the one above it (the outliers). Both states see every
/// element, kept or not, to stay in step.
#[inline(always)]
fn crumbs_block<B: Bits>(
    x: &[B; BLOCK],
    base: &[B; BLOCK],
    n: usize,
    below: &mut TrimState,
    above: &mut TrimState,
    d: &mut [f64; BLOCK],
) {
    let mut key = [B::Int::default(); BLOCK];
    for e in 0..BLOCK {
        key[e] = x[e].delta(base[e]).1;
    }
    let (mut inside, mut outlier) = ([false; BLOCK], [false; BLOCK]);
    below.mask::<B>(&key[..n], &mut inside[..n]);
    above.mask::<B>(&key[..n], &mut outlier[..n]);
    for e in 0..BLOCK {
        d[e] = only(inside[e] & !outlier[e], d[e]);
    }
}

/// base + scale · (Σ w_i δ_i) / div; Θ0 bit for bit where every w_i δ_i is 0.
#[inline(always)]
fn plain_sum<B: Bits>(
    wd: &[[f64; BLOCK]],
    base: &[B; BLOCK],
    div: f64,
    scale: f64,
    merged: &mut [f64; BLOCK],
) {
    let (mut mixed, mut any) = ([0.0f64; BLOCK], [false; BLOCK]);
    for d in wd {
        for e in 0..BLOCK {
            mixed[e] += d[e];
            any[e] |= d[e] != 0.0;
        }
    }
    for e in 0..BLOCK {
        merged[e] = ties_result::<true>(any[e], mixed[e], div, base[e].value(), scale);
    }
}

/// TIES's election by the sign of Σ w_i δ_i (+ for an exact 0), the sum of the agreeing
/// non-zero w_i δ_i, divided by their weights with `NORMALIZE` (by 1 when those sum to 0).
#[inline(always)]
fn elected_sum<B: Bits, const NORMALIZE: bool>(
    wd: &[[f64; BLOCK]],
    base: &[B; BLOCK],
    weights: &[f64],
    scale: f64,
    merged: &mut [f64; BLOCK],
) {
    let mut elected = [0.0f64; BLOCK];
    for d in wd {
        for e in 0..BLOCK {
            elected[e] += d[e];
        }
    }
    let (mut mixed, mut kept_w) = ([0.0f64; BLOCK], [0.0f64; BLOCK]);
    let mut any = [false; BLOCK];
    for (d, &w) in wd.iter().zip(weights) {
        for e in 0..BLOCK {
            let hit = (d[e] != 0.0) & ((d[e] > 0.0) == (elected[e] >= 0.0));
            mixed[e] += only(hit, d[e]);
            if NORMALIZE {
                kept_w[e] += only(hit, w);
            }
            any[e] |= hit;
        }
    }
    for e in 0..BLOCK {
        merged[e] = ties_result::<NORMALIZE>(any[e], mixed[e], kept_w[e], base[e].value(), scale);
    }
}
