//! Floating-point tensor dtypes and their exact little-endian conversions to and from f64.
//!
//! Loading is exact for every dtype (each widens to f64 without rounding). Storing rounds the
//! f64 *once*, to nearest with ties to even. That is deliberately not `half::f16::from_f64` /
//! `half::bf16::from_f64`: half 2.7 converts through f32 when the CPU has F16C (two roundings:
//! a value just above a halfway point can land on it and then round to even the wrong way) and
//! its software fallback truncates the low 32 mantissa bits before rounding (which loses the
//! sticky bit). `round_f64_to_small` does the single rounding on the integer bits instead.

use super::MathError;

/// The float dtypes that codemerge merges; every other dtype is copied unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FloatDtype {
    F64,
    F32,
    F16,
    BF16,
}

impl FloatDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            FloatDtype::F64 => 8,
            FloatDtype::F32 => 4,
            FloatDtype::F16 | FloatDtype::BF16 => 2,
        }
    }

    /// The dtype for a safetensors header name ("F64", "F32", "F16", "BF16"); `None` for the
    /// dtypes that are not merged.
    pub fn from_safetensors_name(name: &str) -> Option<FloatDtype> {
        match name {
            "F64" => Some(FloatDtype::F64),
            "F32" => Some(FloatDtype::F32),
            "F16" => Some(FloatDtype::F16),
            "BF16" => Some(FloatDtype::BF16),
            _ => None,
        }
    }

    /// The safetensors header name.
    pub fn safetensors_name(self) -> &'static str {
        match self {
            FloatDtype::F64 => "F64",
            FloatDtype::F32 => "F32",
            FloatDtype::F16 => "F16",
            FloatDtype::BF16 => "BF16",
        }
    }
}

fn check_lengths(dtype: FloatDtype, bytes: usize, values: usize) -> Result<(), MathError> {
    if bytes != values * dtype.size() {
        return Err(MathError::LengthMismatch {
            what: "byte buffer for the element count of this dtype",
            expected: values * dtype.size(),
            actual: bytes,
        });
    }
    Ok(())
}

/// Decodes one element (exact widening).
#[inline]
pub(crate) fn load_one(dtype: FloatDtype, b: &[u8]) -> f64 {
    match dtype {
        FloatDtype::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        FloatDtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        FloatDtype::F16 => half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f64(),
        FloatDtype::BF16 => f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16) as f64,
    }
}

/// Encodes one element with a single round-to-nearest-even.
#[inline]
pub(crate) fn store_one(dtype: FloatDtype, v: f64, out: &mut [u8]) {
    match dtype {
        FloatDtype::F64 => out[..8].copy_from_slice(&v.to_le_bytes()),
        // Rust's `as f32` is IEEE round-to-nearest-even, with overflow to infinity.
        FloatDtype::F32 => out[..4].copy_from_slice(&(v as f32).to_le_bytes()),
        FloatDtype::F16 => out[..2].copy_from_slice(&round_f64_to_small(v, 5, 10).to_le_bytes()),
        FloatDtype::BF16 => out[..2].copy_from_slice(&round_f64_to_small(v, 8, 7).to_le_bytes()),
    }
}

/// Little-endian `bytes` of `dtype` into f64 values; `out.len()` must be the element count.
pub fn load(dtype: FloatDtype, bytes: &[u8], out: &mut [f64]) -> Result<(), MathError> {
    check_lengths(dtype, bytes.len(), out.len())?;
    // One loop per dtype (the dispatch hoisted out) so each compiles to a tight, vectorised loop.
    match dtype {
        FloatDtype::F64 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(8)) {
                *o = f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
            }
        }
        FloatDtype::F32 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64;
            }
        }
        FloatDtype::F16 | FloatDtype::BF16 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = load_one(dtype, b);
            }
        }
    }
    Ok(())
}

/// f64 values into little-endian `dtype` bytes, rounding once to nearest-even; values beyond the
/// dtype's range become ±inf as IEEE rounding prescribes.
pub fn store(dtype: FloatDtype, vals: &[f64], out: &mut [u8]) -> Result<(), MathError> {
    check_lengths(dtype, out.len(), vals.len())?;
    encode(dtype, vals, out);
    Ok(())
}

/// [`store`] without the length check, inlined into the merge kernels (and so compiled for
/// their instruction set); encodes min(vals, out elements) elements.
#[inline(always)]
pub(crate) fn encode(dtype: FloatDtype, vals: &[f64], out: &mut [u8]) {
    match dtype {
        FloatDtype::F64 => {
            for (v, o) in vals.iter().zip(out.chunks_exact_mut(8)) {
                o.copy_from_slice(&v.to_le_bytes());
            }
        }
        FloatDtype::F32 => {
            for (v, o) in vals.iter().zip(out.chunks_exact_mut(4)) {
                // Rust's `as f32` is IEEE round-to-nearest-even, with overflow to infinity.
                o.copy_from_slice(&(*v as f32).to_le_bytes());
            }
        }
        FloatDtype::F16 | FloatDtype::BF16 => {
            for (v, o) in vals.iter().zip(out.chunks_exact_mut(2)) {
                store_one(dtype, *v, o);
            }
        }
    }
}

/// Index of the first NaN or ±inf element, used to reject uploads (api/openapi.yaml,
/// `non_finite_value`). A trailing partial element is ignored; the safetensors layer has
/// already checked sizes.
pub fn first_non_finite(dtype: FloatDtype, bytes: &[u8]) -> Option<usize> {
    // Checked on the bit patterns: an all-ones exponent field means NaN or infinity.
    match dtype {
        FloatDtype::F64 => first_hit(bytes, |b: [u8; 8]| {
            u64::from_le_bytes(b) & 0x7FF0_0000_0000_0000 == 0x7FF0_0000_0000_0000
        }),
        FloatDtype::F32 => first_hit(bytes, |b: [u8; 4]| {
            u32::from_le_bytes(b) & 0x7F80_0000 == 0x7F80_0000
        }),
        FloatDtype::F16 => first_hit(bytes, |b: [u8; 2]| u16::from_le_bytes(b) & 0x7C00 == 0x7C00),
        FloatDtype::BF16 => first_hit(bytes, |b: [u8; 2]| u16::from_le_bytes(b) & 0x7F80 == 0x7F80),
    }
}

/// Index of the first `N`-byte element for which `hit` holds. Every upload byte passes through
/// here, so blocks are tested whole, without an early exit, which the compiler vectorizes (2-4x
/// faster than `position`); only a block with a hit is searched element by element.
fn first_hit<const N: usize>(bytes: &[u8], hit: impl Fn([u8; N]) -> bool) -> Option<usize> {
    const BLOCK: usize = 256;
    let elem = |b: &[u8]| -> [u8; N] { b.try_into().expect("chunks_exact yields N bytes") };
    for (k, block) in bytes.chunks(BLOCK * N).enumerate() {
        if block
            .chunks_exact(N)
            .fold(false, |any, b| any | hit(elem(b)))
        {
            return block
                .chunks_exact(N)
                .position(|b| hit(elem(b)))
                .map(|i| k * BLOCK + i);
        }
    }
    None
}

/// Rounds `v` once, to nearest with ties to even, into a binary format with `ebits` exponent bits
/// and `mbits` stored mantissa bits (at most 16 bits in total). Handles ±0, subnormals, overflow
/// to ±inf and NaN (returned as the canonical quiet NaN with the sign kept).
pub(crate) fn round_f64_to_small(v: f64, ebits: u32, mbits: u32) -> u16 {
    let bits = v.to_bits();
    let sign = ((bits >> 63) as u16) << (ebits + mbits);
    let exp_field = ((bits >> 52) & 0x7FF) as i64;
    let frac = bits & 0x000F_FFFF_FFFF_FFFF;
    let inf = (((1u32 << ebits) - 1) << mbits) as u16;
    if exp_field == 0x7FF {
        return if frac == 0 {
            sign | inf
        } else {
            sign | inf | (1 << (mbits - 1))
        };
    }
    if exp_field == 0 {
        // Zero or an f64 subnormal (< 2^-1022): far below half the smallest subnormal of any
        // 16-bit format, so it rounds to a signed zero.
        return sign;
    }
    // v = m * 2^(e - 52) with the 53-bit integer significand m.
    let m = frac | (1u64 << 52);
    let e = exp_field - 1023;
    let bias = (1i64 << (ebits - 1)) - 1;
    let emin = 1 - bias;
    // Number of low bits of m that fall below the target's last mantissa place.
    let shift = 52 - mbits as i64 + if e < emin { emin - e } else { 0 };
    if shift >= 64 {
        return sign;
    }
    let shift = shift as u32;
    let mut q = m >> shift;
    let rem = m & ((1u64 << shift) - 1);
    let halfway = 1u64 << (shift - 1);
    if rem > halfway || (rem == halfway && q & 1 == 1) {
        q += 1;
    }
    // For normals q carries the implicit bit (2^mbits), which adds one to the exponent field;
    // a carry out of the mantissa moves up one binade by itself. Subnormals have field 0 and
    // round up into the smallest normal the same way.
    let field = if e < emin {
        q
    } else {
        (((e + bias - 1) as u64) << mbits) + q
    };
    if field >= inf as u64 {
        return sign | inf;
    }
    sign | field as u16
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f16_bits(v: f64) -> u16 {
        round_f64_to_small(v, 5, 10)
    }
    fn bf16_bits(v: f64) -> u16 {
        round_f64_to_small(v, 8, 7)
    }

    #[test]
    fn f16_edges_round_once_to_nearest_even() {
        assert_eq!(f16_bits(0.0), 0x0000);
        assert_eq!(f16_bits(-0.0), 0x8000);
        assert_eq!(f16_bits(1.0), 0x3C00);
        assert_eq!(f16_bits(-2.0), 0xC000);
        assert_eq!(f16_bits(65504.0), 0x7BFF); // max finite
        assert_eq!(f16_bits(65519.99), 0x7BFF); // below the halfway point to 2^16
        assert_eq!(f16_bits(65520.0), 0x7C00); // halfway, rounds to even = overflow to inf
        assert_eq!(f16_bits(-1e10), 0xFC00);
        assert_eq!(f16_bits(f64::INFINITY), 0x7C00);
        assert_eq!(f16_bits(f64::NAN) & 0x7E00, 0x7E00);
        // Smallest subnormal 2^-24, its half rounds to even (0), just above half rounds up.
        assert_eq!(f16_bits(2f64.powi(-24)), 0x0001);
        assert_eq!(f16_bits(2f64.powi(-25)), 0x0000);
        assert_eq!(f16_bits(-2f64.powi(-25)), 0x8000);
        assert_eq!(f16_bits(2f64.powi(-25) * (1.0 + 2f64.powi(-40))), 0x0001);
        assert_eq!(f16_bits(3.0 * 2f64.powi(-25)), 0x0002); // 1.5 ulp -> 2 (even)
                                                            // Largest subnormal rounding up into the smallest normal.
        assert_eq!(f16_bits(2f64.powi(-14) - 2f64.powi(-26)), 0x0400);
        // 1 + 2^-11 is halfway between 1 and 1+2^-10: ties to even (1.0); a hair above goes up.
        assert_eq!(f16_bits(1.0 + 2f64.powi(-11)), 0x3C00);
        assert_eq!(f16_bits(1.0 + 3.0 * 2f64.powi(-11)), 0x3C02);
        // Double rounding trap: just above halfway by less than f32 can hold. Via f32 this
        // becomes exactly halfway and rounds down to even; a single rounding goes up.
        let v = 1.0 + 2f64.powi(-11) + 2f64.powi(-40);
        assert_eq!(f16_bits(v), 0x3C01);
        assert_ne!(half::f16::from_f32(v as f32).to_bits(), 0x3C01);
    }

    #[test]
    fn bf16_edges_round_once_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3F80);
        assert_eq!(bf16_bits(-0.0), 0x8000);
        assert_eq!(bf16_bits(1.0 + 2f64.powi(-8)), 0x3F80); // tie -> even
        assert_eq!(bf16_bits(1.0 + 3.0 * 2f64.powi(-8)), 0x3F82); // tie -> even (up)
        assert_eq!(bf16_bits(1.0 + 2f64.powi(-8) + 2f64.powi(-30)), 0x3F81);
        let max = f32::from_bits(0x7F7F_0000) as f64;
        assert_eq!(bf16_bits(max), 0x7F7F);
        assert_eq!(bf16_bits(2f64.powi(128) - 2f64.powi(119)), 0x7F80); // halfway -> even = inf
        assert_eq!(
            bf16_bits(2f64.powi(128) - 2f64.powi(119) - 2f64.powi(100)),
            0x7F7F
        );
        assert_eq!(bf16_bits(2f64.powi(-133)), 0x0001); // smallest subnormal
        assert_eq!(bf16_bits(2f64.powi(-134)), 0x0000); // its half, ties to even
        assert_eq!(bf16_bits(-3.0 * 2f64.powi(-134)), 0x8002);
        assert_eq!(bf16_bits(1e-310), 0x0000);
        assert_eq!(bf16_bits(f64::NEG_INFINITY), 0xFF80);
    }

    #[test]
    fn small_formats_agree_with_exhaustive_nearest_search() {
        // Independent check: for random values, the result is the nearest representable value
        // (found by decoding neighbours), ties to the even bit pattern.
        let mut r = crate::math::rng::Rng::new(99);
        for dtype in [FloatDtype::F16, FloatDtype::BF16] {
            for _ in 0..20_000 {
                let mag = 2f64.powf(r.next_f64() * 40.0 - 28.0);
                let v = if r.below(2) == 0 { mag } else { -mag };
                let mut buf = [0u8; 2];
                store_one(dtype, v, &mut buf);
                let got = u16::from_le_bytes(buf);
                let y = load_one(dtype, &buf);
                if y.is_infinite() {
                    continue;
                }
                for nb in [got.wrapping_sub(1), got.wrapping_add(1)] {
                    let z = load_one(dtype, &nb.to_le_bytes());
                    if !z.is_finite() || (z.to_bits() >> 63) != (y.to_bits() >> 63) {
                        continue;
                    }
                    let (dy, dz) = ((v - y).abs(), (v - z).abs());
                    assert!(dy < dz || (dy == dz && got & 1 == 0), "{dtype:?} {v:e}");
                }
            }
        }
    }

    #[test]
    fn load_store_round_trip_and_length_checks() {
        for dtype in [
            FloatDtype::F64,
            FloatDtype::F32,
            FloatDtype::F16,
            FloatDtype::BF16,
        ] {
            let vals = [0.0, -0.0, 1.5, -2.25, 0.125];
            let mut bytes = vec![0u8; vals.len() * dtype.size()];
            store(dtype, &vals, &mut bytes).unwrap();
            let mut back = [9.0; 5];
            load(dtype, &bytes, &mut back).unwrap();
            assert_eq!(
                back.map(f64::to_bits),
                vals.map(f64::to_bits),
                "{dtype:?} round trip"
            );
            assert!(load(dtype, &bytes[1..], &mut back).is_err());
            assert_eq!(
                FloatDtype::from_safetensors_name(dtype.safetensors_name()),
                Some(dtype)
            );
        }
        assert_eq!(FloatDtype::from_safetensors_name("I64"), None);
        assert_eq!(f32::from_le_bytes([0, 0, 0x80, 0x3F]), 1.0);
    }

    #[test]
    fn first_non_finite_finds_nan_and_inf() {
        for dtype in [
            FloatDtype::F64,
            FloatDtype::F32,
            FloatDtype::F16,
            FloatDtype::BF16,
        ] {
            let mut bytes = vec![0u8; 6 * dtype.size()];
            store(dtype, &[1.0, -0.0, 65504.0, 3.0, 4.0, 5.0], &mut bytes).unwrap();
            assert_eq!(first_non_finite(dtype, &bytes), None, "{dtype:?}");
            store_one(dtype, f64::NEG_INFINITY, &mut bytes[4 * dtype.size()..]);
            store_one(dtype, f64::NAN, &mut bytes[5 * dtype.size()..]);
            assert_eq!(first_non_finite(dtype, &bytes), Some(4), "{dtype:?}");
        }
    }

    #[test]
    fn first_non_finite_is_found_past_the_first_block_and_not_in_a_partial_element() {
        for dtype in [
            FloatDtype::F64,
            FloatDtype::F32,
            FloatDtype::F16,
            FloatDtype::BF16,
        ] {
            let n = 1000;
            let mut bytes = vec![0u8; n * dtype.size() + 1];
            store(dtype, &vec![1.5; n], &mut bytes[..n * dtype.size()]).unwrap();
            // A lone 0xFF byte after the last element is not an element.
            bytes[n * dtype.size()] = 0xFF;
            assert_eq!(first_non_finite(dtype, &bytes), None, "{dtype:?}");
            for at in [999, 700, 256, 255] {
                store_one(dtype, f64::INFINITY, &mut bytes[at * dtype.size()..]);
                assert_eq!(first_non_finite(dtype, &bytes), Some(at), "{dtype:?}");
            }
        }
    }
}
