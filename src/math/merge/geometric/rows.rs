//! `model_stock` with `filter_wise` (mergekit 0.1.5's per-row Model Stock): the rows are the
//! runs of the last dimension (a 1-D tensor, or a scalar, is one row, as mergekit's
//! `unsqueeze(0)`), and each row r gets its own t_r from the cosines of the K deltas' pieces
//! in that row, by `model_stock`'s formula; the output is t_r Σ w_i x_i + (1 − t_r) Θ0.
//!
//! The first pass sums each row's K(K + 1)/2 products of deltas in f64 ([`RowGram`], a row's
//! products in flat order; the parts of a row split across chunks are added in chunk order),
//! not exactly as the per-tensor Gram is: a tensor has as many sums as rows times that, too
//! many for the exact accumulators. The sums are deterministic for a tensor's stored chunks;
//! they round like any f64 dot product (relative error about 1e-16 times the row's length).

use super::super::bits::{load_bits32, load_bits64, Bits};
use super::super::BLOCK;
use super::model_stock_t;
use crate::math::dtype::{encode, FloatDtype};
use crate::math::MathError;

/// What a chunk of a filter-wise `model_stock` needs: every row's t, the row length, and
/// the flat index of the piece's first element.
#[derive(Clone, Copy, Debug)]
pub struct RowChunk<'a> {
    pub t: &'a [f64],
    pub row_len: u64,
    pub first: u64,
}

/// Elements per row of a tensor of `shape` for `filter_wise` (at least 1).
pub fn row_len(shape: &[u64]) -> u64 {
    match shape {
        [] | [_] => shape.iter().product::<u64>().max(1),
        [.., last] => (*last).max(1),
    }
}

/// The per-row sums of products of K deltas over a contiguous run of a tensor's elements, fed
/// in flat order from the run's first element.
#[derive(Clone, Debug)]
pub struct RowGram {
    k: usize,
    row_len: u64,
    first_row: u64,
    /// The flat index of the next element fed.
    next: u64,
    /// Per row from `first_row`, K(K + 1)/2 sums (pairs a ≤ b in order).
    sums: Vec<f64>,
}

impl RowGram {
    /// For `k` deltas, rows of `row_len` elements, the run starting at flat index `first`.
    pub fn new(k: usize, row_len: u64, first: u64) -> RowGram {
        RowGram {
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

    /// The next piece: the same elements of every input and of the base.
    pub fn feed(
        &mut self,
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: &[u8],
    ) -> Result<(), MathError> {
        if inputs.len() != self.k
            || inputs.iter().any(|x| x.len() != base.len())
            || !base.len().is_multiple_of(dtype.size())
        {
            return Err(MathError::LengthMismatch {
                what: "row Gram piece (one per input, as long as the base's, whole elements)",
                expected: self.k,
                actual: inputs.len(),
            });
        }
        let numel = (base.len() / dtype.size()) as u64;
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
        base: &[u8],
        load: impl Fn(&[u8], &mut [B]),
    ) {
        let size = dtype.size();
        let numel = base.len() / size;
        let p = self.pairs();
        let (mut raw, mut bs) = ([B::default(); BLOCK], [B::default(); BLOCK]);
        let mut ds = vec![[0.0f64; BLOCK]; self.k];
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            let bytes = start * size..(start + n) * size;
            load(&base[bytes.clone()], &mut bs[..n]);
            for (x, d) in inputs.iter().zip(ds.iter_mut()) {
                load(&x[bytes.clone()], &mut raw[..n]);
                for ((d, x), b) in d[..n].iter_mut().zip(&raw[..n]).zip(&bs[..n]) {
                    *d = x.delta(*b).0;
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

/// Each row's t from its sums (`total`, K(K + 1)/2 per row, as [`RowGram::add_to`] leaves
/// them).
pub fn model_stock_rows(total: &[f64], k: usize) -> Result<Vec<f64>, MathError> {
    let p = k * (k + 1) / 2;
    if k < 2 || !total.len().is_multiple_of(p) {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: format!("{k} checkpoints for model_stock"),
            expected: "model_stock takes at least 2 entries",
        });
    }
    if let Some(index) = total.iter().position(|g| !g.is_finite()) {
        return Err(MathError::NonFinite {
            what: "the rows' norms and dot products (values too large for f64)",
            index,
        });
    }
    // The index of pair (a, b), a ≤ b, in a row's sums.
    let at = |a: usize, b: usize| a * k - a * (a + 1) / 2 + b;
    Ok(total
        .chunks_exact(p)
        .map(|row| model_stock_t(&|i, j| row[at(i.min(j), i.max(j))], k))
        .collect())
}

/// The output of one piece: t_r Σ w_i x_i + (1 − t_r) Θ0 per element, r its row (the piece
/// starting at flat index `first`), in f64, rounded once.
pub fn combine_rows(
    dtype: FloatDtype,
    (t, row_len, first): (&[f64], u64, u64),
    weights: &[f64],
    inputs: &[&[u8]],
    base: &[u8],
    out: &mut [u8],
) -> Result<(), MathError> {
    let size = dtype.size();
    let numel = (out.len() / size) as u64;
    let row_len = row_len.max(1);
    if weights.len() != inputs.len()
        || inputs.iter().any(|x| x.len() != out.len())
        || base.len() != out.len()
        || (first + numel).div_ceil(row_len) > t.len() as u64
    {
        return Err(MathError::LengthMismatch {
            what: "filter-wise model_stock piece (inputs, base and output alike, inside the rows)",
            expected: out.len(),
            actual: base.len(),
        });
    }
    if dtype == FloatDtype::F64 {
        rows_out::<u64>(
            dtype,
            (t, row_len, first),
            weights,
            inputs,
            base,
            out,
            load_bits64,
        );
    } else {
        let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
        rows_out::<u32>(dtype, (t, row_len, first), weights, inputs, base, out, load);
    }
    Ok(())
}

fn rows_out<B: Bits>(
    dtype: FloatDtype,
    (t, row_len, first): (&[f64], u64, u64),
    weights: &[f64],
    inputs: &[&[u8]],
    base: &[u8],
    out: &mut [u8],
    load: impl Fn(&[u8], &mut [B]),
) {
    let size = dtype.size();
    let numel = out.len() / size;
    let (mut x, mut b) = ([B::default(); BLOCK], [B::default(); BLOCK]);
    let mut avg = [0.0f64; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        avg[..n].fill(0.0);
        for (input, &w) in inputs.iter().zip(weights) {
            load(&input[bytes.clone()], &mut x[..n]);
            for (a, x) in avg[..n].iter_mut().zip(&x[..n]) {
                *a += w * x.value();
            }
        }
        load(&base[bytes.clone()], &mut b[..n]);
        for (e, (a, b)) in avg[..n].iter_mut().zip(&b[..n]).enumerate() {
            let tr = t[((first + (start + e) as u64) / row_len) as usize];
            *a = tr * *a + (1.0 - tr) * b.value();
        }
        encode(dtype, &avg[..n], &mut out[bytes]);
    }
}

/// The server's procedure on one tensor in memory (for tests): the row pass in pieces of
/// `chunk_elems`, each piece's sums added in order, the rows' t, the output pass.
pub fn merge_rows(
    dtype: FloatDtype,
    shape: &[u64],
    inputs: &[&[u8]],
    weights: &[f64],
    base: &[u8],
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let (k, size) = (inputs.len(), dtype.size());
    let numel = (base.len() / size) as u64;
    let len = row_len(shape);
    let step = chunk_elems.max(1) * size;
    let mut total = vec![0.0; numel.div_ceil(len) as usize * k * (k + 1) / 2];
    for s in (0..base.len()).step_by(step) {
        let end = (s + step).min(base.len());
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[s..end]).collect();
        let mut g = RowGram::new(k, len, (s / size) as u64);
        g.feed(dtype, &ins, &base[s..end])?;
        g.add_to(&mut total);
    }
    let t = model_stock_rows(&total, k)?;
    let mut out = vec![0u8; base.len()];
    for s in (0..base.len()).step_by(step) {
        let end = (s + step).min(base.len());
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[s..end]).collect();
        let rows = (&t[..], len, (s / size) as u64);
        combine_rows(dtype, rows, weights, &ins, &base[s..end], &mut out[s..end])?;
    }
    Ok(out)
}
