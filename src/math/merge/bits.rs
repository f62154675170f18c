//! How the kernels and trimming read an element: as the bits of an f32 (F32, and F16/BF16
//! widened exactly) or of an f64 (F64), decoded block by block from little-endian bytes.

use crate::math::dtype::FloatDtype;

/// An F16 or BF16 element widened (exactly) to f32.
#[inline(always)]
pub(super) fn small_at(dtype: FloatDtype, x: &[u8], e: usize) -> f32 {
    let bits = u16::from_le_bytes([x[2 * e], x[2 * e + 1]]);
    if dtype == FloatDtype::BF16 {
        f32::from_bits((bits as u32) << 16)
    } else {
        half::f16::from_bits(bits).to_f32()
    }
}

/// An element as the kernels see it: the bits of an f32 (F32, and F16/BF16 widened exactly) or
/// of an f64 (F64). Sign classes come from the bits with signed integer compares (twice the
/// lanes of f64 compares for the narrow dtypes, and no decoding), values widen to f64 for the
/// sums.
pub(super) trait Bits: Copy + Default + PartialEq + Send {
    /// Signed integer of the same width, for keys and class tests.
    type Int: Copy + Default + PartialOrd + Into<i64>;
    /// > 0 (a positive zero is not).
    fn is_pos(self) -> bool;
    /// < 0 (a negative zero is not).
    fn is_neg(self) -> bool;
    fn value(self) -> f64;
    /// δ = self − base in the working precision, widened, and the radix key of |δ|.
    fn delta(self, base: Self) -> (f64, Self::Int);
    fn key(threshold: i64) -> Self::Int;
    /// The blocks as 32-bit bits, when that is what they are (for the kernels written for
    /// those alone).
    fn as_bits32<const N: usize>(blocks: &[[Self; N]]) -> Option<&[[u32; N]]>;
}

impl Bits for u32 {
    type Int = i32;
    #[inline(always)]
    fn is_pos(self) -> bool {
        (self as i32) > 0
    }
    #[inline(always)]
    fn is_neg(self) -> bool {
        // Flipping the sign bit makes exactly the negative non-zero values positive.
        ((self ^ 0x8000_0000) as i32) > 0
    }
    #[inline(always)]
    fn value(self) -> f64 {
        f32::from_bits(self) as f64
    }
    #[inline(always)]
    fn delta(self, base: u32) -> (f64, i32) {
        let d = f32::from_bits(self) - f32::from_bits(base);
        (d as f64, (d.to_bits() & 0x7FFF_FFFF) as i32)
    }
    #[inline(always)]
    fn key(threshold: i64) -> i32 {
        // Keys are below 0x7F80_0000 (finite magnitudes): clamping keeps every comparison.
        threshold.clamp(-1, i32::MAX as i64) as i32
    }
    #[inline(always)]
    fn as_bits32<const N: usize>(blocks: &[[u32; N]]) -> Option<&[[u32; N]]> {
        Some(blocks)
    }
}

impl Bits for u64 {
    type Int = i64;
    #[inline(always)]
    fn is_pos(self) -> bool {
        (self as i64) > 0
    }
    #[inline(always)]
    fn is_neg(self) -> bool {
        ((self ^ (1 << 63)) as i64) > 0
    }
    #[inline(always)]
    fn value(self) -> f64 {
        f64::from_bits(self)
    }
    #[inline(always)]
    fn delta(self, base: u64) -> (f64, i64) {
        let d = f64::from_bits(self) - f64::from_bits(base);
        (d, (d.to_bits() & !(1 << 63)) as i64)
    }
    #[inline(always)]
    fn key(threshold: i64) -> i64 {
        threshold
    }
    #[inline(always)]
    fn as_bits32<const N: usize>(_: &[[u64; N]]) -> Option<&[[u32; N]]> {
        None
    }
}

/// The first `out.len()` elements of `x` as f32 bits (F32, F16, BF16; the widening is exact).
#[inline(always)]
pub(super) fn load_bits32(dtype: FloatDtype, x: &[u8], out: &mut [u32]) {
    let n = out.len();
    match dtype {
        FloatDtype::F32 => {
            for (o, b) in out.iter_mut().zip(x[..4 * n].chunks_exact(4)) {
                *o = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        FloatDtype::BF16 => {
            for (o, b) in out.iter_mut().zip(x[..2 * n].chunks_exact(2)) {
                *o = (u16::from_le_bytes([b[0], b[1]]) as u32) << 16;
            }
        }
        _ => {
            for (e, o) in out.iter_mut().enumerate() {
                *o = small_at(dtype, x, e).to_bits();
            }
        }
    }
}

#[inline(always)]
pub(super) fn load_bits64(x: &[u8], out: &mut [u64]) {
    let n = out.len();
    for (o, b) in out.iter_mut().zip(x[..8 * n].chunks_exact(8)) {
        *o = u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
    }
}
