//! The per-row geometric merges of mergekit 0.1.5: the rows are the runs of the last
//! dimension (a 1-D tensor, or a scalar, is one row, as mergekit's `unsqueeze(0)` and
//! `dim=-1`), and each row r gets its own coefficients from its own Gram matrix:
//!
//! - `model_stock` with `filter_wise`: t_r from the cosines of the K deltas' parts in row r,
//!   by `model_stock`'s formula; the output is t_r Σ w_i x_i + (1 − t_r) Θ0.
//! - `nuslerp` with `nuslerp_flatten: false`: `nuslerp`'s slerp of the two entries' (or
//!   deltas') parts in row r, at the tensor's t = w_2 / (w_1 + w_2).
//!
//! The first pass sums each row's K(K + 1)/2 products in f64 ([`RowGram`], a row's
//! products in flat order; the parts of a row split across chunks are added in chunk order),
//! not exactly as the per-tensor Gram is: a tensor has as many sums as rows times that, too
//! many for the exact accumulators. The sums are deterministic for a tensor's stored chunks;
//! they round like any f64 dot product (relative error about 1e-16 times the row's length).

use super::super::bits::{load_bits32, load_bits64, Bits};
use super::super::BLOCK;
use super::{model_stock_t, nuslerp_coefficients, Space};
use crate::math::dtype::{encode, FloatDtype};
use crate::math::MathError;

/// What a chunk of a per-row merge needs: every row's coefficients ([`RowCoefficients`]),
/// the row length, and the flat index of the piece's first element.
#[derive(Clone, Copy, Debug)]
pub struct RowChunk<'a> {
    pub coefficients: &'a RowCoefficients,
    pub row_len: u64,
    pub first: u64,
}

/// Per row, b_r Θ0 + Σ c_ri y_i: `per_row` holds [b_r, c_r1, .., c_rK] for each row, and
/// y_i = δ_i with `deltas`, else x_i.
#[derive(Clone, Debug, PartialEq)]
pub struct RowCoefficients {
    pub per_row: Vec<f64>,
    pub deltas: bool,
}

/// Elements per row of a tensor of `shape` for `filter_wise` (at least 1).
pub fn row_len(shape: &[u64]) -> u64 {
    match shape {
        [] | [_] => shape.iter().product::<u64>().max(1),
        [.., last] => (*last).max(1),
    }
}

/// The per-row sums of products of K vectors (the inputs, or their deltas) over a contiguous run of a tensor's elements, fed
/// in flat order from the run's first element.
#[derive(Clone, Debug)]
pub struct RowGram {
    deltas: bool,
    k: usize,
    row_len: u64,
    first_row: u64,
    /// The flat index of the next element fed.
    next: u64,
    /// Per row from `first_row`, K(K + 1)/2 sums (pairs a ≤ b in order).
    sums: Vec<f64>,
}

impl RowGram {
    /// For `k` vectors in `space` (the inputs, or their deltas), rows of `row_len` elements,
    /// the run starting at flat index `first`.
    pub fn new(space: Space, k: usize, row_len: u64, first: u64) -> RowGram {
        RowGram {
            deltas: space == Space::Deltas,
            k,
            row_len: row_len.max(1),
            first_row: first / row_len.max(1),
            next: first,
            sums: Vec::new(),
        }
    }

    fn pairs(&self) -> usize {
        self.k * (self.k + 1) / 2
    }

    /// The next piece: the same elements of every input and of the base (on deltas).
    pub fn feed(
        &mut self,
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: Option<&[u8]>,
    ) -> Result<(), MathError> {
        let len = inputs.first().map_or(0, |x| x.len());
        let base = match (self.deltas, base) {
            (true, None) => return Err(MathError::MissingBase),
            (true, Some(b)) => Some(b),
            (false, _) => None,
        };
        if inputs.len() != self.k
            || inputs.iter().chain(base.iter()).any(|x| x.len() != len)
            || !len.is_multiple_of(dtype.size())
        {
            return Err(MathError::LengthMismatch {
                what: "row Gram piece (one per input, as long as the base's, whole elements)",
                expected: self.k,
                actual: inputs.len(),
            });
        }
        let numel = (len / dtype.size()) as u64;
        let last_row = (self.next + numel).div_ceil(self.row_len);
        let rows = (last_row - self.first_row) as usize;
        let p = self.pairs();
        if self.sums.len() < rows * p {
            self.sums.resize(rows * p, 0.0);
        }
        if dtype == FloatDtype::F64 {
            self.feed_bits::<u64>(dtype, inputs, base, load_bits64);
        } else {
            let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
            self.feed_bits::<u32>(dtype, inputs, base, load);
        }
        self.next += numel;
        Ok(())
    }

    fn feed_bits<B: Bits>(
        &mut self,
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: Option<&[u8]>,
        load: impl Fn(&[u8], &mut [B]),
    ) {
        let size = dtype.size();
        let numel = inputs.first().map_or(0, |x| x.len()) / size;
        let p = self.pairs();
        let (mut raw, mut bs) = ([B::default(); BLOCK], [B::default(); BLOCK]);
        let mut ds = vec![[0.0f64; BLOCK]; self.k];
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            let bytes = start * size..(start + n) * size;
            if let Some(b) = base {
                load(&b[bytes.clone()], &mut bs[..n]);
            }
            for (x, d) in inputs.iter().zip(ds.iter_mut()) {
                load(&x[bytes.clone()], &mut raw[..n]);
                for ((d, x), b) in d[..n].iter_mut().zip(&raw[..n]).zip(&bs[..n]) {
                    *d = if self.deltas {
                        x.delta(*b).0
                    } else {
                        x.value()
                    };
                }
            }
            let first = self.next + start as u64;
            let mut s = 0;
            for a in 0..self.k {
                for b in a..self.k {
                    for (e, (da, db)) in ds[a][..n].iter().zip(&ds[b][..n]).enumerate() {
                        let row = ((first + e as u64) / self.row_len - self.first_row) as usize;
                        self.sums[row * p + s] += da * db;
                    }
                    s += 1;
                }
            }
        }
    }

    /// Adds these sums into a tensor's (`total`: K(K + 1)/2 per row of the whole tensor).
    pub fn add_to(&self, total: &mut [f64]) {
        let at = self.first_row as usize * self.pairs();
        for (t, s) in total[at..].iter_mut().zip(&self.sums) {
            *t += s;
        }
    }
}

/// The Gram matrix accessor of each row of `total` (K(K + 1)/2 sums per row, as
/// [`RowGram::add_to`] leaves them), after checking them.
fn rows_of(total: &[f64], k: usize) -> Result<Vec<impl Fn(usize, usize) -> f64 + '_>, MathError> {
    let p = k * (k + 1) / 2;
    if p == 0 || !total.len().is_multiple_of(p) {
        return Err(MathError::LengthMismatch {
            what: "row sums (K(K + 1)/2 per row)",
            expected: p,
            actual: total.len(),
        });
    }
    if let Some(index) = total.iter().position(|g| !g.is_finite()) {
        return Err(MathError::NonFinite {
            what: "the rows' norms and dot products (values too large for f64)",
            index,
        });
    }
    // The index of pair (a, b), a ≤ b, in a row's sums.
    let at = move |a: usize, b: usize| a * k - a * (a + 1) / 2 + b;
    Ok(total
        .chunks_exact(p)
        .map(|row| move |i: usize, j: usize| row[at(i.min(j), i.max(j))])
        .collect())
}

/// Filter-wise `model_stock`'s coefficients per row, from the deltas' row sums: [1 − t_r,
/// t_r w_1, .., t_r w_K].
pub fn model_stock_rows(total: &[f64], weights: &[f64]) -> Result<RowCoefficients, MathError> {
    let k = weights.len();
    if k < 2 {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: format!("{k} checkpoints for model_stock"),
            expected: "model_stock takes at least 2 entries",
        });
    }
    let rows = rows_of(total, k)?;
    let mut per_row = Vec::with_capacity(rows.len() * (k + 1));
    for g in &rows {
        let t = model_stock_t(g, k);
        per_row.push(1.0 - t);
        per_row.extend(weights.iter().map(|w| t * w));
    }
    Ok(RowCoefficients {
        per_row,
        deltas: false,
    })
}

/// Per-row `nuslerp`'s coefficients, from the two vectors' row sums (on deltas: plus Θ0).
pub fn nuslerp_rows(
    total: &[f64],
    weights: &[f64],
    deltas: bool,
) -> Result<RowCoefficients, MathError> {
    if weights.len() != 2 {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: format!("{} checkpoints for nuslerp", weights.len()),
            expected: "nuslerp takes 2 entries",
        });
    }
    let sum = weights[0] + weights[1];
    let t = if sum.abs() < 1e-6 {
        0.5
    } else {
        weights[1] / sum
    };
    let rows = rows_of(total, 2)?;
    let mut per_row = Vec::with_capacity(rows.len() * 3);
    for g in &rows {
        let (a, b) = nuslerp_coefficients(t, [g(0, 0), g(1, 1), g(0, 1)]);
        per_row.extend([if deltas { 1.0 } else { 0.0 }, a, b]);
    }
    Ok(RowCoefficients { per_row, deltas })
}

/// The output of one piece (starting at flat index `r.first`): per element, its row's
/// combination, in f64, rounded once.
pub fn combine_rows(
    dtype: FloatDtype,
    r: RowChunk,
    inputs: &[&[u8]],
    base: Option<&[u8]>,
    out: &mut [u8],
) -> Result<(), MathError> {
    let size = dtype.size();
    let numel = (out.len() / size) as u64;
    let (row_len, m) = (r.row_len.max(1), inputs.len() + 1);
    let c = r.coefficients;
    let base = match base {
        Some(b) => b,
        None if !c.deltas && c.per_row.iter().step_by(m).all(|b| *b == 0.0) => &[],
        None => return Err(MathError::MissingBase),
    };
    if inputs.iter().any(|x| x.len() != out.len())
        || (!base.is_empty() && base.len() != out.len())
        || (r.first + numel).div_ceil(row_len) * m as u64 > c.per_row.len() as u64
    {
        return Err(MathError::LengthMismatch {
            what: "per-row merge piece (inputs, base and output alike, inside the rows)",
            expected: out.len(),
            actual: inputs.iter().map(|x| x.len()).max().unwrap_or(0),
        });
    }
    if dtype == FloatDtype::F64 {
        rows_out::<u64>(dtype, r, inputs, base, out, load_bits64);
    } else {
        let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
        rows_out::<u32>(dtype, r, inputs, base, out, load);
    }
    Ok(())
}

fn rows_out<B: Bits>(
    dtype: FloatDtype,
    r: RowChunk,
    inputs: &[&[u8]],
    base: &[u8],
    out: &mut [u8],
    load: impl Fn(&[u8], &mut [B]),
) {
    let size = dtype.size();
    let numel = out.len() / size;
    let (row_len, m) = (r.row_len.max(1), inputs.len() + 1);
    let (coef, deltas) = (&r.coefficients.per_row, r.coefficients.deltas);
    let (mut x, mut b) = ([B::default(); BLOCK], [B::default(); BLOCK]);
    let mut merged = [0.0f64; BLOCK];
    let mut row = [0usize; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        for (e, row) in row[..n].iter_mut().enumerate() {
            *row = ((r.first + (start + e) as u64) / row_len) as usize * m;
        }
        merged[..n].fill(0.0);
        if !base.is_empty() {
            load(&base[bytes.clone()], &mut b[..n]);
            for ((v, b), row) in merged[..n].iter_mut().zip(&b[..n]).zip(&row[..n]) {
                *v += coef[*row] * b.value();
            }
        }
        for (i, input) in inputs.iter().enumerate() {
            load(&input[bytes.clone()], &mut x[..n]);
            for (e, (v, row)) in merged[..n].iter_mut().zip(&row[..n]).enumerate() {
                let y = if deltas {
                    x[e].delta(b[e]).0
                } else {
                    x[e].value()
                };
                *v += coef[row + 1 + i] * y;
            }
        }
        encode(dtype, &merged[..n], &mut out[bytes]);
    }
}

/// The server's procedure on one tensor in memory (for tests): the row pass in pieces of
/// `chunk_elems`, each piece's sums added in order, the rows' coefficients, the output pass.
pub fn merge_rows(
    dtype: FloatDtype,
    g: &super::Geometric,
    shape: &[u64],
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let (k, size) = (inputs.len(), dtype.size());
    let len_bytes = inputs.first().map_or(0, |x| x.len());
    let numel = (len_bytes / size) as u64;
    let len = row_len(shape);
    let step = chunk_elems.max(1) * size;
    let mut total = vec![0.0; numel.div_ceil(len) as usize * k * (k + 1) / 2];
    for s in (0..len_bytes).step_by(step) {
        let end = (s + step).min(len_bytes);
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[s..end]).collect();
        let mut rg = RowGram::new(g.space(), k, len, (s / size) as u64);
        rg.feed(dtype, &ins, base.map(|b| &b[s..end]))?;
        rg.add_to(&mut total);
    }
    let c = g.row_coefficients(&total, weights)?;
    let mut out = vec![0u8; len_bytes];
    for s in (0..len_bytes).step_by(step) {
        let end = (s + step).min(len_bytes);
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[s..end]).collect();
        let r = RowChunk {
            coefficients: &c,
            row_len: len,
            first: (s / size) as u64,
        };
        combine_rows(dtype, r, &ins, base.map(|b| &b[s..end]), &mut out[s..end])?;
    }
    Ok(out)
}
