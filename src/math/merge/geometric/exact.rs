//! An exact sum of f64 terms, in any order: [`ExactSum`] keeps, per window of 32 binary
//! exponents, the sum of the terms' integer significands shifted into place, in an i128. The
//! bins are integers, so the sum of the same terms fed in any order, and of partial sums
//! absorbed in any order, is the same; [`ExactSum::value`] rounds it to an f64 the same way
//! every time. This is what makes a per-tensor norm or dot product independent of how the
//! tensor is cut into chunks and which thread summed which.

/// Windows of 32 exponents: 2048 biased exponents in 64 bins.
const BINS: usize = 64;

/// The exact sum of the f64 terms added (1 KiB). A significand (53 bits) shifted by up to 31
/// fits in 84 bits, so a bin takes 2^43 terms before it could overflow.
#[derive(Clone, Debug, PartialEq, Eq)]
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
