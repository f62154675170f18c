//! Blocks of the merge kernels for 32-bit element bits (F32, and F16/BF16 widened) written
//! with AVX2 intrinsics: `sign_consistent` and untrimmed `ties`, each also in a copy that reads
//! whole F32 blocks where they lie in the mapped chunks, and the task vectors with nothing
//! dropped, in that copy only. The portable blocks (`kernels::sign_consistent_block`,
//! `kernels::ties_untrimmed_block`, `task::task_block`) are what LLVM makes of plain Rust, and
//! for these rules it spills accumulators and finishes each lane in scalar code, or (the task
//! vectors) stores each input's w_i δ_i to read it back; these keep eight elements in
//! registers from the loads to the stores.
//!
//! Each does the operations of its portable block, in the same order and without FMA, so the
//! two give the same bits (`tests::avx2_blocks_give_the_bytes_of_the_portable_kernels`). For
//! `sign_consistent`:
//! - the class of an element from its bits with signed 32-bit compares (> 0 positive; with the
//!   sign bit flipped, > 0 negative; else zero, −0.0 included), counts and first ranks as i32;
//! - per input, in selection order, `sum += w * max(v, 0)` and `sum += w * min(v, 0)` in f64.
//!   Where `v` is ±0 the term is a zero whose sign cannot reach the result: the sums start at
//!   +0.0, and adding a zero of either sign to +0.0 or to a non-zero sum changes nothing;
//! - the kept weights as masked adds, the choice as blends.

#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;

use super::BLOCK;

/// Elements per step: one 256-bit vector of 32-bit bits, two of f64.
const STEP: usize = 8;

/// The `sign_consistent` rule for the first `n` elements of a block of 32-bit bits (see the
/// module docs); `merged` gets the widened results. `n` need not be a multiple of [`STEP`]:
/// the rest of the block is computed too and ignored, as in the portable block.
#[target_feature(enable = "avx2")]
pub(super) fn sign_consistent_block32<const RENORMALIZE: bool>(
    xs: &[[u32; BLOCK]],
    n: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
) {
    let at = |x: &[u32; BLOCK], c: usize| -> __m256i {
        let lanes: &[u32; STEP] = x[c..c + STEP].try_into().expect("BLOCK is a multiple of 8");
        // SAFETY: `lanes` is 8 u32, one unaligned 256-bit load.
        unsafe { _mm256_loadu_si256(lanes.as_ptr().cast()) }
    };
    sign_consistent_lanes::<RENORMALIZE, _>(xs, n, weights, merged, at)
}

/// [`sign_consistent_block32`] for a whole block of F32 elements read where they are: the
/// `BLOCK` elements from byte `from` of each input, without copying them into a block first
/// (the copy was a fifth of a merge's CPU time). Same operations, so the same bits.
#[target_feature(enable = "avx2")]
pub(super) fn sign_consistent_in_place32<const RENORMALIZE: bool>(
    xs: &[&[u8]],
    from: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
) {
    sign_consistent_lanes::<RENORMALIZE, _>(xs, BLOCK, weights, merged, |x, c| in_place(x, from, c))
}

/// The eight elements from element `c` of the block that starts at byte `from` of `x`.
#[inline]
#[target_feature(enable = "avx2")]
fn in_place(x: &&[u8], from: usize, c: usize) -> __m256i {
    let at = from + 4 * c;
    let lanes: &[u8; 4 * STEP] = x[at..at + 4 * STEP].try_into().expect("32 bytes");
    // SAFETY: `lanes` is 32 bytes, one unaligned 256-bit load.
    unsafe { _mm256_loadu_si256(lanes.as_ptr().cast()) }
}

/// The body of the `sign_consistent` blocks, over inputs that `at(input, c)` reads the bits
/// of eight elements of (from element `c` of the block on).
#[inline]
#[target_feature(enable = "avx2")]
fn sign_consistent_lanes<const RENORMALIZE: bool, X>(
    xs: &[X],
    n: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
    at: impl Fn(&X, usize) -> __m256i,
) {
    let k = xs.len() as i32;
    let sign = _mm256_set1_epi32(i32::MIN);
    let zero_i = _mm256_setzero_si256();
    let zero = _mm256_setzero_pd();
    for c in (0..n).step_by(STEP) {
        let at = |x: &X| at(x, c);
        let first = at(&xs[0]);
        let (mut pos, mut neg) = (zero_i, zero_i);
        let (mut rank_pos, mut rank_neg, mut rank_zero) = (zero_i, zero_i, zero_i);
        let mut differ = zero_i;
        let (mut sum_pos, mut sum_neg) = ([zero; 2], [zero; 2]);
        let (mut w_pos, mut w_neg) = ([zero; 2], [zero; 2]);
        for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
            let x = at(x);
            let rank = _mm256_set1_epi32(k - i as i32);
            let p = _mm256_cmpgt_epi32(x, zero_i);
            let q = _mm256_cmpgt_epi32(_mm256_xor_si256(x, sign), zero_i);
            // Masks are −1 where set: subtracting counts.
            pos = _mm256_sub_epi32(pos, p);
            neg = _mm256_sub_epi32(neg, q);
            rank_pos = _mm256_max_epi32(rank_pos, _mm256_and_si256(p, rank));
            rank_neg = _mm256_max_epi32(rank_neg, _mm256_and_si256(q, rank));
            let z = _mm256_andnot_si256(_mm256_or_si256(p, q), rank);
            rank_zero = _mm256_max_epi32(rank_zero, z);
            differ = _mm256_or_si256(differ, _mm256_xor_si256(x, first));
            let w = _mm256_set1_pd(w);
            let values = widen(x);
            let (p64, q64) = (masks64(p), masks64(q));
            for h in 0..2 {
                let v = values[h];
                sum_pos[h] = _mm256_add_pd(sum_pos[h], _mm256_mul_pd(w, _mm256_max_pd(v, zero)));
                sum_neg[h] = _mm256_add_pd(sum_neg[h], _mm256_mul_pd(w, _mm256_min_pd(v, zero)));
                if RENORMALIZE {
                    w_pos[h] = _mm256_add_pd(w_pos[h], _mm256_and_pd(p64[h], w));
                    w_neg[h] = _mm256_add_pd(w_neg[h], _mm256_and_pd(q64[h], w));
                }
            }
        }
        // The class keys count·(k+1) + rank, as in the portable block.
        let k1 = _mm256_set1_epi32(k + 1);
        let kp = _mm256_add_epi32(_mm256_mullo_epi32(pos, k1), rank_pos);
        let kn = _mm256_add_epi32(_mm256_mullo_epi32(neg, k1), rank_neg);
        let zeros = _mm256_sub_epi32(_mm256_sub_epi32(_mm256_set1_epi32(k), pos), neg);
        let kz = _mm256_add_epi32(_mm256_mullo_epi32(zeros, k1), rank_zero);
        let p_wins = _mm256_and_si256(_mm256_cmpgt_epi32(kp, kn), _mm256_cmpgt_epi32(kp, kz));
        let n_wins = _mm256_and_si256(_mm256_cmpgt_epi32(kn, kp), _mm256_cmpgt_epi32(kn, kz));
        let (p_wins, sign_wins) = (masks64(p_wins), masks64(_mm256_or_si256(p_wins, n_wins)));
        let same = masks64(_mm256_cmpeq_epi32(differ, zero_i));
        let firsts = widen(first);
        for h in 0..2 {
            let sum = _mm256_blendv_pd(sum_neg[h], sum_pos[h], p_wins[h]);
            let v = if RENORMALIZE {
                let kept_w = _mm256_blendv_pd(w_neg[h], w_pos[h], p_wins[h]);
                let some = _mm256_cmp_pd::<_CMP_NEQ_UQ>(kept_w, zero);
                // Kept weights summing to 0: the rule's +0.0.
                _mm256_and_pd(_mm256_div_pd(sum, kept_w), some)
            } else {
                sum
            };
            let v = _mm256_and_pd(v, sign_wins[h]);
            let out = _mm256_blendv_pd(v, firsts[h], same[h]);
            let slot: &mut [f64; 4] = (&mut merged[c + 4 * h..c + 4 * h + 4])
                .try_into()
                .expect("4 lanes");
            // SAFETY: `slot` is 4 f64, one unaligned 256-bit store.
            unsafe { _mm256_storeu_pd(slot.as_mut_ptr(), out) };
        }
    }
}

/// The eight f32s whose bits `x` holds, widened (exactly) to two vectors of four f64.
#[inline]
#[target_feature(enable = "avx2")]
fn widen(x: __m256i) -> [__m256d; 2] {
    let f = _mm256_castsi256_ps(x);
    [
        _mm256_cvtps_pd(_mm256_castps256_ps128(f)),
        _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(f)),
    ]
}

/// Eight 32-bit lane masks as two vectors of four 64-bit lane masks.
#[inline]
#[target_feature(enable = "avx2")]
fn masks64(m: __m256i) -> [__m256d; 2] {
    [
        _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm256_castsi256_si128(m))),
        _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(m))),
    ]
}

/// `ties` with nothing trimmed for the first `n` elements of a block of 32-bit bits: the
/// operations of the portable `kernels::ties_untrimmed_block` in the same order (δ in f32,
/// widened; sums in f64; no FMA), eight elements at a time.
#[target_feature(enable = "avx2")]
pub(super) fn ties_untrimmed_block32<const RENORMALIZE: bool>(
    xs: &[[u32; BLOCK]],
    base: &[u32; BLOCK],
    n: usize,
    weights: &[f64],
    scale: f64,
    merged: &mut [f64; BLOCK],
) {
    let at = |x: &[u32; BLOCK], c: usize| -> __m256 {
        let lanes: &[u32; STEP] = x[c..c + STEP].try_into().expect("BLOCK is a multiple of 8");
        // SAFETY: `lanes` is 8 u32, one unaligned 256-bit load.
        _mm256_castsi256_ps(unsafe { _mm256_loadu_si256(lanes.as_ptr().cast()) })
    };
    let sums = (weights, scale, 1.0);
    untrimmed_lanes::<true, RENORMALIZE, false, _>((xs, base), n, sums, merged, at)
}

/// [`ties_untrimmed_block32`] for a whole block of F32 elements read where they are: the
/// `BLOCK` elements from byte `from` of each input and of the base, without copying them into
/// a block first (the copy was a tenth of a density-1 merge's CPU time). Same operations, so
/// the same bits.
#[target_feature(enable = "avx2")]
pub(super) fn ties_untrimmed_in_place32<const RENORMALIZE: bool>(
    xs: &[&[u8]],
    base: &[u8],
    from: usize,
    (weights, scale): (&[f64], f64),
    merged: &mut [f64; BLOCK],
) {
    let at = |x: &&[u8], c: usize| _mm256_castsi256_ps(in_place(x, from, c));
    let sums = (weights, scale, 1.0);
    untrimmed_lanes::<true, RENORMALIZE, false, _>((xs, &base), BLOCK, sums, merged, at)
}

/// The task-vector block with nothing dropped (`task_arithmetic`, DARE at density 1; with
/// `CONSENSUS`, `dare_ties` at density 1) for a whole block of F32 read in place: the
/// operations of `task::task_block` in the same order (δ in f32, widened; w_i δ_i, then the
/// plain sum divided by `div`, or TIES's election on the signs of the w_i δ_i), so the same
/// bits. `div`: the plain sum's divisor (the guarded sum of the weights with `normalize`, else
/// 1); with `CONSENSUS`, `NORMALIZE` divides by the agreeing weights instead.
#[target_feature(enable = "avx2")]
pub(super) fn task_in_place32<const CONSENSUS: bool, const NORMALIZE: bool>(
    xs: &[&[u8]],
    base: &[u8],
    from: usize,
    sums: (&[f64], f64, f64),
    merged: &mut [f64; BLOCK],
) {
    let at = |x: &&[u8], c: usize| _mm256_castsi256_ps(in_place(x, from, c));
    untrimmed_lanes::<CONSENSUS, NORMALIZE, true, _>((xs, &base), BLOCK, sums, merged, at)
}

/// The body of the untrimmed `ties` and dense task-vector blocks, over inputs that
/// `at(input, c)` reads eight elements of (from element `c` of the block on):
/// - `ELECT`: TIES's election by the sign of Σ w_i δ_i (+ for an exact 0), then the sum of
///   the agreeing non-zero terms, divided by their weights with `RENORMALIZE` (by 1 where
///   those sum to 0); else the plain Σ w_i δ_i divided by `div`;
/// - `WEIGHTED`: the agreement is judged on w_i δ_i (the task vectors'), else on δ_i (`ties`'s).
#[inline]
#[target_feature(enable = "avx2")]
fn untrimmed_lanes<const ELECT: bool, const RENORMALIZE: bool, const WEIGHTED: bool, X>(
    (xs, base): (&[X], &X),
    n: usize,
    (weights, scale, div): (&[f64], f64, f64),
    merged: &mut [f64; BLOCK],
    at: impl Fn(&X, usize) -> __m256,
) {
    let zero = _mm256_setzero_pd();
    let one = _mm256_set1_pd(1.0);
    let scale = _mm256_set1_pd(scale);
    let div = _mm256_set1_pd(div);
    for c in (0..n).step_by(STEP) {
        let at = |x: &X| at(x, c);
        let b = at(base);
        // δ = x − Θ0 in f32, widened.
        let delta = |x: &X| widen(_mm256_castps_si256(_mm256_sub_ps(at(x), b)));
        let (mut mixed, mut kept_w, mut any) = ([zero; 2], [zero; 2], [zero; 2]);
        if ELECT {
            let mut elected = [zero; 2];
            for (x, &w) in xs.iter().zip(weights) {
                let (d, w) = (delta(x), _mm256_set1_pd(w));
                for h in 0..2 {
                    elected[h] = _mm256_add_pd(elected[h], _mm256_mul_pd(w, d[h]));
                }
            }
            // An exact zero sum elects +.
            let plus = [0, 1].map(|h| _mm256_cmp_pd::<_CMP_GE_OQ>(elected[h], zero));
            for (x, &w) in xs.iter().zip(weights) {
                let (d, w) = (delta(x), _mm256_set1_pd(w));
                for h in 0..2 {
                    let wd = _mm256_mul_pd(w, d[h]);
                    let judged = if WEIGHTED { wd } else { d[h] };
                    let nonzero = _mm256_cmp_pd::<_CMP_NEQ_UQ>(judged, zero);
                    let positive = _mm256_cmp_pd::<_CMP_GT_OQ>(judged, zero);
                    // Non-zero, and of the elected sign.
                    let hit = _mm256_andnot_pd(_mm256_xor_pd(positive, plus[h]), nonzero);
                    mixed[h] = _mm256_add_pd(mixed[h], _mm256_and_pd(hit, wd));
                    if RENORMALIZE {
                        kept_w[h] = _mm256_add_pd(kept_w[h], _mm256_and_pd(hit, w));
                    }
                    any[h] = _mm256_or_pd(any[h], hit);
                }
            }
        } else {
            for (x, &w) in xs.iter().zip(weights) {
                let (d, w) = (delta(x), _mm256_set1_pd(w));
                for h in 0..2 {
                    let wd = _mm256_mul_pd(w, d[h]);
                    mixed[h] = _mm256_add_pd(mixed[h], wd);
                    any[h] = _mm256_or_pd(any[h], _mm256_cmp_pd::<_CMP_NEQ_UQ>(wd, zero));
                }
            }
        }
        let bases = widen(_mm256_castps_si256(b));
        for h in 0..2 {
            // Renormalising divides by the kept weights, by 1 where they sum to 0.
            let denom = if ELECT && RENORMALIZE {
                let some = _mm256_cmp_pd::<_CMP_NEQ_UQ>(kept_w[h], zero);
                _mm256_blendv_pd(one, kept_w[h], some)
            } else {
                div
            };
            let moved = _mm256_add_pd(
                bases[h],
                _mm256_mul_pd(scale, _mm256_div_pd(mixed[h], denom)),
            );
            // Nothing survives: Θ0 exactly, bit for bit (−0.0 included).
            let out = _mm256_blendv_pd(bases[h], moved, any[h]);
            let slot: &mut [f64; 4] = (&mut merged[c + 4 * h..c + 4 * h + 4])
                .try_into()
                .expect("4 lanes");
            // SAFETY: `slot` is 4 f64, one unaligned 256-bit store.
            unsafe { _mm256_storeu_pd(slot.as_mut_ptr(), out) };
        }
    }
}
