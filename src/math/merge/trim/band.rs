//! The cut in one pass: [`TrimBand`] keeps the keys in a band around a sampled estimate of the
//! cut and selects the cut among them in memory ([`select_desc`]).

use super::{check_trim_chunk, keys, TrimCut, TrimPlan, TrimShare};
use crate::math::dtype::FloatDtype;
use crate::math::merge::bits::{small_at, Bits};
use crate::math::merge::{BLOCK, LANES};
use crate::math::simd;
use crate::math::MathError;

/// The cut in one pass instead of [`TrimFinder`](super::TrimFinder)'s three or more: a sample of the keys
/// estimates where the cut lies; one pass over every element counts the keys above a band
/// around the estimate and keeps the keys inside it; the cut is then selected among the kept
/// keys in memory ([`resolve`](Self::resolve)). Exact whatever the sample: when the band
/// misses the cut (a sample unlike the rest), `resolve` says so and the caller makes the
/// [`TrimFinder`](super::TrimFinder) passes instead.
///
/// The band spans the sample's estimate of the cut's rank plus or minus five standard
/// deviations of a sample quantile (and 16 ranks), so it holds about 10 / sqrt(sample size)
/// of the elements: 2% for a sample of 1 in 128 of a million elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrimBand {
    /// Keys in [lo, hi] are kept, keys above `hi` only counted.
    lo: i64,
    hi: i64,
    /// How many keys trimming keeps (floor(density * numel)).
    keep: u64,
}

impl TrimBand {
    /// The plan for `numel` elements from `sample`, the keys of some of them in any order
    /// (reordered here); with no sample the band holds every key (for a group small enough to
    /// hold whole).
    pub fn plan(
        numel: u64,
        share: impl Into<TrimShare>,
        sample: Option<&mut [i64]>,
    ) -> Result<TrimPlan, MathError> {
        let share = share.into();
        share.check()?;
        let keep = share.keep(numel);
        if keep == numel {
            return Ok(TrimPlan::Cut(TrimCut::all()));
        }
        if keep == 0 {
            return Ok(TrimPlan::Cut(TrimCut::none()));
        }
        let (mut lo, mut hi) = (0, i64::MAX);
        if let Some(s) = sample.filter(|s| !s.is_empty()) {
            let n = s.len() as f64;
            let p = keep as f64 / numel as f64;
            // The cut's rank in the sample (0-based, largest first) and the margin around it.
            let rank = p * n;
            let margin = 5.0 * (n * p * (1.0 - p)).sqrt() + 16.0;
            let mut at = |r: usize| *s.select_nth_unstable_by(r, |a, b| b.cmp(a)).1;
            if rank - margin >= 0.0 {
                hi = at((rank - margin) as usize);
            }
            if rank + margin < n - 1.0 {
                lo = at((rank + margin).ceil() as usize);
            }
        }
        Ok(TrimPlan::Band(TrimBand { lo, hi, keep }))
    }

    /// The share of `sample` inside the band: about the share of all keys the band pass
    /// will keep (all of them without a sample).
    pub fn share(&self, sample: Option<&[i64]>) -> f64 {
        match sample.filter(|s| !s.is_empty()) {
            None => 1.0,
            Some(s) => {
                let inside = s.iter().filter(|&&k| k >= self.lo && k <= self.hi).count();
                inside as f64 / s.len() as f64
            }
        }
    }

    /// One chunk of a checkpoint and the matching chunk of the base: appends the keys inside
    /// the band to `kept`, in flat order, and returns how many keys lie above it.
    pub fn collect(
        &self,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
        kept: &mut Vec<i64>,
    ) -> Result<u64, MathError> {
        check_trim_chunk(dtype, input, base)?;
        Ok(band_collect(self, dtype, input, base, kept))
    }

    /// This band keeping `keep` keys instead: for SCE, whose count kept (a share of the
    /// non-zero variances) only the band pass itself counts; the band is planned from the
    /// sample's estimate of it, and [`resolve`](Self::resolve) says when that missed.
    pub fn keeping(self, keep: u64) -> TrimBand {
        TrimBand { keep, ..self }
    }

    /// The band pass over keys already computed (SCE's variance keys), in flat order: appends
    /// those inside the band to `kept` and returns how many lie above it.
    pub fn collect_keys(&self, keys: &[i64], kept: &mut Vec<i64>) -> u64 {
        let above = keys.iter().map(|&k| (k > self.hi) as u64).sum();
        kept.extend(keys.iter().filter(|&&k| k >= self.lo && k <= self.hi));
        above
    }

    /// Whether the keys of a chunk equal to the base's (all 0, never above the band) are
    /// inside it.
    pub fn holds_zero(&self) -> bool {
        self.lo == 0
    }

    /// The cut from one pass: `above`, the keys above the band in all chunks, and per chunk in
    /// flat order the keys inside it (`.0`) plus that chunk's keys 0 inside it not listed
    /// (`.1`: a chunk equal to the base's). Also returns how many keys equal to the cut each
    /// chunk holds, which decides each chunk's [`TrimCut::state`]. None when the cut is
    /// outside the band.
    pub fn resolve(&self, above: u64, chunks: &[(&[i64], u64)]) -> Option<(TrimCut, Vec<u64>)> {
        let inside: u64 = chunks.iter().map(|(k, z)| k.len() as u64 + z).sum();
        if above >= self.keep || above + inside < self.keep {
            return None;
        }
        let threshold = select_desc(chunks, self.keep - above);
        let greater: u64 = chunks
            .iter()
            .map(|(k, _)| k.iter().filter(|&&x| x > threshold).count() as u64)
            .sum();
        let equal: Vec<u64> = chunks
            .iter()
            .map(|(k, z)| {
                let listed = k.iter().filter(|&&x| x == threshold).count() as u64;
                listed + if threshold == 0 { *z } else { 0 }
            })
            .collect();
        let cut = TrimCut {
            threshold,
            need_equal: self.keep - above - greater,
            total_equal: equal.iter().sum(),
        };
        Some((cut, equal))
    }
}

simd::dispatch! {
    /// The band pass over one chunk, for the best instruction set the CPU has.
    fn band_collect(
        band: &TrimBand,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
        kept: &mut Vec<i64>,
    ) -> u64;
    ["avx512f"] => band_collect_avx512,
    ["avx2"] => band_collect_by_mask,
    _ => band_collect_by_mask,
}

/// [`band_collect_body`] with the 32-bit keys inside the band picked by AVX-512F's compress
/// store ([`compress_avx512`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn band_collect_avx512(
    band: &TrimBand,
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    kept: &mut Vec<i64>,
) -> u64 {
    let compress = |key: &[i32; BLOCK], n: usize, lo, hi, kept: &mut Vec<i64>| {
        compress_avx512(&key[..n], lo, hi, kept)
    };
    band_collect_body(band, dtype, input, base, kept, compress)
}

/// [`band_collect_body`] with every key width picked by [`inside_by_mask`].
#[inline(always)]
fn band_collect_by_mask(
    band: &TrimBand,
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    kept: &mut Vec<i64>,
) -> u64 {
    band_collect_body(band, dtype, input, base, kept, inside_by_mask::<i32>)
}

/// The band pass; `inside32` appends the 32-bit keys inside the band (see [`band_blocks`]).
#[inline(always)]
fn band_collect_body(
    band: &TrimBand,
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    kept: &mut Vec<i64>,
    inside32: impl Fn(&[i32; BLOCK], usize, i32, i32, &mut Vec<i64>),
) -> u64 {
    if dtype == FloatDtype::F64 {
        let inside = inside_by_mask::<i64>;
        return band_blocks(dtype, input, base, (band.lo, band.hi), kept, inside);
    }
    // 32-bit keys (at most 0x7FFF_FFFF), twice as many per vector: hi clamped to that.
    let hi = band.hi.min(i32::MAX as i64) as i32;
    band_blocks(dtype, input, base, (band.lo as i32, hi), kept, inside32)
}

/// The keys of 32-bit (i32) or 64-bit (i64) width, in a block.
pub(super) trait BandKey: Copy + Default + Ord + Into<i64> {
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [Self]);
}

impl BandKey for i32 {
    #[inline(always)]
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i32]) {
        let n = key.len();
        if dtype == FloatDtype::F32 {
            let (x, b) = (&x[..4 * n], &b[..4 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(4).zip(b.chunks_exact(4))) {
                let xv = u32::from_le_bytes(x.try_into().expect("4 bytes"));
                let bv = u32::from_le_bytes(b.try_into().expect("4 bytes"));
                *k = xv.delta(bv).1;
            }
        } else {
            for (e, k) in key.iter_mut().enumerate() {
                let (xv, bv) = (small_at(dtype, x, e), small_at(dtype, b, e));
                *k = xv.to_bits().delta(bv.to_bits()).1;
            }
        }
    }
}

impl BandKey for i64 {
    #[inline(always)]
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i64]) {
        keys(dtype, x, b, key)
    }
}

/// [`inside_by_mask`] for i32 keys with AVX-512F's compress store: 16 keys compared and the
/// ones inside stored side by side in a few instructions.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) fn compress_avx512(key: &[i32], lo: i32, hi: i32, kept: &mut Vec<i64>) {
    use std::arch::x86_64::*;
    let mut inside = [0i32; BLOCK];
    let mut w = 0usize;
    let (lo_v, hi_v) = (_mm512_set1_epi32(lo), _mm512_set1_epi32(hi));
    let mut lanes = key.chunks_exact(LANES);
    for c in &mut lanes {
        // SAFETY: `c` holds LANES = 16 i32, one unaligned 512-bit load.
        let v = unsafe { _mm512_loadu_si512(c.as_ptr().cast()) };
        let m = _mm512_cmpge_epi32_mask(v, lo_v) & _mm512_cmple_epi32_mask(v, hi_v);
        // SAFETY: w + popcount(m) <= the keys seen so far <= key.len() <= BLOCK, so the
        // selected lanes are stored inside `inside`.
        unsafe { _mm512_mask_compressstoreu_epi32(inside.as_mut_ptr().add(w).cast(), m, v) };
        w += m.count_ones() as usize;
    }
    for &k in lanes.remainder() {
        if (k >= lo) & (k <= hi) {
            inside[w] = k;
            w += 1;
        }
    }
    kept.extend(inside[..w].iter().map(|&k| k as i64));
}

/// The band pass, block by block: counting the keys above `range` vectorises, and `inside`
/// appends the keys in it ([`inside_by_mask`], or AVX-512's compress for i32 keys).
#[inline(always)]
fn band_blocks<K: BandKey>(
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    (lo, hi): (K, K),
    kept: &mut Vec<i64>,
    inside: impl Fn(&[K; BLOCK], usize, K, K, &mut Vec<i64>),
) -> u64 {
    let size = dtype.size();
    let numel = input.len() / size;
    let mut key = [K::default(); BLOCK];
    let mut above = 0u64;
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let r = start * size..(start + n) * size;
        K::fill(dtype, &input[r.clone()], &base[r], &mut key[..n]);
        // A partial block's tail keys are 0 (and never above the band, nor counted inside).
        key[n..].fill(K::default());
        let mut up = 0u32;
        for &k in key.iter() {
            up += (k > hi) as u32;
        }
        above += up as u64;
        inside(&key, n, lo, hi, kept);
    }
    above
}

/// Appends the keys in [lo, hi] among the first `n` of a block to `kept`, from a bit mask per
/// [`LANES`] keys: no branch per key (the keys inside are few and scattered, so a branch per
/// key would mispredict on each of them).
#[inline(always)]
pub(super) fn inside_by_mask<K: BandKey>(
    key: &[K; BLOCK],
    n: usize,
    lo: K,
    hi: K,
    kept: &mut Vec<i64>,
) {
    for (c, lanes) in key.chunks_exact(LANES).enumerate() {
        let mut mask = 0u32;
        for (l, &k) in lanes.iter().enumerate() {
            mask |= (((k >= lo) & (k <= hi)) as u32) << l;
        }
        // Lanes past `n` are not keys.
        mask &= (1u32 << n.saturating_sub(c * LANES).min(LANES)) - 1;
        while mask != 0 {
            kept.push(lanes[mask.trailing_zeros() as usize].into());
            mask &= mask - 1;
        }
    }
}

/// The `rank`-th largest (1-based, at most their number) of the non-negative keys in `chunks`
/// (listed keys, and counts of unlisted zeros): a radix select over the bits where they
/// differ, 16 at a time, in memory.
pub(super) fn select_desc(chunks: &[(&[i64], u64)], rank: u64) -> i64 {
    let listed = || chunks.iter().flat_map(|(k, _)| k.iter().map(|&x| x as u64));
    let zeros: u64 = chunks.iter().map(|(_, z)| z).sum();
    let (mut min, mut max) = if zeros > 0 { (0, 0) } else { (u64::MAX, 0) };
    for x in listed() {
        min = min.min(x);
        max = max.max(x);
    }
    // Every key shares the bits above `bits` (keys < 2^63, so bits < 64).
    let mut bits = 64 - (max ^ min).leading_zeros();
    let mut prefix = max >> bits;
    let mut need = rank;
    while bits > 0 {
        let width = bits.min(16);
        let low = bits - width;
        let mask = (1u64 << width) - 1;
        let mut hist = vec![0u64; 1 << width];
        for x in listed().filter(|x| x >> bits == prefix) {
            hist[((x >> low) & mask) as usize] += 1;
        }
        if prefix == 0 {
            hist[0] += zeros;
        }
        let mut digit = 0;
        for (d, &count) in hist.iter().enumerate().rev() {
            if count >= need {
                digit = d as u64;
                break;
            }
            need -= count;
        }
        prefix = (prefix << width) | digit;
        bits = low;
    }
    prefix as i64
}
