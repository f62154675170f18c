//! The per-row geometric merges of mergekit 0.1.5: a tensor is cut into vectors ([`Lines`]),
//! and each vector r gets its own coefficients from its own Gram matrix. The vectors are the
//! rows, the runs of the last dimension (a 1-D tensor, or a scalar, is one row, as mergekit's
//! `unsqueeze(0)` and `dim=-1`), or, for `nuslerp_row_wise`, the columns: the fibres along
//! dim 0 (mergekit transposes dims 0 and −1 and works along the last), so element f of a
//! tensor with s elements per index of dim 0 is in column f mod s (a 1-D tensor, or a scalar,
//! is one column, dims 0 and −1 being the same):
//!
//! - `model_stock` with `filter_wise`: t_r from the cosines of the K deltas' parts in row r,
//!   by `model_stock`'s formula; the output is t_r Σ w_i x_i + (1 − t_r) Θ0.
//! - `nuslerp` with `nuslerp_flatten: false`: `nuslerp`'s slerp of the two entries' (or
//!   deltas') parts in row r, at the tensor's t = w_2 / (w_1 + w_2); with `nuslerp_row_wise`
//!   the same per column.
//!
//! The first pass sums each vector's K(K + 1)/2 products in f64 ([`RowGram`], a vector's
//! products in flat order; the parts of a vector split across chunks are added in chunk
//! order), not exactly as the per-tensor Gram is: a tensor has as many sums as vectors times
//! that, too many for the exact accumulators. The sums are deterministic for a tensor's stored
//! chunks; they round like any f64 dot product (relative error about 1e-16 times the vector's
//! length).
//!
//! Each sum takes its products one at a time in flat order, and each output element its terms
//! in the order b_r Θ0 (when there is a base), c_r1 y_1, .., c_rK y_K, from 0: for rows the
//! kernels keep four sums in registers over a row's run of a block and take one set of
//! coefficients per run; for columns they add each product into its column's sum and count
//! the columns on instead of dividing (a single column, a 1-D tensor, is summed as a row).
//! The bytes are those of the one-add-per-element definition (`tests/row_order.rs` holds them
//! to it to the bit): the kernels did not change a merge.

use super::super::bits::{load_bits32, load_bits64, Bits};
use super::super::BLOCK;
use super::{model_stock_t, nuslerp_coefficients, Space};
use crate::math::dtype::{encode, FloatDtype};
use crate::math::MathError;
use std::ops::Range;

/// What a chunk of a per-row merge needs: every vector's coefficients
/// ([`RowCoefficients`]), where the vectors lie, and the flat index of the piece's first
/// element.
#[derive(Clone, Copy, Debug)]
pub struct RowChunk<'a> {
    pub coefficients: &'a RowCoefficients,
    pub lines: Lines,
    pub first: u64,
}

/// Per vector (row or column, [`Lines`]), b_r Θ0 + Σ c_ri y_i: `per_row` holds [b_r, c_r1,
/// .., c_rK] for each vector, and y_i = δ_i with `deltas`, else x_i.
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

/// Elements per index of dim 0 of a tensor of `shape`: its column count for
/// `nuslerp_row_wise` (at least 1; a 1-D tensor, or a scalar, is one column).
pub fn column_stride(shape: &[u64]) -> u64 {
    match shape {
        [] | [_] => 1,
        [_, rest @ ..] => rest.iter().product::<u64>().max(1),
    }
}

/// Where a per-row merge's vectors lie in a tensor's flat (row-major) elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lines {
    /// The runs of `len` consecutive elements: row f / len holds element f.
    Rows(u64),
    /// The fibres along dim 0, one per index of the other dims: column f mod `stride` holds
    /// element f.
    Columns(u64),
}

impl Lines {
    /// The vectors of a tensor of `numel` elements.
    pub fn count(self, numel: u64) -> u64 {
        match self {
            Lines::Rows(len) => numel.div_ceil(len.max(1)),
            Lines::Columns(_) if numel == 0 => 0,
            Lines::Columns(stride) => stride.max(1),
        }
    }

    /// The vector that holds flat element `f`.
    pub fn index(self, f: u64) -> u64 {
        match self {
            Lines::Rows(len) => f / len.max(1),
            Lines::Columns(stride) => f % stride.max(1),
        }
    }

    /// One more than the highest vector that elements `first..first + n` touch.
    fn end(self, first: u64, n: u64) -> u64 {
        match self {
            _ if n == 0 => 0,
            Lines::Rows(len) => (first + n).div_ceil(len.max(1)),
            Lines::Columns(stride) => {
                let (s, c) = (stride.max(1), first % stride.max(1));
                if c + n > s {
                    s
                } else {
                    c + n
                }
            }
        }
    }
}

/// The per-vector sums of products of K vectors (the inputs, or their deltas) over a
/// contiguous run of a tensor's elements, fed in flat order from the run's first element.
/// The sums are kept per slot: rows from the run's first row on; columns from the run's
/// first column on, wrapping, at most one slot per column.
#[derive(Clone, Debug)]
pub struct RowGram {
    deltas: bool,
    k: usize,
    lines: Lines,
    /// The flat index of the run's first element.
    first: u64,
    /// The flat index of the next element fed.
    next: u64,
    /// Per slot, K(K + 1)/2 sums (pairs a ≤ b in order).
    sums: Vec<f64>,
}

impl RowGram {
    /// For `k` vectors in `space` (the inputs, or their deltas), cut into `lines`, the run
    /// starting at flat index `first`.
    pub fn new(space: Space, k: usize, lines: Lines, first: u64) -> RowGram {
        let lines = match lines {
            Lines::Rows(len) => Lines::Rows(len.max(1)),
            Lines::Columns(stride) => Lines::Columns(stride.max(1)),
        };
        RowGram {
            deltas: space == Space::Deltas,
            k,
            lines,
            first,
            next: first,
            sums: Vec::new(),
        }
    }

    /// The slot of flat element `f` (at or after the run's first).
    fn slot(&self, f: u64) -> usize {
        match self.lines {
            Lines::Rows(len) => (f / len - self.first / len) as usize,
            Lines::Columns(stride) => ((f - self.first) % stride) as usize,
        }
    }

    /// The slots the run's elements up to flat index `end` (exclusive) take.
    fn slots(&self, end: u64) -> usize {
        match self.lines {
            Lines::Rows(len) => (end.div_ceil(len) - self.first / len) as usize,
            Lines::Columns(stride) => (end - self.first).min(stride) as usize,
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
        let slots = self.slots(self.next + numel);
        let p = self.pairs();
        if self.sums.len() < slots * p {
            self.sums.resize(slots * p, 0.0);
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
        let mut slot = [0usize; BLOCK];
        let pairs: Vec<(usize, usize)> = (0..self.k)
            .flat_map(|a| (a..self.k).map(move |b| (a, b)))
            .collect();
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
            match self.lines {
                // One column: every element's products go to the one sum, as in a row.
                Lines::Columns(1) => run_sums(&ds, &pairs, 0..n, &mut self.sums[..p]),
                Lines::Rows(len) => {
                    for run in row_runs(first, n, len) {
                        let at = self.slot(first + run.start as u64) * p;
                        run_sums(&ds, &pairs, run, &mut self.sums[at..at + p]);
                    }
                }
                Lines::Columns(stride) => {
                    // Consecutive elements are in different slots (the stride is over 1):
                    // one add per product, into its slot's sums.
                    count_columns(&mut slot[..n], self.slot(first), stride, p);
                    for (s, &(a, b)) in pairs.iter().enumerate() {
                        for ((da, db), at) in ds[a][..n].iter().zip(&ds[b][..n]).zip(&slot[..n]) {
                            self.sums[at + s] += da * db;
                        }
                    }
                }
            }
        }
    }

    /// Adds these sums into a tensor's (`total`: K(K + 1)/2 per vector of the whole tensor,
    /// in vector order).
    pub fn add_to(&self, total: &mut [f64]) {
        let p = self.pairs();
        let at = self.lines.index(self.first) as usize * p;
        match self.lines {
            Lines::Rows(_) => {
                for (t, s) in total[at..].iter_mut().zip(&self.sums) {
                    *t += s;
                }
            }
            Lines::Columns(_) => {
                // Slot i is column (first column + i) mod stride: the slots from the first
                // column to the last, then those that wrapped to column 0.
                let (tail, head) = self.sums.split_at(self.sums.len().min(total.len() - at));
                for (t, s) in total[at..].iter_mut().zip(tail) {
                    *t += s;
                }
                for (t, s) in total.iter_mut().zip(head) {
                    *t += s;
                }
            }
        }
    }
}

/// The runs of a block of `n` elements, from flat index `first`, that lie in one row of
/// `len`: ranges of the block's positions.
fn row_runs(first: u64, n: usize, len: u64) -> impl Iterator<Item = Range<usize>> {
    debug_assert!(len > 0);
    let mut e = 0;
    std::iter::from_fn(move || {
        let left = (len - (first + e as u64) % len).min((n - e) as u64) as usize;
        let run = e..e + left;
        e += left;
        (!run.is_empty()).then_some(run)
    })
}

/// `scale` times the column (or slot) of each position of a block whose first is in
/// `column`, of `stride`: counted on, wrapping, without a division per element.
fn count_columns(out: &mut [usize], column: usize, stride: u64, scale: usize) {
    debug_assert!(stride > 0 && (column as u64) < stride);
    let mut c = column;
    for o in out {
        *o = c * scale;
        c += 1;
        if c as u64 == stride {
            c = 0;
        }
    }
}

/// Adds each pair's products over the block positions `run` (one row's) to its sum in `sums`
/// (one per pair, in `pairs`' order). Each sum takes its products one by one in element order,
/// as one add per element into memory would, to the bit; but four sums at a time in registers,
/// so that the adds of one sum do not wait for each other's store.
fn run_sums(ds: &[[f64; BLOCK]], pairs: &[(usize, usize)], run: Range<usize>, sums: &mut [f64]) {
    let mut at = 0;
    for group in pairs.chunks(4) {
        let sums = &mut sums[at..at + group.len()];
        match group {
            [p0, p1, p2, p3] => sum_group(ds, [*p0, *p1, *p2, *p3], run.clone(), sums),
            [p0, p1, p2] => sum_group(ds, [*p0, *p1, *p2], run.clone(), sums),
            [p0, p1] => sum_group(ds, [*p0, *p1], run.clone(), sums),
            [p0] => sum_group(ds, [*p0], run.clone(), sums),
            _ => unreachable!("chunks of 1 to 4"),
        }
        at += group.len();
    }
}

#[inline(always)]
fn sum_group<const G: usize>(
    ds: &[[f64; BLOCK]],
    pairs: [(usize, usize); G],
    run: Range<usize>,
    sums: &mut [f64],
) {
    let cols = pairs.map(|(a, b)| (&ds[a][run.clone()], &ds[b][run.clone()]));
    let mut acc: [f64; G] = std::array::from_fn(|j| sums[j]);
    for e in 0..run.len() {
        for (acc, (a, b)) in acc.iter_mut().zip(&cols) {
            *acc += a[e] * b[e];
        }
    }
    sums.copy_from_slice(&acc);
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
    let m = inputs.len() + 1;
    let c = r.coefficients;
    let base = match base {
        Some(b) => b,
        None if !c.deltas && c.per_row.iter().step_by(m).all(|b| *b == 0.0) => &[],
        None => return Err(MathError::MissingBase),
    };
    if inputs.iter().any(|x| x.len() != out.len())
        || (!base.is_empty() && base.len() != out.len())
        || r.lines.end(r.first, numel) * m as u64 > c.per_row.len() as u64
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
    let m = inputs.len() + 1;
    let (coef, deltas) = (&r.coefficients.per_row, r.coefficients.deltas);
    let (mut x, mut b) = ([B::default(); BLOCK], [B::default(); BLOCK]);
    let mut merged = [0.0f64; BLOCK];
    let mut ys = [0.0f64; BLOCK];
    let mut row = [0usize; BLOCK];
    let mut runs = Vec::new();
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        let first = r.first + start as u64;
        // Each element's coefficients: for rows, one set per run of the block; for columns,
        // one per element.
        runs.clear();
        match r.lines {
            Lines::Rows(len) => runs.extend(row_runs(first, n, len.max(1)).map(|run| {
                let at = r.lines.index(first + run.start as u64) as usize * m;
                (run, at)
            })),
            Lines::Columns(stride) => {
                let column = r.lines.index(first) as usize;
                count_columns(&mut row[..n], column, stride.max(1), m);
            }
        }
        let spans = match r.lines {
            Lines::Rows(_) => Spans::Runs(&runs),
            Lines::Columns(_) => Spans::PerElement(&row[..n]),
        };
        merged[..n].fill(0.0);
        if !base.is_empty() {
            load(&base[bytes.clone()], &mut b[..n]);
            for (y, b) in ys[..n].iter_mut().zip(&b[..n]) {
                *y = b.value();
            }
            add_scaled(&mut merged[..n], &ys[..n], spans, coef, 0);
        }
        for (i, input) in inputs.iter().enumerate() {
            load(&input[bytes.clone()], &mut x[..n]);
            for ((y, x), b) in ys[..n].iter_mut().zip(&x[..n]).zip(&b[..n]) {
                *y = if deltas { x.delta(*b).0 } else { x.value() };
            }
            add_scaled(&mut merged[..n], &ys[..n], spans, coef, 1 + i);
        }
        encode(dtype, &merged[..n], &mut out[bytes]);
    }
}

/// Where a block's elements find their vector's coefficients in `per_row`.
#[derive(Clone, Copy)]
enum Spans<'a> {
    /// Rows: per run of the block's positions in one row, where its coefficients start.
    Runs(&'a [(Range<usize>, usize)]),
    /// Columns: per element.
    PerElement(&'a [usize]),
}

/// merged[e] += c · y[e], with c the coefficient `which` of element e's vector.
fn add_scaled(merged: &mut [f64], ys: &[f64], spans: Spans, coef: &[f64], which: usize) {
    match spans {
        Spans::Runs(runs) => {
            for (run, at) in runs {
                let c = coef[at + which];
                for (v, y) in merged[run.clone()].iter_mut().zip(&ys[run.clone()]) {
                    *v += c * y;
                }
            }
        }
        Spans::PerElement(rows) => {
            for ((v, y), row) in merged.iter_mut().zip(ys).zip(rows) {
                *v += coef[row + which] * y;
            }
        }
    }
}

/// The server's procedure on one tensor in memory (for tests): the row pass in pieces of
/// `chunk_elems`, each piece's sums added in order, the vectors' coefficients, the output
/// pass.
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
    let lines = g.lines(shape);
    let step = chunk_elems.max(1) * size;
    let mut total = vec![0.0; lines.count(numel) as usize * k * (k + 1) / 2];
    for s in (0..len_bytes).step_by(step) {
        let end = (s + step).min(len_bytes);
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[s..end]).collect();
        let mut rg = RowGram::new(g.space(), k, lines, (s / size) as u64);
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
            lines,
            first: (s / size) as u64,
        };
        combine_rows(dtype, r, &ins, base.map(|b| &b[s..end]), &mut out[s..end])?;
    }
    Ok(out)
}
