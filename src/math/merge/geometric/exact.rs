//! An exact sum of f64 terms, in any order: [`ExactSum`] keeps, per window of 32 binary
//! exponents, the sum of the terms' integer significands shifted into place, in an i128. The
//! bins are integers, so the sum of the same terms fed in any order, and of partial sums
//! absorbed in any order, is the same; [`ExactSum::value`] rounds it to an f64 the same way
//! every time. This is what makes a per-tensor norm or dot product independent of how the
//! tensor is cut into chunks and which thread summed which.
//!
//! A bin add per term is slow (a 128-bit read-modify-write, about 0.2 GiB/s of a Gram pass's
//! input), so [`ExactSum::add_products32`] takes a block of products of f32 values at a time
//! and splits each exactly in two on a grid set by a bound on the block's products: the high
//! parts are multiples of one unit, the low parts of a unit 2^46 smaller, and each part's sum
//! over a block is bounded by 2^53 of its unit, so plain f64 adds sum them exactly, in any
//! order and in vector lanes. Two bin adds take the block; a product too small for the low
//! grid takes its own. The total is the same integer as one add per term: the same
//! [`ExactSum::value`], to the bit.

use crate::math::merge::BLOCK;
use crate::math::simd;

// The bounds of `add_products32` are for at most 256 products a block.
const _: () = assert!(BLOCK <= 256);

/// Windows of 32 exponents: 2048 biased exponents in 64 bins.
const BINS: usize = 64;

/// The exact sum of the f64 terms added (1 KiB). A significand (53 bits) shifted by up to 31
/// fits in 84 bits, so a bin takes 2^43 terms before it could overflow. Two sums are equal
/// when their totals are: the same terms may sit in different bins.
#[derive(Clone, Debug)]
pub struct ExactSum {
    bins: [i128; BINS],
    /// A term was infinite or NaN: the sum is not finite.
    not_finite: bool,
}

impl Default for ExactSum {
    fn default() -> Self {
        ExactSum {
            bins: [0; BINS],
            not_finite: false,
        }
    }
}

impl ExactSum {
    #[inline(always)]
    pub fn add(&mut self, v: f64) {
        let bits = v.to_bits();
        let exp = ((bits >> 52) & 0x7FF) as u32;
        if exp == 0x7FF {
            self.not_finite = true;
            return;
        }
        // A subnormal's significand counts units of exponent 1's.
        let significand = (bits & ((1 << 52) - 1)) | (((exp != 0) as u64) << 52);
        let e = exp.max(1);
        let magnitude = (significand as i128) << (e & 31);
        let negative = (bits >> 63) as i128;
        // (m ^ -s) + s is m for s = 0 and -m for s = 1, without a branch.
        self.bins[(e >> 5) as usize] += (magnitude ^ -negative) + negative;
    }

    /// Adds a_i · b_i for every i of a block, where every a_i and b_i is an f32 value held
    /// as an f64 (a short block pads with zeros) and `ra`, `rb` are their [`Range32`]s.
    ///
    /// Such products are exact in f64 with at most 48 significant bits, and |a_i b_i| ≤
    /// max|a| · max|b| < 2^(E + 1). Rounding a product to a multiple of u = 2^(E − 44) (adding
    /// and subtracting 1.5 · 2^(E + 8), whose ulp u is) splits it exactly into a high part, at
    /// most 2^(E + 1) = 2^45 u, and a low part, at most u/2 = 2^(E − 45). A product of at
    /// least 2^(E − 43) is a multiple of 2^(E − 43 − 47) = 2^(E − 90), and so is its low part.
    /// Over 256 products the high parts sum to at most 2^53 u and the low parts to at most
    /// 2^(E − 37) = 2^53 · 2^(E − 90): every partial sum, in any order, is exact in f64. A
    /// product below 2^(E − 43) (not zero) takes a bin add of its own.
    pub fn add_products32(
        &mut self,
        a: &[f64; BLOCK],
        ra: &Range32,
        b: &[f64; BLOCK],
        rb: &Range32,
    ) {
        debug_assert!(a
            .iter()
            .chain(b)
            .all(|&v| v.is_nan() || v as f32 as f64 == v));
        if !(ra.finite && rb.finite) {
            // A product of a value that is not finite is not either.
            self.not_finite = true;
            return;
        }
        let bound = ra.max * rb.max;
        if bound == 0.0 {
            return;
        }
        let grid = Grid::below(bound);
        // Where no product but zero can be under the threshold, nothing needs masking.
        let split = if ra.min * rb.min >= grid.threshold {
            split_all(a, b, &grid)
        } else {
            split_masked(a, b, &grid)
        };
        self.add(split.high);
        self.add(split.low);
        if split.small {
            for (x, y) in a.iter().zip(b) {
                let p = x * y;
                if p.abs() < grid.threshold && p != 0.0 {
                    self.add(p);
                }
            }
        }
    }

    pub fn absorb(&mut self, other: &ExactSum) {
        for (a, b) in self.bins.iter_mut().zip(&other.bins) {
            *a += b;
        }
        self.not_finite |= other.not_finite;
    }

    /// The sum as an f64 (NaN when a term was not finite): the bins' carries propagated, so
    /// each bin below the top holds 32 bits and the top one the sign; for a negative sum the
    /// same of the negated bins (so no two bins cancel), then added from the smallest bin up.
    pub fn value(&self) -> f64 {
        if self.not_finite {
            return f64::NAN;
        }
        let mut bins = carried(self.bins);
        let negative = bins[BINS - 1] < 0;
        if negative {
            bins = carried(self.bins.map(|b| -b));
        }
        let magnitude = Self::evaluate(&bins);
        if negative {
            -magnitude
        } else {
            magnitude
        }
    }

    fn evaluate(bins: &[i128; BINS]) -> f64 {
        let mut sum = 0.0;
        for (b, &bin) in bins.iter().enumerate() {
            // Bin b counts units of 2^(32 b − 1075) (the significand's last bit at exponent 1).
            sum += scale2(bin as f64, 32 * b as i32 - 1075);
        }
        sum
    }
}

impl PartialEq for ExactSum {
    fn eq(&self, other: &ExactSum) -> bool {
        // Not finite, the bins do not count (the block sums stop adding to them).
        self.not_finite == other.not_finite
            && (self.not_finite || carried(self.bins) == carried(other.bins))
    }
}

impl Eq for ExactSum {}

/// The range of a block of f32 values (held as f64s): what bounds their products in
/// [`ExactSum::add_products32`].
#[derive(Clone, Copy, Debug)]
pub struct Range32 {
    /// The largest |v| (when every v is finite).
    max: f64,
    /// The smallest |v| that is not zero (zero when every v is).
    min: f64,
    finite: bool,
}

impl Range32 {
    pub fn of(v: &[f64; BLOCK]) -> Range32 {
        // The bits of f32 magnitudes order as the magnitudes do, infinities and NaNs last.
        let [max, min] = magnitude_bits(v);
        Range32 {
            max: f32::from_bits(max) as f64,
            min: f32::from_bits(min.wrapping_add(1)) as f64,
            finite: max < f32::INFINITY.to_bits(),
        }
    }
}

/// The split of a block whose products are below `bound` < 2^(E + 1) (see
/// [`ExactSum::add_products32`]).
struct Grid {
    /// 1.5 · 2^(E + 8): adding and subtracting it rounds to a multiple of 2^(E − 44).
    sigma: f64,
    /// 2^(E − 43): the least product the split takes.
    threshold: f64,
}

impl Grid {
    fn below(bound: f64) -> Grid {
        // A product of f32 values is a normal f64 (2^-298 to 2^256): the exponent field is
        // E's, biased, and e − 43, e + 8 stay in range.
        let e = (bound.to_bits() >> 52) & 0x7FF;
        Grid {
            sigma: f64::from_bits(((e + 8) << 52) | (1 << 51)),
            threshold: f64::from_bits((e - 43) << 52),
        }
    }
}

/// The sums of the high and the low parts of a block's products of at least the threshold,
/// and whether a product below it is not zero. Each sum is exact, so the order of its adds
/// does not matter and every copy of the kernel gives the same bits.
struct Split {
    high: f64,
    low: f64,
    small: bool,
}

simd::dispatch! {
    /// The largest bits of |v| taken as f32s, and the smallest less one: zero's bits less one
    /// wrap to u32::MAX, so a zero is never the smallest.
    fn magnitude_bits(v: &[f64; BLOCK]) -> [u32; 2];
    ["avx2"] => avx2::magnitude_bits,
    _ => magnitude_bits_portable,
}

#[inline(always)]
fn magnitude_bits_portable(v: &[f64; BLOCK]) -> [u32; 2] {
    let bits = v.iter().map(|&x| (x as f32).to_bits() & 0x7FFF_FFFF);
    let max = bits.clone().max().expect("BLOCK > 0");
    [
        max,
        bits.map(|b| b.wrapping_sub(1)).min().expect("BLOCK > 0"),
    ]
}

simd::dispatch! {
    /// [`split_portable`] where every product is zero or at least the threshold.
    fn split_all(a: &[f64; BLOCK], b: &[f64; BLOCK], grid: &Grid) -> Split;
    ["avx2"] => avx2::split::<false>,
    _ => split_portable,
}

simd::dispatch! {
    /// [`split_portable`] for any block: the products under the threshold masked out of the
    /// sums and flagged in `small`.
    fn split_masked(a: &[f64; BLOCK], b: &[f64; BLOCK], grid: &Grid) -> Split;
    ["avx2"] => avx2::split::<true>,
    _ => split_portable,
}

#[inline(always)]
fn split_portable(a: &[f64; BLOCK], b: &[f64; BLOCK], grid: &Grid) -> Split {
    let mut s = Split {
        high: 0.0,
        low: 0.0,
        small: false,
    };
    for (x, y) in a.iter().zip(b) {
        let p = x * y;
        if p.abs() >= grid.threshold {
            let h = (p + grid.sigma) - grid.sigma;
            s.high += h;
            s.low += p - h;
        } else {
            s.small |= p != 0.0;
        }
    }
    s
}

/// The kernels with AVX2 intrinsics: LLVM makes scalar code of the portable ones.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Grid, Split, BLOCK};

    /// f64 lanes a step: two registers per sum, so that the adds of one do not wait on each
    /// other.
    const LANES: usize = 8;

    fn lanes(x: &[f64; BLOCK], i: usize) -> &[f64; 4] {
        x[i..i + 4].try_into().expect("BLOCK is a multiple of 8")
    }

    #[target_feature(enable = "avx2")]
    fn load(x: &[f64; 4]) -> __m256d {
        // SAFETY: `x` is four f64, one unaligned 256-bit load.
        unsafe { _mm256_loadu_pd(x.as_ptr()) }
    }

    #[target_feature(enable = "avx2")]
    fn sum(v: [__m256d; 2]) -> f64 {
        let mut x = [0.0f64; 4];
        // SAFETY: `x` is 32 bytes, one unaligned 256-bit store.
        unsafe { _mm256_storeu_pd(x.as_mut_ptr(), _mm256_add_pd(v[0], v[1])) };
        x.iter().sum()
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn magnitude_bits(v: &[f64; BLOCK]) -> [u32; 2] {
        let (magnitude, one) = (_mm256_set1_epi32(0x7FFF_FFFF), _mm256_set1_epi32(1));
        let (mut max, mut min) = (_mm256_setzero_si256(), _mm256_set1_epi32(-1));
        for i in (0..BLOCK).step_by(LANES) {
            let low = _mm256_cvtpd_ps(load(lanes(v, i)));
            let high = _mm256_cvtpd_ps(load(lanes(v, i + 4)));
            let bits = _mm256_castps_si256(_mm256_set_m128(high, low));
            let bits = _mm256_and_si256(bits, magnitude);
            max = _mm256_max_epu32(max, bits);
            min = _mm256_min_epu32(min, _mm256_sub_epi32(bits, one));
        }
        let (mut maxs, mut mins) = ([0u32; 8], [0u32; 8]);
        // SAFETY: each array is 32 bytes, one unaligned 256-bit store.
        unsafe {
            _mm256_storeu_si256(maxs.as_mut_ptr().cast(), max);
            _mm256_storeu_si256(mins.as_mut_ptr().cast(), min);
        }
        [maxs.into_iter().max(), mins.into_iter().min()].map(|m| m.expect("8 lanes"))
    }

    /// [`super::split_portable`]; with `MASKED` false, for blocks whose products are all zero
    /// or at least the threshold (nothing to mask).
    #[target_feature(enable = "avx2")]
    pub(super) fn split<const MASKED: bool>(
        a: &[f64; BLOCK],
        b: &[f64; BLOCK],
        grid: &Grid,
    ) -> Split {
        let (sigma, threshold) = (_mm256_set1_pd(grid.sigma), _mm256_set1_pd(grid.threshold));
        let (sign, zero) = (_mm256_set1_pd(-0.0), _mm256_setzero_pd());
        let (mut high, mut low, mut small) = ([zero; 2], [zero; 2], zero);
        for i in (0..BLOCK).step_by(LANES) {
            for h in 0..2 {
                let at = i + 4 * h;
                let p = _mm256_mul_pd(load(lanes(a, at)), load(lanes(b, at)));
                let mut part = _mm256_sub_pd(_mm256_add_pd(p, sigma), sigma);
                let mut rest = _mm256_sub_pd(p, part);
                if MASKED {
                    let taken = _mm256_cmp_pd::<_CMP_GE_OQ>(_mm256_andnot_pd(sign, p), threshold);
                    part = _mm256_and_pd(taken, part);
                    rest = _mm256_and_pd(taken, rest);
                    let nonzero = _mm256_cmp_pd::<_CMP_NEQ_OQ>(p, zero);
                    small = _mm256_or_pd(small, _mm256_andnot_pd(taken, nonzero));
                }
                high[h] = _mm256_add_pd(high[h], part);
                low[h] = _mm256_add_pd(low[h], rest);
            }
        }
        Split {
            high: sum(high),
            low: sum(low),
            small: _mm256_movemask_pd(small) != 0,
        }
    }
}

/// `bins` with each bin's bits above 32 carried into the next (two's complement throughout:
/// the top bin's sign is the total's).
fn carried(mut bins: [i128; BINS]) -> [i128; BINS] {
    for b in 0..BINS - 1 {
        let carry = bins[b] >> 32;
        bins[b] -= carry << 32;
        bins[b + 1] += carry;
    }
    bins
}

/// x · 2^p, for p in −1075..=941, in two exact steps where 2^p alone is not an f64.
fn scale2(x: f64, p: i32) -> f64 {
    let pow = |q: i32| f64::from_bits(((q + 1023) as u64) << 52);
    if p < -1000 {
        x * pow(p + 200) * pow(-200)
    } else {
        x * pow(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rng::Rng;

    fn sum_of(terms: &[f64]) -> f64 {
        let mut s = ExactSum::default();
        for &t in terms {
            s.add(t);
        }
        s.value()
    }

    #[test]
    fn sums_that_floating_point_loses_are_exact() {
        // 1e16 + 1 − 1e16 is 0 in f64 from the left, 1 exactly.
        assert_eq!(sum_of(&[1e16, 1.0, -1e16]), 1.0);
        assert_eq!(sum_of(&[1e300, 1e-300, -1e300]), 1e-300);
        assert_eq!(
            sum_of(&[f64::MIN_POSITIVE / 4.0, f64::MIN_POSITIVE / 4.0]),
            f64::MIN_POSITIVE / 2.0
        );
        assert_eq!(sum_of(&[-3.5, 1.25, -0.0, 0.0]), -2.25);
        assert_eq!(sum_of(&[]), 0.0);
        assert!(sum_of(&[1.0, f64::INFINITY]).is_nan());
        // 2^60 ones cross many carries: 3 · 2^40 copies of 2^20 sum to 3 · 2^60.
        let mut s = ExactSum::default();
        let mut big = ExactSum::default();
        big.add((1u64 << 62) as f64);
        for _ in 0..3 {
            s.absorb(&big);
        }
        assert_eq!(s.value(), 3.0 * (1u64 << 62) as f64);
    }

    /// Per term, the reference: one bin add each.
    fn termwise(a: &[f64], b: &[f64]) -> ExactSum {
        let mut s = ExactSum::default();
        for (x, y) in a.iter().zip(b) {
            s.add(x * y);
        }
        s
    }

    fn blockwise(a: &[f64; BLOCK], b: &[f64; BLOCK]) -> ExactSum {
        let mut s = ExactSum::default();
        s.add_products32(a, &Range32::of(a), b, &Range32::of(b));
        s
    }

    /// The block sum against the per-term one, and the kernels this CPU runs against the
    /// portable ones.
    ///
    /// Returns whether the block took the unmasked split.
    fn check_block(a: &[f64; BLOCK], b: &[f64; BLOCK], what: &str) -> bool {
        let (s, reference) = (blockwise(a, b), termwise(a, b));
        assert_eq!(s.value().to_bits(), reference.value().to_bits(), "{what}");
        assert_eq!(s, reference, "{what}");
        // Absorbed into a running sum of other blocks, still the same total.
        let mut twice = s.clone();
        twice.absorb(&blockwise(b, a));
        let mut both = reference.clone();
        both.absorb(&termwise(b, a));
        assert_eq!(twice.value().to_bits(), both.value().to_bits(), "{what}");
        assert_eq!(magnitude_bits(a), magnitude_bits_portable(a));
        assert_eq!(magnitude_bits(b), magnitude_bits_portable(b));
        let (ra, rb) = (Range32::of(a), Range32::of(b));
        if !(ra.finite && rb.finite && ra.max * rb.max != 0.0) {
            return false;
        }
        let grid = Grid::below(ra.max * rb.max);
        let bits = |s: Split| [s.high.to_bits(), s.low.to_bits(), s.small as u64];
        let portable = bits(split_portable(a, b, &grid));
        assert_eq!(bits(split_masked(a, b, &grid)), portable, "{what}");
        let unmasked = ra.min * rb.min >= grid.threshold;
        if unmasked {
            assert_eq!(bits(split_all(a, b, &grid)), portable, "{what}");
        }
        unmasked
    }

    /// An f32 of exponent 2^e and a significand drawn in [1 + lo, 1 + hi), as an f64.
    fn significand_in(r: &mut Rng, e: i32, lo: f64, hi: f64) -> f64 {
        let (lo, hi) = ((lo * 8388608.0) as u64, (hi * 8388608.0) as u64);
        f32::from_bits((((127 + e) as u32) << 23) | (lo + r.below(hi - lo)) as u32) as f64
    }

    #[test]
    fn a_block_of_products_sums_to_the_bit_what_one_add_per_term_does() {
        let mut r = Rng::new(11);
        // f32 values: normal, subnormal, zero, of both signs, spread within a block over 2^-s
        // to 2^s (up to nearly the whole range, so that many products fall below the low grid).
        // Without subnormals, the blocks of narrow spreads take the unmasked split.
        let mut unmasked = [0, 0];
        for (spread, subnormals) in [0, 4, 20, 60, 120]
            .into_iter()
            .flat_map(|s| [(s, false), (s, true)])
        {
            let mut f32_value = || -> f64 {
                let v = match r.below(16) {
                    0 => 0.0,
                    1 if subnormals => f32::from_bits(r.below(0x7F_FFFF) as u32 + 1),
                    _ => {
                        let scale = 2f64.powi(r.below(2 * spread + 1) as i32 - spread as i32);
                        let v = r.normal() * scale;
                        v.clamp(-f32::MAX as f64, f32::MAX as f64) as f32
                    }
                };
                (if r.below(2) == 0 { v } else { -v }) as f64
            };
            for _ in 0..50 {
                let a: [f64; BLOCK] = std::array::from_fn(|_| f32_value());
                let b: [f64; BLOCK] = std::array::from_fn(|_| f32_value());
                unmasked[check_block(&a, &b, &format!("spread {spread}")) as usize] += 1;
            }
        }
        assert!(unmasked[0] > 0 && unmasked[1] > 0, "{unmasked:?}");
        for _ in 0..10 {
            // The high parts at their bound: 256 products of one sign in [2^20, 2^22), whose
            // sum needs all of 2^53 units of 2^(21 − 44).
            let a: [f64; BLOCK] = std::array::from_fn(|_| significand_in(&mut r, 10, 0.0, 1.0));
            let b: [f64; BLOCK] = std::array::from_fn(|_| significand_in(&mut r, 10, 0.0, 1.0));
            assert!(check_block(&a, &b, "high parts at their bound"));
            // Just under the threshold 2^(1 − 43) of a bound 1.9² (E = 1), 255 products of 48
            // bits (significands multiplying to 2.75-2.97) whose low parts, taken into the
            // split, would sum past 2^53 of their unit: they go one by one.
            let mut a: [f64; BLOCK] =
                std::array::from_fn(|_| significand_in(&mut r, -22, 0.6, 0.62));
            let mut b: [f64; BLOCK] =
                std::array::from_fn(|_| significand_in(&mut r, -22, 0.72, 0.83));
            (a[0], b[0]) = (1.9f32 as f64, 1.9f32 as f64);
            assert!(!check_block(&a, &b, "products under the threshold"));
        }
        // A product exactly at the threshold 2^(0 − 43) of a bound 1 is the split's, on both
        // paths (the smallest values' product is the threshold, then one far under it).
        let (mut a, mut b) = ([0.0f64; BLOCK], [0.0f64; BLOCK]);
        (a[0], b[0]) = (1.0, 1.0);
        (a[1], b[1]) = (2f64.powi(-22), 2f64.powi(-21));
        assert!(check_block(&a, &b, "at the threshold"));
        (a[2], b[2]) = (2f64.powi(-30), 2f64.powi(-30));
        assert!(!check_block(&a, &b, "at the threshold, masked"));
        // Products that cancel, beside one far below the low grid: 2^-149 · 2^-149 exactly.
        let mut a = [0.0f64; BLOCK];
        let mut b = [0.0f64; BLOCK];
        (a[0], b[0]) = (3.0e38f32 as f64, 1.5e37f32 as f64);
        (a[1], b[1]) = (-a[0], b[0]);
        (a[2], b[2]) = (1.0e-45f32 as f64, 1.0e-45f32 as f64);
        assert_eq!(blockwise(&a, &b).value(), 2f64.powi(-298));
        check_block(&a, &b, "cancelling");
        // Not finite when a product is not, and equal to the per-term sum then.
        for bad in [f64::INFINITY, f64::NAN] {
            let mut c = a;
            c[7] = bad;
            assert!(blockwise(&c, &b).value().is_nan());
            check_block(&c, &b, "not finite");
        }
        // All zeros: zero, and equal to an empty sum.
        let zero = blockwise(&[0.0; BLOCK], &[-0.0; BLOCK]);
        assert_eq!(zero, ExactSum::default());
        assert_eq!(zero.value().to_bits(), 0);
    }

    #[test]
    fn order_and_split_do_not_change_the_sum() {
        let mut r = Rng::new(5);
        let terms: Vec<f64> = (0..10_000)
            .map(|i| r.normal() * 10f64.powi((i % 40) - 20))
            .collect();
        let whole = sum_of(&terms);
        let mut reversed: Vec<f64> = terms.clone();
        reversed.reverse();
        assert_eq!(sum_of(&reversed).to_bits(), whole.to_bits());
        let (mut a, mut b) = (ExactSum::default(), ExactSum::default());
        for (i, &t) in terms.iter().enumerate() {
            if i % 3 == 0 {
                a.add(t)
            } else {
                b.add(t)
            }
        }
        b.absorb(&a);
        assert_eq!(b.value().to_bits(), whole.to_bits());
        // And it is the sum: against a compensated sum of the same terms.
        let (mut s, mut c) = (0.0f64, 0.0f64);
        for &t in &terms {
            let y = t - c;
            let u = s + y;
            c = (u - s) - y;
            s = u;
        }
        assert!((whole - s).abs() <= 1e-15 * terms.iter().map(|t| t.abs()).sum::<f64>());
    }
}
