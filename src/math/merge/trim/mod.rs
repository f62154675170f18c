//! Trimming for `ties` (density < 1): per checkpoint, the floor(density · numel) largest |δ| of
//! a tensor (or, for `trim: model`, of all its float tensors together) are kept, equal
//! magnitudes at the cut going to the lower flat index. Breadcrumbs makes two such cuts per
//! checkpoint and tensor ([`TrimShare`]), the same way.
//!
//! |δ| is ranked by the bits of its IEEE magnitude (non-negative floats order like their bit
//! patterns): a 32-bit key for F32/F16/BF16, a 64-bit key for F64. The cut is found without
//! holding the tensor, in one of two ways that give the same [`TrimCut`]:
//! - [`TrimBand`] (`band`), one pass: a sample places a band of keys around the cut, the pass
//!   counts the keys above the band and keeps those inside it, and the cut is selected among
//!   them in memory; it says so when the band missed.
//! - [`TrimFinder`] (`radix`), an exact radix select: one pass per 11 key bits below the
//!   (always clear) sign bit — 3 passes (32-bit) or 6 (64-bit), each a 2,048-bucket histogram
//!   of the next bits among the elements whose higher bits equal the prefix found so far.
//!   Histograms add, so a pass can be split across threads ([`TrimPass`]).
//!
//! A [`TrimCut`] gives each chunk an independent [`TrimState`]: the threshold key and how many
//! elements *equal* to it that chunk still keeps. Only when equal keys straddle the cut does
//! that depend on the chunks before: the band's kept keys tell, or after the radix passes one
//! more counting pass ([`TrimCut::count_equal`]).

mod band;
mod radix;

#[cfg(test)]
mod tests;

pub use band::TrimBand;
pub use radix::{TrimFinder, TrimPass, TRIM_BUCKETS};

use super::bits::{small_at, Bits};
use super::{check_density, BLOCK};
use crate::math::dtype::FloatDtype;
use crate::math::MathError;

/// The radix key width of a dtype's |δ| (see the module docs).
pub fn key_bits(dtype: FloatDtype) -> u32 {
    if dtype == FloatDtype::F64 {
        64
    } else {
        32
    }
}

/// The radix key of |δ|, δ = x − b in the working precision (see the module docs), for the
/// first `key.len()` elements: the magnitude's bit pattern, sign bit clear. The same numbers as
/// the kernels' [`Bits::delta`], so trimming and merging rank identical values.
#[inline(always)]
fn keys(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i64]) {
    let n = key.len();
    match dtype {
        FloatDtype::F64 => {
            let (x, b) = (&x[..8 * n], &b[..8 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(8).zip(b.chunks_exact(8))) {
                let xv = u64::from_le_bytes(x.try_into().expect("8 bytes"));
                let bv = u64::from_le_bytes(b.try_into().expect("8 bytes"));
                *k = xv.delta(bv).1;
            }
        }
        FloatDtype::F32 => {
            let (x, b) = (&x[..4 * n], &b[..4 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(4).zip(b.chunks_exact(4))) {
                let xv = u32::from_le_bytes(x.try_into().expect("4 bytes"));
                let bv = u32::from_le_bytes(b.try_into().expect("4 bytes"));
                *k = xv.delta(bv).1 as i64;
            }
        }
        FloatDtype::F16 | FloatDtype::BF16 => {
            for (e, k) in key.iter_mut().enumerate() {
                let (xv, bv) = (small_at(dtype, x, e), small_at(dtype, b, e));
                *k = xv.to_bits().delta(bv.to_bits()).1 as i64;
            }
        }
    }
}

/// Which δ of one checkpoint survive trimming in one chunk, consumed element by element in flat
/// order: a key above `threshold` is kept, a key equal to it is kept while `equal_left` lasts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrimState {
    threshold: i64,
    equal_left: u64,
}

impl TrimState {
    /// Whether every key is kept, whatever it is ([`TrimCut::all`]'s state).
    pub fn keeps_all(&self) -> bool {
        self.threshold < 0 && self.equal_left == 0
    }

    /// Which elements of a block are kept, from their keys (in flat order).
    #[inline(always)]
    pub(in crate::math::merge) fn mask<B: Bits>(&mut self, key: &[B::Int], keep: &mut [bool]) {
        let t = B::key(self.threshold);
        for (k, m) in key.iter().zip(keep.iter_mut()) {
            *m = *k > t;
        }
        if self.equal_left > 0 {
            // Rare (equal magnitudes straddling the cut): the flat order decides.
            for (k, m) in key.iter().zip(keep.iter_mut()) {
                if *k == t && self.equal_left > 0 {
                    *m = true;
                    self.equal_left -= 1;
                }
            }
        }
    }
}

fn check_trim_chunk(dtype: FloatDtype, input: &[u8], base: &[u8]) -> Result<usize, MathError> {
    let size = dtype.size();
    if input.len() != base.len() || !input.len().is_multiple_of(size) {
        return Err(MathError::LengthMismatch {
            what: "ties trim chunk (input and base bytes, element-aligned)",
            expected: base.len(),
            actual: input.len(),
        });
    }
    Ok(input.len() / size)
}

/// Where trimming cuts one checkpoint: keys above `threshold` are kept, and of the
/// `total_equal` keys equal to it the first `need_equal` in flat order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrimCut {
    threshold: i64,
    need_equal: u64,
    total_equal: u64,
}

impl TrimCut {
    /// Every key kept.
    pub fn all() -> TrimCut {
        TrimCut {
            threshold: -1,
            need_equal: 0,
            total_equal: 0,
        }
    }

    pub(in crate::math::merge) fn none() -> TrimCut {
        // Keys are magnitudes' bits, never i64::MAX, so nothing is above or equal to it.
        TrimCut {
            threshold: i64::MAX,
            need_equal: 0,
            total_equal: 0,
        }
    }

    /// True when which of the keys equal to the threshold are kept depends on their flat
    /// position: then each chunk's state needs [`count_equal`](Self::count_equal) of the chunks
    /// before it.
    pub fn needs_equal_counts(&self) -> bool {
        self.need_equal > 0 && self.need_equal < self.total_equal
    }

    /// The threshold key (for a chunk equal to the base's, every key is 0).
    pub fn threshold(&self) -> i64 {
        self.threshold
    }

    /// How many keys of a chunk equal the threshold.
    pub fn count_equal(
        &self,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
    ) -> Result<u64, MathError> {
        let numel = check_trim_chunk(dtype, input, base)?;
        let size = dtype.size();
        let mut key = [0i64; BLOCK];
        let mut count = 0u64;
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            let r = start * size..(start + n) * size;
            keys(dtype, &input[r.clone()], &base[r], &mut key[..n]);
            count += key[..n].iter().filter(|&&k| k == self.threshold).count() as u64;
        }
        Ok(count)
    }

    /// The state of a chunk preceded (in flat order) by `equal_before` keys equal to the
    /// threshold; `equal_before` is ignored unless [`needs_equal_counts`](Self::needs_equal_counts).
    pub fn state(&self, equal_before: u64) -> TrimState {
        if self.need_equal == 0 {
            TrimState {
                threshold: self.threshold,
                equal_left: 0,
            }
        } else if self.need_equal == self.total_equal {
            // Every equal key is kept: key >= t, i.e. key > t - 1 (t >= 0 here).
            TrimState {
                threshold: self.threshold - 1,
                equal_left: 0,
            }
        } else {
            TrimState {
                threshold: self.threshold,
                equal_left: self.need_equal.saturating_sub(equal_before),
            }
        }
    }
}

/// How many of `numel` keys trimming keeps: floor(density * numel), never above numel even if
/// the product rounds up.
fn keep_count(numel: u64, density: f64) -> u64 {
    ((density * numel as f64).floor() as u64).min(numel)
}

/// How many of a group's largest keys a cut keeps (equal keys at the cut to the lower flat
/// index, as for every cut).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TrimShare {
    /// floor(density · numel): `ties`'s trim.
    Density(f64),
    /// One of the two cuts of Model Breadcrumbs (mergekit's `magnitude_outliers`) over n keys,
    /// with t = floor(density · n) and o = floor(gamma · n): the top min(o, n − t) when
    /// `outliers` (the cut above the kept band: those are dropped), else the top
    /// min(o + t, n) (the cut below it). An element is kept when it is inside the second and
    /// not inside the first: the t keys below the min(o, n − t) largest.
    Breadcrumbs {
        density: f64,
        gamma: f64,
        outliers: bool,
    },
    /// Exactly this many keys (at most all): SCE's cut, whose count depends on the tensor
    /// (floor(select_topk · its non-zero variances)).
    Count(u64),
}

impl From<f64> for TrimShare {
    fn from(density: f64) -> TrimShare {
        TrimShare::Density(density)
    }
}

impl TrimShare {
    /// Density in (0, 1], gamma in [0, 1].
    pub fn check(&self) -> Result<(), MathError> {
        match *self {
            TrimShare::Density(density) => check_density(density),
            TrimShare::Breadcrumbs { density, gamma, .. } => {
                check_density(density)?;
                check_gamma(gamma)
            }
            TrimShare::Count(_) => Ok(()),
        }
    }

    /// How many of `numel` keys the cut keeps.
    pub fn keep(&self, numel: u64) -> u64 {
        match *self {
            TrimShare::Density(density) => keep_count(numel, density),
            TrimShare::Breadcrumbs {
                density,
                gamma,
                outliers,
            } => {
                let (t, o) = (keep_count(numel, density), keep_count(numel, gamma));
                if outliers {
                    o.min(numel - t)
                } else {
                    (o + t).min(numel)
                }
            }
            TrimShare::Count(count) => count.min(numel),
        }
    }
}

pub(in crate::math::merge) fn check_gamma(gamma: f64) -> Result<(), MathError> {
    if !(0.0..=1.0).contains(&gamma) {
        return Err(MathError::InvalidParameter {
            name: "gamma",
            value: gamma.to_string(),
            expected: "gamma must be in [0, 1] (the share of largest |delta| dropped)",
        });
    }
    Ok(())
}

/// What trimming a group of `numel` elements needs: nothing more when density keeps all or
/// none of them, else one [`TrimBand`] pass.
#[derive(Clone, Copy, Debug)]
pub enum TrimPlan {
    Cut(TrimCut),
    Band(TrimBand),
}

/// Appends the keys of every element of a chunk (and the base's) to `out`: a trimming sample.
pub fn trim_keys(
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    out: &mut Vec<i64>,
) -> Result<(), MathError> {
    let numel = check_trim_chunk(dtype, input, base)?;
    let size = dtype.size();
    let mut key = [0i64; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let r = start * size..(start + n) * size;
        keys(dtype, &input[r.clone()], &base[r], &mut key[..n]);
        out.extend_from_slice(&key[..n]);
    }
    Ok(())
}
