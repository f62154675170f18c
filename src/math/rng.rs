//! The project's pinned pseudo-random generator. Projections are derived from a codebook's seed
//! and must be identical forever, on every platform (README, "Projection default"), so nothing
//! here may come from a crate whose output can change between versions.
//!
//! Algorithms (all well known, reproduced from their published reference code):
//! - seeding: SplitMix64 (Steele, Lea, Flood 2014; Vigna's reference `splitmix64.c`),
//! - generator: xoshiro256** 1.0 (Blackman and Vigna 2018, `xoshiro256starstar.c`),
//! - `next_f64`: the top 53 bits times 2^-53, uniform on [0, 1),
//! - `below`: Lemire's multiply-shift with rejection (2019), exactly unbiased,
//! - `normal`: Marsaglia's polar method, with a natural log written here with only
//!   `+ - * /` and bit manipulation (`sqrt` is IEEE correctly rounded), so that the draws are
//!   bit-identical everywhere; the system libm's `ln` is not.
//!
//! Version 1 of this module is pinned by the golden vectors in its tests; any change to a
//! sequence is a new projection version.

/// Name and version of the generator, to store next to anything derived from a seed.
pub const ALGORITHM: &str = "splitmix64-xoshiro256starstar-polar/1";

/// The SplitMix64 increment (2^64 / golden ratio).
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// One SplitMix64 step: advances `state` and returns the mixed output (also the counter-based
/// draw of `math::merge`'s DARE mask).
pub(crate) fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(GOLDEN_GAMMA);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256** seeded through SplitMix64, with a spare normal deviate from the polar method.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl Rng {
    /// The reference seeding: four SplitMix64 outputs starting from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        // SplitMix64 is a bijection of its counter, so four consecutive outputs are never all
        // zero (the one state xoshiro cannot leave).
        Rng {
            s,
            spare_normal: None,
        }
    }

    /// An independent stream `stream` of `seed` (e.g. one per projection row). The pair is hashed
    /// to one 64-bit seed; hashing the stream number before combining keeps nearby
    /// (seed, stream) pairs from landing on overlapping SplitMix64 counters.
    pub fn stream(seed: u64, stream: u64) -> Self {
        let mut a = stream ^ 0xD1B5_4A32_D192_ED03;
        let hs = splitmix64(&mut a);
        let mut b = seed ^ hs;
        Rng::new(splitmix64(&mut b))
    }

    /// The next 64 random bits (xoshiro256**).
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform on [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform on {0, ..., n-1}, unbiased (Lemire's method). `below(0)` returns 0: there is no
    /// value to draw and callers never ask for one.
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            return 0;
        }
        let mut m = (self.next_u64() as u128) * (n as u128);
        let mut low = m as u64;
        if low < n {
            // 2^64 mod n, computed without 128-bit division.
            let threshold = n.wrapping_neg() % n;
            while low < threshold {
                m = (self.next_u64() as u128) * (n as u128);
                low = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// A standard normal deviate (Marsaglia's polar method; the second deviate of each pair is
    /// kept for the next call).
    pub fn normal(&mut self) -> f64 {
        if let Some(v) = self.spare_normal.take() {
            return v;
        }
        loop {
            let u = 2.0 * self.next_f64() - 1.0;
            let v = 2.0 * self.next_f64() - 1.0;
            let s = u * u + v * v;
            if s >= 1.0 || s == 0.0 {
                continue;
            }
            let mult = (-2.0 * ln(s) / s).sqrt();
            self.spare_normal = Some(v * mult);
            return u * mult;
        }
    }
}

/// Natural logarithm of a positive finite `x`, bit-reproducible on every platform.
///
/// x = m * 2^e with m in [sqrt(1/2), sqrt(2)), then ln m = 2 atanh(t) with t = (m-1)/(m+1),
/// |t| <= 0.1716, summed as the odd series to t^27 (the next term is below 1e-22 relative), and
/// e * ln 2 added in two parts (fdlibm's split constant) so the product is exact.
/// Returns NaN for x <= 0 or NaN, and x for +inf: the polar method never passes those.
pub fn ln(x: f64) -> f64 {
    if x.is_nan() || x <= 0.0 {
        return f64::NAN;
    }
    if x.is_infinite() {
        return x;
    }
    // fdlibm's split of ln 2: the high part has 32 trailing zero bits, so e * LN2_HI is exact.
    const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
    let mut bits = x.to_bits();
    let mut e: i64 = 0;
    if bits >> 52 == 0 {
        // Subnormal: scale by 2^54 to make it normal.
        bits = (x * 18_014_398_509_481_984.0).to_bits();
        e -= 54;
    }
    e += ((bits >> 52) & 0x7FF) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000F_FFFF_FFFF_FFFF) | 0x3FF0_0000_0000_0000);
    if m > std::f64::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    // Horner over 1/(2k+1), k = 13 down to 1.
    let mut p = 1.0 / 27.0;
    let mut k = 12;
    while k >= 1 {
        p = p * t2 + 1.0 / (2 * k + 1) as f64;
        k -= 1;
    }
    let ln_m = 2.0 * t + 2.0 * t * t2 * p;
    let ef = e as f64;
    ef * LN2_HI + (ef * LN2_LO + ln_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_published_reference_vector() {
        // Vigna's splitmix64.c with seed 1234567: first outputs as published in the reference
        // tests of many ports (e.g. the `rand_xoshiro` crate's test_vectors).
        let mut s = 1_234_567u64;
        let got: Vec<u64> = (0..5).map(|_| splitmix64(&mut s)).collect();
        assert_eq!(
            got,
            vec![
                6457827717110365317,
                3203168211198807973,
                9817491932198370423,
                4593380528125082431,
                16408922859458223821
            ]
        );
    }

    #[test]
    fn xoshiro_matches_published_reference_vector() {
        // Reference state [1, 2, 3, 4] (rand_xoshiro's test vector for xoshiro256**).
        let mut r = Rng {
            s: [1, 2, 3, 4],
            spare_normal: None,
        };
        let got: Vec<u64> = (0..10).map(|_| r.next_u64()).collect();
        assert_eq!(
            got,
            vec![
                11520,
                0,
                1509978240,
                1215971899390074240,
                1216172134540287360,
                607988272756665600,
                16172922978634559625,
                8476171486693032832,
                10595114339597558777,
                2904607092377533576
            ]
        );
    }

    #[test]
    fn ln_agrees_with_libm_to_1e_15_relative() {
        let mut r = Rng::new(7);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x = match i % 4 {
                0 => r.next_f64(),
                1 => 1.0 + (r.next_f64() - 0.5) * 1e-6,
                2 => r.next_f64() * 1e-300,
                _ => (r.next_f64() * 60.0 - 30.0).exp(),
            };
            if x <= 0.0 {
                continue;
            }
            let a = ln(x);
            let b = x.ln();
            let rel = if b == 0.0 {
                a.abs()
            } else {
                ((a - b) / b).abs()
            };
            worst = worst.max(rel);
        }
        assert!(worst < 1e-15, "worst relative error {worst}");
        assert_eq!(ln(1.0), 0.0);
        assert!(ln(0.0).is_nan() && ln(-1.0).is_nan());
        assert!((ln(f64::MIN_POSITIVE / 4.0) - (f64::MIN_POSITIVE / 4.0).ln()).abs() < 1e-12);
    }

    #[test]
    fn golden_vector_pins_seeded_outputs() {
        // GOLDEN VECTOR (computed once by this implementation, version 1): these values may never
        // change, or every stored projection changes. The u64 ones were also reproduced by an
        // independent Python transcription of SplitMix64 + xoshiro256** when they were pinned.
        let mut r = Rng::new(42);
        let u: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        let mut s = Rng::stream(42, 3);
        let v: Vec<u64> = (0..3).map(|_| s.next_u64()).collect();
        let mut n = Rng::new(2024);
        let g: Vec<u64> = (0..4).map(|_| n.normal().to_bits()).collect();
        let mut b = Rng::new(9);
        let w: Vec<u64> = (0..6).map(|_| b.below(1000)).collect();
        assert_eq!(u, GOLDEN_U64);
        assert_eq!(v, GOLDEN_STREAM);
        assert_eq!(g, GOLDEN_NORMAL_BITS);
        assert_eq!(w, GOLDEN_BELOW);
    }

    const GOLDEN_U64: [u64; 3] = [
        1546998764402558742,
        6990951692964543102,
        12544586762248559009,
    ];
    const GOLDEN_STREAM: [u64; 3] = [
        5651188517417849559,
        1975572057679171551,
        5168568624852488759,
    ];
    const GOLDEN_NORMAL_BITS: [u64; 4] = [
        4605270825394486818,
        13828162583525553446,
        13827271627249642382,
        13832632935904806390,
    ];
    const GOLDEN_BELOW: [u64; 6] = [2, 251, 132, 732, 920, 744];

    #[test]
    fn streams_differ_and_repeat() {
        let a: Vec<u64> = (0..4)
            .map(|i| Rng::stream(5, i).next_u64())
            .collect::<Vec<_>>();
        for i in 0..4 {
            for j in 0..i {
                assert_ne!(a[i], a[j]);
            }
        }
        assert_eq!(Rng::stream(5, 2).next_u64(), a[2]);
        assert_ne!(Rng::stream(5, 0).next_u64(), Rng::new(5).next_u64());
    }

    #[test]
    fn normal_has_mean_zero_and_variance_one() {
        let mut r = Rng::new(11);
        let n = 100_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        // Standard errors: 0.0032 for the mean, 0.0045 for the variance; 5 sigma bounds.
        assert!(mean.abs() < 0.016, "mean {mean}");
        assert!((var - 1.0).abs() < 0.023, "var {var}");
        let tail = xs.iter().filter(|x| x.abs() > 1.96).count() as f64 / n as f64;
        assert!((tail - 0.05).abs() < 0.004, "tail {tail}");
    }

    #[test]
    fn uniform_and_below_are_in_range_and_unbiased() {
        let mut r = Rng::new(3);
        let mut counts = [0u32; 7];
        for _ in 0..70_000 {
            let x = r.next_f64();
            assert!((0.0..1.0).contains(&x));
            counts[r.below(7) as usize] += 1;
        }
        for c in counts {
            // Expected 10000, sd ~93.
            assert!((c as i64 - 10_000).abs() < 500, "{counts:?}");
        }
        assert_eq!(r.below(1), 0);
        assert_eq!(r.below(0), 0);
    }
}
