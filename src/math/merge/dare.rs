//! DARE's random drop (Yu et al., "Language Models are Super Mario: Absorbing Abilities from
//! Homologous Models as a Free Lunch", arXiv 2311.03099) as mergekit 0.1.5 applies it: each
//! element of a task vector δ_i is kept with probability `density`, and with `rescale` the kept
//! values are multiplied by ‖δ_i‖₁ / ‖kept δ_i‖₁ over the tensor (mergekit's L1 rescaling; 1
//! when either norm is below 1e-7, as there).
//!
//! The mask is the pinned DARE mask v1, a counter-based draw per element, so it is the same
//! whatever pieces a tensor is cut into and in whatever order they are merged:
//! - the tensor's name hashes to t = FNV-1a 64 of its UTF-8 bytes;
//! - input i (0-based, selection order) of a request with `seed` s has the key
//!   `Rng::stream(Rng::stream(s, i).next_u64(), t).next_u64()` (`crate::math::rng`);
//! - element e (flat index in the tensor) draws u_e = the SplitMix64 output from state
//!   key + e·γ (γ = 0x9E3779B97F4A7C15: the e-th output of SplitMix64 seeded with the key);
//! - it is kept when (u_e >> 11) < ⌈density · 2^53⌉, i.e. when the top 53 bits as a uniform
//!   number in [0, 1) are below `density`. Density 1 keeps everything and rescales nothing
//!   (mergekit returns δ unchanged).
//!
//! The golden values in the tests pin it; any change is a new mask version.
//!
//! The norms are exact: [`L1Sum`] sums the integer significands of |δ| (in the working
//! precision) per binary exponent, so they too do not depend on the order of the pieces, and
//! the factor is one f64 division.

use super::bits::{load_bits32, load_bits64, Bits};
use super::BLOCK;
use crate::math::dtype::FloatDtype;
use crate::math::rng::{splitmix64, Rng};
use crate::math::simd;
use crate::math::MathError;

/// Name and version of the mask, recorded in the merged file's metadata.
pub const DARE_MASK: &str = "dare-mask/1";

/// Below this, mergekit leaves the masked δ unscaled (its `eps`).
const RESCALE_EPS: f64 = 1e-7;

/// The SplitMix64 increment, as in `crate::math::rng`.
const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// FNV-1a 64 of a tensor's name: the tensor's part of its masks' keys.
pub fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

/// Input `input`'s mask over one tensor (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DareMask {
    key: u64,
}

impl DareMask {
    pub fn new(seed: u64, input: usize, tensor: &str) -> DareMask {
        let per_input = Rng::stream(seed, input as u64).next_u64();
        DareMask {
            key: Rng::stream(per_input, name_hash(tensor)).next_u64(),
        }
    }

    /// One mask per input, in selection order.
    pub fn per_input(seed: u64, inputs: usize, tensor: &str) -> Vec<DareMask> {
        (0..inputs)
            .map(|i| DareMask::new(seed, i, tensor))
            .collect()
    }

    /// The 64 random bits of element `e`.
    #[inline(always)]
    pub fn draw(&self, e: u64) -> u64 {
        let mut state = self.key.wrapping_add(e.wrapping_mul(GAMMA));
        splitmix64(&mut state)
    }

    /// Whether element `e` is kept, for a [`keep_threshold`].
    #[inline(always)]
    pub fn keeps(&self, e: u64, threshold: u64) -> bool {
        (self.draw(e) >> 11) < threshold
    }

    /// [`DareMask::keeps`] for the [`BLOCK`] elements from `first` on, with the best
    /// instruction set the CPU has (the same answers on every one).
    pub fn keep_block(&self, first: u64, threshold: u64, kept: &mut [bool; BLOCK]) {
        keep_block(self, first, threshold, kept)
    }
}

simd::dispatch! {
    /// See [`DareMask::keep_block`].
    fn keep_block(mask: &DareMask, first: u64, threshold: u64, kept: &mut [bool; BLOCK]);
    ["avx2"] => keep_block_avx2,
    _ => keep_block_portable,
}

#[inline(always)]
fn keep_block_portable(mask: &DareMask, first: u64, threshold: u64, kept: &mut [bool; BLOCK]) {
    for (e, k) in kept.iter_mut().enumerate() {
        *k = mask.keeps(first.wrapping_add(e as u64), threshold);
    }
}

/// Four draws at a time in 64-bit lanes. AVX2 has no 64-bit multiply; each is three 32-bit
/// ones (the high halves' product falls outside 64 bits). The compare is signed, which is
/// exact here: a draw's top 53 bits and the threshold (clamped to 2^53) are below 2^63. The
/// norms pass drew element by element in its baseline copy before (docs/PERFORMANCE.md has
/// what this gained).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn keep_block_avx2(mask: &DareMask, first: u64, threshold: u64, kept: &mut [bool; BLOCK]) {
    use std::arch::x86_64::*;
    /// The four bools of each 4-bit compare mask, lowest lane first.
    const LANES4: [[bool; 4]; 16] = {
        let mut t = [[false; 4]; 16];
        let mut m = 0;
        while m < 16 {
            t[m] = [m & 1 != 0, m & 2 != 0, m & 4 != 0, m & 8 != 0];
            m += 1;
        }
        t
    };
    let times = |z: __m256i, c: u64| {
        let (lo, hi) = (
            _mm256_set1_epi64x((c & 0xFFFF_FFFF) as i64),
            _mm256_set1_epi64x((c >> 32) as i64),
        );
        let low = _mm256_mul_epu32(z, lo);
        let cross = _mm256_add_epi64(
            _mm256_mul_epu32(_mm256_srli_epi64::<32>(z), lo),
            _mm256_mul_epu32(z, hi),
        );
        _mm256_add_epi64(low, _mm256_slli_epi64::<32>(cross))
    };
    // Lane j's SplitMix64 state after its increment: key + (first + j + 1)·γ.
    let state = |j: u64| {
        let e = first.wrapping_add(j + 1);
        mask.key.wrapping_add(e.wrapping_mul(GAMMA)) as i64
    };
    let mut z0 = _mm256_set_epi64x(state(3), state(2), state(1), state(0));
    let step = _mm256_set1_epi64x(GAMMA.wrapping_mul(4) as i64);
    // Every draw's top 53 bits are below 2^53, so a larger threshold keeps everything, as
    // this one does; the signed compare then sees it below 2^63.
    let threshold = _mm256_set1_epi64x(threshold.min(1 << 53) as i64);
    for lanes in kept.chunks_exact_mut(4) {
        let mut z = z0;
        z = times(
            _mm256_xor_si256(z, _mm256_srli_epi64::<30>(z)),
            0xBF58_476D_1CE4_E5B9,
        );
        z = times(
            _mm256_xor_si256(z, _mm256_srli_epi64::<27>(z)),
            0x94D0_49BB_1331_11EB,
        );
        z = _mm256_xor_si256(z, _mm256_srli_epi64::<31>(z));
        let keep = _mm256_cmpgt_epi64(threshold, _mm256_srli_epi64::<11>(z));
        let bits = _mm256_movemask_pd(_mm256_castsi256_pd(keep)) as usize;
        lanes.copy_from_slice(&LANES4[bits]);
        z0 = _mm256_add_epi64(z0, step);
    }
}

/// ⌈density · 2^53⌉: the draws whose top 53 bits are below it are kept (density in (0, 1]).
pub fn keep_threshold(density: f64) -> u64 {
    (density * (1u64 << 53) as f64).ceil() as u64
}

/// An exact Σ|v| over the values of one float width (f32 or f64 magnitudes, by their bits): per
/// binary exponent, the sum of the integer significands in u64 (an f64 significand split in
/// two, its low [`SPLIT`] bits and the rest; room for 2^37 values at any exponent). Sums of the
/// same values in any order, merged with [`L1Sum::absorb`] in any order, are equal. 2 KiB for
/// f32 magnitudes, 32 KiB for f64 ones.
#[derive(Clone, Debug, PartialEq)]
pub struct L1Sum {
    /// Fraction bits of the width: 23 or 52.
    frac: u32,
    /// Bins per exponent: 1 for f32 (a 24-bit significand fits), 2 for f64.
    stride: usize,
    bins: Vec<u64>,
}

/// Where an f64 significand is split between its two bins.
const SPLIT: u32 = 26;

impl L1Sum {
    /// For magnitudes of `key_bits`-bit floats (32 or 64, as [`super::key_bits`] says).
    pub fn new(key_bits: u32) -> L1Sum {
        let (frac, stride) = if key_bits == 32 { (23, 1) } else { (52, 2) };
        L1Sum {
            frac,
            stride,
            bins: vec![0; stride << (key_bits - 1 - frac)],
        }
    }

    /// Adds the magnitude whose bits (sign bit clear) are `bits`.
    #[inline(always)]
    pub fn add_bits(&mut self, bits: u64) {
        let (at, significand) = self.place(bits);
        self.add_at(at, significand);
    }

    /// The bin of a magnitude's exponent and its integer significand.
    #[inline(always)]
    fn place(&self, bits: u64) -> (usize, u64) {
        let exp = (bits >> self.frac) as usize;
        let significand = (bits & ((1 << self.frac) - 1)) | (((exp != 0) as u64) << self.frac);
        (
            (exp * self.stride).min(self.bins.len() - self.stride),
            significand,
        )
    }

    #[inline(always)]
    fn add_at(&mut self, at: usize, significand: u64) {
        if self.stride == 1 {
            self.bins[at] += significand;
        } else {
            self.bins[at] += significand & ((1 << SPLIT) - 1);
            self.bins[at + 1] += significand >> SPLIT;
        }
    }

    pub fn absorb(&mut self, other: &L1Sum) {
        for (a, b) in self.bins.iter_mut().zip(&other.bins) {
            *a += b;
        }
    }

    /// The sum as an f64: each exponent's total scaled, added from the smallest exponent up.
    pub fn value(&self) -> f64 {
        let exponents = self.bins.len() / self.stride;
        let unit = (exponents / 2 - 1) as i32 + self.frac as i32;
        let mut sum = 0.0;
        for (exp, bins) in self.bins.chunks(self.stride).enumerate() {
            let total = match *bins {
                [low, high] => low as f64 + high as f64 * (1u64 << SPLIT) as f64,
                _ => bins[0] as f64,
            };
            // A subnormal's significand counts the units of exponent 1's.
            sum += total * pow2(exp.max(1) as i32 - unit);
        }
        sum
    }
}

/// 2^p exactly, for p in -1074..=1023.
fn pow2(p: i32) -> f64 {
    if p >= -1022 {
        f64::from_bits(((p + 1023) as u64) << 52)
    } else {
        f64::from_bits(1 << (p + 1074))
    }
}

/// Interleaved partial sums per kind (dropped, kept): consecutive elements add to different
/// bins, so the additions do not wait on one another.
const LANES: usize = 4;

/// One input's norms over a tensor, of the dropped and of the kept |δ|: fed piece by piece, in
/// any order, then [`DareNorms::factor`] is its rescaling.
#[derive(Clone, Debug, PartialEq)]
pub struct DareNorms {
    /// Lane l's sum of the dropped |δ| is part 2l, of the kept ones part 2l + 1.
    parts: Vec<L1Sum>,
}

impl DareNorms {
    pub fn new(dtype: FloatDtype) -> DareNorms {
        DareNorms {
            parts: vec![L1Sum::new(super::key_bits(dtype)); 2 * LANES],
        }
    }

    /// The exact ‖δ‖₁ and ‖kept δ‖₁.
    pub fn sums(&self) -> (L1Sum, L1Sum) {
        let (mut all, mut kept) = (self.parts[0].clone(), self.parts[1].clone());
        for (part, sum) in self.parts.iter().enumerate().skip(1) {
            all.absorb(sum);
            if part % 2 == 1 && part > 1 {
                kept.absorb(sum);
            }
        }
        (all, kept)
    }

    /// Adds the elements `first..` of the tensor: `x` and `base` are the same piece of the
    /// input and of the base, of the `dtype` this was made for; δ is taken as the merge
    /// kernels take it.
    pub fn feed(
        &mut self,
        dtype: FloatDtype,
        mask: &DareMask,
        threshold: u64,
        first: u64,
        x: &[u8],
        base: &[u8],
    ) -> Result<(), MathError> {
        if x.len() != base.len() || !x.len().is_multiple_of(dtype.size()) {
            return Err(MathError::LengthMismatch {
                what: "DARE norm piece bytes (input and base alike, whole elements)",
                expected: base.len() - base.len() % dtype.size(),
                actual: x.len(),
            });
        }
        if dtype == FloatDtype::F64 {
            self.feed_bits::<u64>(dtype, mask, threshold, first, x, base, load_bits64);
        } else {
            let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
            self.feed_bits::<u32>(dtype, mask, threshold, first, x, base, load);
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn feed_bits<B: Bits>(
        &mut self,
        dtype: FloatDtype,
        mask: &DareMask,
        threshold: u64,
        first: u64,
        x: &[u8],
        base: &[u8],
        load: impl Fn(&[u8], &mut [B]),
    ) {
        let size = dtype.size();
        let (mut xs, mut bs) = ([B::default(); BLOCK], [B::default(); BLOCK]);
        let numel = x.len() / size;
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            let bytes = start * size..(start + n) * size;
            load(&x[bytes.clone()], &mut xs[..n]);
            load(&base[bytes], &mut bs[..n]);
            let at = first + start as u64;
            let mut kept = [false; BLOCK];
            mask.keep_block(at, threshold, &mut kept);
            let mut magnitudes = [0u64; BLOCK];
            for e in 0..n {
                magnitudes[e] = xs[e].delta(bs[e]).1.into() as u64;
            }
            self.add_block(&magnitudes[..n], &kept);
        }
    }

    /// Adds `magnitudes` (bits) to the dropped or kept sums of their lanes. For f32 ones (one
    /// bin per exponent) the loop is written out over the parts' bins; f64 ones take
    /// [`L1Sum::add_bits`].
    #[inline(always)]
    fn add_block(&mut self, magnitudes: &[u64], kept: &[bool; BLOCK]) {
        let part = |e: usize| 2 * (e % LANES) + kept[e] as usize;
        if self.parts[0].stride != 1 {
            for (e, &m) in magnitudes.iter().enumerate() {
                self.parts[part(e)].add_bits(m);
            }
            return;
        }
        let mut bins: Vec<&mut [u64]> = self.parts.iter_mut().map(|p| &mut p.bins[..]).collect();
        for (e, &m) in magnitudes.iter().enumerate() {
            let exp = (m >> 23) as usize;
            let significand = (m & ((1 << 23) - 1)) | (((exp != 0) as u64) << 23);
            bins[part(e)][exp & 255] += significand;
        }
    }

    pub fn absorb(&mut self, other: &DareNorms) {
        for (a, b) in self.parts.iter_mut().zip(&other.parts) {
            a.absorb(b);
        }
    }

    /// ‖δ‖₁ / ‖kept δ‖₁, or 1 when either is below mergekit's 1e-7.
    pub fn factor(&self) -> f64 {
        let (all, kept) = self.sums();
        let (all, kept) = (all.value(), kept.value());
        if all < RESCALE_EPS || kept < RESCALE_EPS {
            1.0
        } else {
            all / kept
        }
    }
}
