//! The block loops of the merge rules (see the parent module for the rules themselves).
//!
//! The kernels run over blocks of [`BLOCK`] elements that stay in the L1 cache. Each input's
//! block is decoded once; every loop then runs over the elements of the block with the
//! checkpoint index outside, and nothing in it branches on the data (weights have near random
//! signs; a mispredicted branch per input per element costs more than the arithmetic), so LLVM
//! vectorises it. Everything here is `#[inline(always)]` down from [`run`], so that each copy
//! `simd::dispatch!` makes of it is compiled for its instruction set throughout. The two rules
//! LLVM does not vectorise well, `sign_consistent` and untrimmed `ties` on 32-bit bits, have
//! AVX2 blocks of their own (`super::avx2`), which [`run_avx2`] uses, as it does the AVX2
//! block of the task vectors that drop nothing on whole F32 blocks; the AVX-512 copy keeps
//! the portable blocks (16 lanes in 32 registers; not measured here, these machines have no
//! AVX-512).

use super::bits::{load_bits32, load_bits64, Bits};
use super::task::task_block;
use super::{Kernel, TrimState, BLOCK, LANES};
use crate::math::dtype::{encode, FloatDtype};

/// [`run`] with the portable blocks only.
#[inline(always)]
pub(super) fn run_portable(
    dtype: FloatDtype,
    kernel: Kernel,
    inputs: &[&[u8]],
    weights: &[f64],
    out: &mut [u8],
) {
    run::<false>(dtype, kernel, inputs, weights, out)
}

/// [`run`] with the AVX2 blocks where there are some: compiled for AVX2, so a caller off an
/// AVX2 function must say `unsafe` (and `simd::dispatch!` calls it only on AVX2 CPUs).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) fn run_avx2(
    dtype: FloatDtype,
    kernel: Kernel,
    inputs: &[&[u8]],
    weights: &[f64],
    out: &mut [u8],
) {
    run::<true>(dtype, kernel, inputs, weights, out)
}

/// The block loop over one chunk: decode each input's block, run the rule, encode the result.
/// `AVX2`: take the blocks of `super::avx2`; private, so that only [`run_avx2`] says true.
#[inline(always)]
fn run<const AVX2: bool>(
    dtype: FloatDtype,
    kernel: Kernel,
    inputs: &[&[u8]],
    weights: &[f64],
    out: &mut [u8],
) {
    if dtype == FloatDtype::F64 {
        run_bits::<u64, AVX2>(dtype, kernel, inputs, weights, out, |x, o| {
            load_bits64(x, o)
        });
    } else {
        run_bits::<u32, AVX2>(dtype, kernel, inputs, weights, out, |x, o| {
            load_bits32(dtype, x, o)
        });
    }
}

#[inline(always)]
fn run_bits<B: Bits, const AVX2: bool>(
    dtype: FloatDtype,
    mut kernel: Kernel,
    inputs: &[&[u8]],
    weights: &[f64],
    out: &mut [u8],
    load: impl Fn(&[u8], &mut [B]),
) {
    let size = dtype.size();
    let numel = out.len() / size;
    let k = inputs.len();
    let mut xs = vec![[B::default(); BLOCK]; k];
    let mut base = [B::default(); BLOCK];
    let mut merged = [0.0f64; BLOCK];
    let per_input = |yes: bool| if yes { k } else { 0 };
    let is_ties = matches!(kernel, Kernel::Ties { .. });
    let is_task = matches!(kernel, Kernel::Task { .. });
    let mut ties = TiesScratch {
        ds: vec![[0.0; BLOCK]; per_input(is_ties || is_task)],
        keep: vec![[false; BLOCK]; per_input(is_ties)],
    };
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        if AVX2 && n == BLOCK && in_place(dtype, &kernel, inputs, start, weights, &mut merged) {
            encode(dtype, &merged[..n], &mut out[bytes]);
            continue;
        }
        for (x, input) in xs.iter_mut().zip(inputs) {
            load(&input[bytes.clone()], &mut x[..n]);
        }
        match &mut kernel {
            Kernel::SignConsistent { renormalize } => {
                sign_consistent::<B, AVX2>(&xs, n, weights, *renormalize, &mut merged)
            }
            Kernel::Linear => linear_block(&xs, n, weights, &mut merged),
            Kernel::Ties {
                base: base_bytes,
                trims,
                scale,
                renormalize,
            } => {
                load(&base_bytes[bytes.clone()], &mut base[..n]);
                let trims = trims.as_deref_mut();
                let (b, s, m) = (&base, *scale, &mut merged);
                if trims.is_none() {
                    ties_untrimmed::<B, AVX2>(&xs, b, n, weights, s, *renormalize, m)
                } else if *renormalize {
                    ties_block::<B, true>(&xs, b, n, trims, weights, s, &mut ties, m)
                } else {
                    ties_block::<B, false>(&xs, b, n, trims, weights, s, &mut ties, m)
                }
            }
            Kernel::Task {
                base: base_bytes,
                task,
            } => {
                load(&base_bytes[bytes.clone()], &mut base[..n]);
                let at = (start, n);
                task_block(&xs, &base, at, weights, task, &mut ties.ds, &mut merged)
            }
        }
        encode(dtype, &merged[..n], &mut out[bytes]);
    }
}

/// `sign_consistent`, untrimmed `ties` or a task-vector merge that drops nothing on a whole
/// block of F32 read in place (`avx2::sign_consistent_in_place32`,
/// `avx2::ties_untrimmed_in_place32`, `avx2::task_in_place32`); false, computing nothing, for
/// any other kernel or dtype. Call only from the AVX2 copy of the block loop.
#[inline(always)]
fn in_place(
    dtype: FloatDtype,
    kernel: &Kernel,
    inputs: &[&[u8]],
    start: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if dtype == FloatDtype::F32 {
        use super::avx2::{sign_consistent_in_place32, ties_untrimmed_in_place32};
        let from = start * 4;
        // SAFETY (every call below): only the AVX2 block loop (`run_avx2`, an AVX2 function) calls
        // this.
        match kernel {
            Kernel::SignConsistent { renormalize } => {
                unsafe {
                    if *renormalize {
                        sign_consistent_in_place32::<true>(inputs, from, weights, merged)
                    } else {
                        sign_consistent_in_place32::<false>(inputs, from, weights, merged)
                    }
                }
                return true;
            }
            Kernel::Ties {
                base,
                trims: None,
                scale,
                renormalize,
            } => {
                let w = (weights, *scale);
                unsafe {
                    if *renormalize {
                        ties_untrimmed_in_place32::<true>(inputs, base, from, w, merged)
                    } else {
                        ties_untrimmed_in_place32::<false>(inputs, base, from, w, merged)
                    }
                }
                return true;
            }
            Kernel::Task { base, task } => {
                use super::avx2::task_in_place32;
                let Some((consensus, normalize, scale, div)) = task.dense() else {
                    return false;
                };
                let sums = (weights, scale, div);
                unsafe {
                    match (consensus, normalize) {
                        (true, true) => {
                            task_in_place32::<true, true>(inputs, base, from, sums, merged)
                        }
                        (true, false) => {
                            task_in_place32::<true, false>(inputs, base, from, sums, merged)
                        }
                        (false, _) => {
                            task_in_place32::<false, false>(inputs, base, from, sums, merged)
                        }
                    }
                }
                return true;
            }
            _ => {}
        }
    }
    false
}

/// `v` if `keep`, else +0.0, as a bit mask: written as a select, LLVM turns `sum += select`
/// into a masked store, which is many times slower than this and an unconditional add.
#[inline(always)]
pub(super) fn only(keep: bool, v: f64) -> f64 {
    f64::from_bits(v.to_bits() & (keep as u64).wrapping_neg())
}

/// The lanes `c..c + LANES` of a block (the block is a whole number of LANES).
#[inline(always)]
fn lanes<T>(x: &[T; BLOCK], c: usize) -> &[T; LANES] {
    x[c..c + LANES]
        .try_into()
        .expect("BLOCK is a multiple of LANES")
}

/// The same, to write (fixed-size, so the per-lane stores carry no bounds checks).
#[inline(always)]
fn lanes_mut<T>(x: &mut [T; BLOCK], c: usize) -> &mut [T; LANES] {
    (&mut x[c..c + LANES])
        .try_into()
        .expect("BLOCK is a multiple of LANES")
}

/// The `sign_consistent` block: the AVX2 one for 32-bit bits when `AVX2`, else the portable one.
#[inline(always)]
fn sign_consistent<B: Bits, const AVX2: bool>(
    xs: &[[B; BLOCK]],
    n: usize,
    weights: &[f64],
    renormalize: bool,
    merged: &mut [f64; BLOCK],
) {
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(xs)) = (AVX2, B::as_bits32(xs)) {
        use super::avx2::sign_consistent_block32;
        // SAFETY: AVX2 = true only in `run_avx2`, an AVX2 function: the CPU has AVX2.
        unsafe {
            if renormalize {
                sign_consistent_block32::<true>(xs, n, weights, merged)
            } else {
                sign_consistent_block32::<false>(xs, n, weights, merged)
            }
        }
        return;
    }
    if renormalize {
        sign_consistent_block::<B, true>(xs, n, weights, merged)
    } else {
        sign_consistent_block::<B, false>(xs, n, weights, merged)
    }
}

/// For the first `n` elements (the rest of the block is left over from earlier blocks and
/// ignored): the `sign_consistent` rule into `merged`, then the bit-identical rule.
///
/// One pass over the inputs, in selection order, gathers everything the rule needs: the sign
/// counts, the first checkpoint of each sign, and the weighted sums of the positive and of the
/// negative values (with their weights, for renormalising). The majority then picks one sum:
/// the same additions in the same order as summing the kept values, since the others add ±0.
/// Conditions are selects and masks (never "update if"; LLVM turns those into masked stores or
/// even scatters); the class logic runs on i32 lanes for the narrow dtypes.
#[inline(always)]
pub(super) fn sign_consistent_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    n: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
) {
    let k = xs.len() as i32;
    for c in (0..n).step_by(LANES) {
        let (mut pos, mut neg) = ([0i32; LANES], [0i32; LANES]);
        // k − (selection-order index of the first positive / negative / zero input), 0 if
        // none: the largest k − i over the inputs of that sign.
        let (mut rank_pos, mut rank_neg) = ([0i32; LANES], [0i32; LANES]);
        let mut rank_zero = [0i32; LANES];
        let (mut sum_pos, mut sum_neg) = ([0.0f64; LANES], [0.0f64; LANES]);
        let (mut w_pos, mut w_neg) = ([0.0f64; LANES], [0.0f64; LANES]);
        let mut same = [true; LANES];
        let first = lanes(&xs[0], c);
        for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
            let r = k - i as i32;
            let x = lanes(x, c);
            for l in 0..LANES {
                let (p, q) = (x[l].is_pos(), x[l].is_neg());
                pos[l] += p as i32;
                neg[l] += q as i32;
                rank_pos[l] = rank_pos[l].max(r & -(p as i32));
                rank_neg[l] = rank_neg[l].max(r & -(q as i32));
                rank_zero[l] = rank_zero[l].max(r & -(!(p | q) as i32));
                let v = x[l].value();
                sum_pos[l] += w * v.max(0.0);
                sum_neg[l] += w * v.min(0.0);
                if RENORMALIZE {
                    w_pos[l] += only(p, w);
                    w_neg[l] += only(q, w);
                }
                same[l] &= x[l] == first[l];
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            // The majority sign has the largest count; among equal counts the one whose first
            // checkpoint comes first in selection order (the tie rule) — one comparison
            // key, count·(k+1) + rank, distinct between the classes that occur.
            let kp = pos[l] * (k + 1) + rank_pos[l];
            let kn = neg[l] * (k + 1) + rank_neg[l];
            let kz = (k - pos[l] - neg[l]) * (k + 1) + rank_zero[l];
            let p_wins = kp > kn && kp > kz;
            let n_wins = kn > kp && kn > kz;
            let (sum, kept_w) = if p_wins {
                (sum_pos[l], w_pos[l])
            } else {
                (sum_neg[l], w_neg[l])
            };
            let v = match (RENORMALIZE, kept_w != 0.0) {
                (false, _) => sum,
                (true, true) => sum / kept_w,
                // Kept weights summing to 0: the rule's 0.
                (true, false) => 0.0,
            };
            // Zero wins: the kept values are all zero, and so is their sum.
            let v = if p_wins | n_wins { v } else { 0.0 };
            // The bit-identical rule: widening is exact and re-encoding a widened value gives
            // back its bits, −0.0 included.
            out[l] = if same[l] { first[l].value() } else { v };
        }
    }
}

#[inline(always)]
fn linear_block<B: Bits>(xs: &[[B; BLOCK]], n: usize, weights: &[f64], merged: &mut [f64; BLOCK]) {
    for c in (0..n).step_by(LANES) {
        let mut sum = [0.0f64; LANES];
        let mut same = [true; LANES];
        let first = lanes(&xs[0], c);
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                sum[l] += w * x[l].value();
                same[l] &= x[l] == first[l];
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            out[l] = if same[l] { first[l].value() } else { sum[l] };
        }
    }
}

/// `ties` for the first `n` elements of a block, in whole-block passes (the trim masks are
/// sequential per input, so the inputs are the outer loop here). `scratch` holds each
/// input's δ and trim mask between the pass that elects the sign and the one that sums.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn ties_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    n: usize,
    mut trims: Option<&mut [TrimState]>,
    weights: &[f64],
    scale: f64,
    scratch: &mut TiesScratch,
    merged: &mut [f64; BLOCK],
) {
    let mut elected_sum = [0.0f64; BLOCK];
    for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
        let (d, keep) = (&mut scratch.ds[i], &mut scratch.keep[i]);
        let mut key = [B::Int::default(); BLOCK];
        for e in 0..BLOCK {
            d[e] = x[e].delta(base[e]).0;
        }
        for e in 0..BLOCK {
            key[e] = x[e].delta(base[e]).1;
        }
        match trims.as_deref_mut() {
            // Every state must see every element, kept or not, to stay in step.
            Some(t) => t[i].mask::<B>(&key[..n], &mut keep[..n]),
            None => *keep = [true; BLOCK],
        }
        for e in 0..BLOCK {
            elected_sum[e] += only(keep[e], w * d[e]);
        }
    }
    let (mut mixed, mut kept_w) = ([0.0f64; BLOCK], [0.0f64; BLOCK]);
    let mut any = [false; BLOCK];
    for ((d, keep), &w) in scratch.ds.iter().zip(&scratch.keep).zip(weights) {
        for e in 0..BLOCK {
            // An exact zero sum elects +; a trimmed or zero δ never matches.
            let hit = keep[e] & (d[e] != 0.0) & ((d[e] > 0.0) == (elected_sum[e] >= 0.0));
            mixed[e] += only(hit, w * d[e]);
            if RENORMALIZE {
                kept_w[e] += only(hit, w);
            }
            any[e] |= hit;
        }
    }
    for e in 0..BLOCK {
        merged[e] = ties_result::<RENORMALIZE>(any[e], mixed[e], kept_w[e], base[e].value(), scale);
    }
}

/// One merged `ties` element from the sums over its surviving δ.
#[inline(always)]
pub(super) fn ties_result<const RENORMALIZE: bool>(
    any: bool,
    mixed: f64,
    kept_w: f64,
    base: f64,
    scale: f64,
) -> f64 {
    // Renormalising divides by the kept weights, by 1 where they sum to 0.
    let denom = if RENORMALIZE && kept_w != 0.0 {
        kept_w
    } else {
        1.0
    };
    // Nothing survives: Θ0 exactly, bit for bit (−0.0 included).
    if any {
        base + scale * (mixed / denom)
    } else {
        base
    }
}

/// The untrimmed `ties` block: the AVX2 one for 32-bit bits when `AVX2`, else the portable one.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn ties_untrimmed<B: Bits, const AVX2: bool>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    n: usize,
    weights: &[f64],
    scale: f64,
    renormalize: bool,
    merged: &mut [f64; BLOCK],
) {
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(xs), Some([base])) = (
        AVX2,
        B::as_bits32(xs),
        B::as_bits32(std::slice::from_ref(base)),
    ) {
        use super::avx2::ties_untrimmed_block32;
        // SAFETY: AVX2 = true only in `run_avx2`, an AVX2 function: the CPU has AVX2.
        unsafe {
            if renormalize {
                ties_untrimmed_block32::<true>(xs, base, n, weights, scale, merged)
            } else {
                ties_untrimmed_block32::<false>(xs, base, n, weights, scale, merged)
            }
        }
        return;
    }
    if renormalize {
        ties_untrimmed_block::<B, true>(xs, base, n, weights, scale, merged)
    } else {
        ties_untrimmed_block::<B, false>(xs, base, n, weights, scale, merged)
    }
}

/// `ties` with nothing trimmed (density 1): [`ties_block`] with every δ kept, lane by lane
/// with the sums in registers, and δ taken again in the second pass instead of stored (the
/// trim masks, which need the inputs as the outer loop, are not needed here). Same operations
/// in the same order, so the same bits.
#[inline(always)]
pub(super) fn ties_untrimmed_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    n: usize,
    weights: &[f64],
    scale: f64,
    merged: &mut [f64; BLOCK],
) {
    for c in (0..n).step_by(LANES) {
        let b = lanes(base, c);
        let mut elected_sum = [0.0f64; LANES];
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                elected_sum[l] += w * x[l].delta(b[l]).0;
            }
        }
        let (mut mixed, mut kept_w) = ([0.0f64; LANES], [0.0f64; LANES]);
        let mut any = [false; LANES];
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                let d = x[l].delta(b[l]).0;
                let hit = (d != 0.0) & ((d > 0.0) == (elected_sum[l] >= 0.0));
                mixed[l] += only(hit, w * d);
                if RENORMALIZE {
                    kept_w[l] += only(hit, w);
                }
                any[l] |= hit;
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            out[l] = ties_result::<RENORMALIZE>(any[l], mixed[l], kept_w[l], b[l].value(), scale);
        }
    }
}

/// Per-input working arrays of the ties kernel: δ and which δ survive trimming (the
/// task-vector kernel keeps its w_i δ_i in `ds`).
struct TiesScratch {
    ds: Vec<[f64; BLOCK]>,
    keep: Vec<[bool; BLOCK]>,
}
