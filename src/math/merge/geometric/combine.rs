//! The output pass of the geometric merges: per element, b·Θ0 + Σ c_i y_i with the tensor's
//! coefficients, in f64, rounded once to the dtype.

use super::super::bits::{load_bits32, load_bits64, Bits};
use super::super::BLOCK;
use super::Coefficients;
use crate::math::dtype::{encode, FloatDtype};
use crate::math::MathError;

/// Writes the combination `c` of `inputs` (selection order) and `base` into `out`; all are
/// the same element range of one tensor.
pub fn combine_chunk(
    dtype: FloatDtype,
    c: &Coefficients,
    inputs: &[&[u8]],
    base: Option<&[u8]>,
    out: &mut [u8],
) -> Result<(), MathError> {
    if c.inputs.len() != inputs.len() {
        return Err(MathError::LengthMismatch {
            what: "geometric coefficients (one per selected checkpoint)",
            expected: inputs.len(),
            actual: c.inputs.len(),
        });
    }
    let base = match base {
        Some(b) => b,
        None if !c.deltas && c.base == 0.0 => out_sized_zeros(),
        None => return Err(MathError::MissingBase),
    };
    let numel = out.len() / dtype.size();
    if inputs.iter().any(|x| x.len() != out.len()) || (!base.is_empty() && base.len() != out.len())
    {
        return Err(MathError::LengthMismatch {
            what: "geometric merge chunk bytes (every input, base and output alike)",
            expected: out.len(),
            actual: inputs.iter().map(|x| x.len()).max().unwrap_or(0),
        });
    }
    if dtype == FloatDtype::F64 {
        run::<u64>(dtype, c, inputs, base, numel, out, load_bits64);
    } else {
        let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
        run::<u32>(dtype, c, inputs, base, numel, out, load);
    }
    Ok(())
}

/// No base bytes: the combination does not use Θ0.
fn out_sized_zeros() -> &'static [u8] {
    &[]
}

fn run<B: Bits>(
    dtype: FloatDtype,
    c: &Coefficients,
    inputs: &[&[u8]],
    base: &[u8],
    numel: usize,
    out: &mut [u8],
    load: impl Fn(&[u8], &mut [B]),
) {
    let size = dtype.size();
    let mut x = [B::default(); BLOCK];
    let mut b = [B::default(); BLOCK];
    let mut merged = [0.0f64; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        merged[..n].fill(0.0);
        if !base.is_empty() {
            load(&base[bytes.clone()], &mut b[..n]);
        }
        for (input, &ci) in inputs.iter().zip(&c.inputs) {
            load(&input[bytes.clone()], &mut x[..n]);
            if c.deltas {
                for e in 0..n {
                    merged[e] += ci * x[e].delta(b[e]).0;
                }
            } else {
                for e in 0..n {
                    merged[e] += ci * x[e].value();
                }
            }
        }
        if !base.is_empty() {
            for e in 0..n {
                merged[e] += c.base * b[e].value();
            }
        }
        encode(dtype, &merged[..n], &mut out[bytes]);
    }
}
