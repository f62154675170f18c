//! The geometric merges of mergekit 0.1.5 (`slerp`, `nuslerp`, `multislerp`, `karcher`,
//! `model_stock`), as two passes over a tensor: the first sums its vectors' Gram matrix
//! exactly ([`Gram`]: norms and dot products), the second writes a fixed linear combination
//! of the inputs whose coefficients ([`Coefficients`]) the method computes from that matrix.
//!
//! Every one of these methods outputs, per tensor, a combination b·Θ0 + Σ c_i y_i of the
//! vectors it started from (y_i = x_i, or δ_i = x_i − Θ0 on deltas), with scalars that depend
//! only on norms and dot products of those vectors; so does every iterate of `karcher`, whose
//! mean stays in their span. The iterations therefore run on the K×K Gram matrix, not on the
//! data: `karcher` reads its inputs twice whatever `max_iter` is, and gives what mergekit's
//! iterations over the tensors give, up to rounding. Per method (mergekit's definitions,
//! epsilons and fallbacks; w_i the selection's weights, which sum to 1):
//!
//! - `slerp` (Θ0 and one entry x, `t`): norms below 1e-8 count as 1; d = clamp(Θ0·x /
//!   (‖Θ0‖‖x‖), −1, 1); |d| > 0.9995 is colinear: (1 − t)Θ0 + t x; else with θ = acos d,
//!   (sin((1 − t)θ) Θ0 + sin(tθ) x) / sin θ.
//! - `nuslerp` (two entries, or their deltas with `on_base`): t = w_2 / (w_1 + w_2) (0.5 when
//!   that sum is below 1e-6); norms clamped to at least 1e-7; c = clamp(cosine, −1, 1);
//!   1 − c² ≤ 1e-16 is colinear: (1 − t)y_1 + t y_2; else slerp's formula on y_1, y_2 (plus
//!   Θ0 on deltas).
//! - `multislerp` (K entries, or their deltas): u_i = y_i / (‖y_i‖ + 1e-8); m = Σ w_i u_i;
//!   ‖m‖ < 1e-8 falls back to Σ w_i y_i (mergekit's fallback for two; it raises for more);
//!   else the tangent τ = Σ w_i (u_i − (u_i·m̂) m̂) at m̂ = m/‖m‖, n = ‖τ‖ + 1e-8, and the
//!   result (Σ w_i ‖y_i‖)(cos n · m̂ + sin n / n · τ) (plus Θ0 on deltas). One entry: x_1.
//! - `karcher` (K entries, `max_iter`, `tol`): the weighted Karcher mean of the unit vectors
//!   (inputs with ‖x_i‖ ≤ tol left out, their weights renormalised; none left: zeros), started
//!   at their normalised weighted mean (the first unit vector when that is below tol), each
//!   step the exponential map of Σ α_i θ_i / sin θ_i (u_i − (u_i·μ) μ) (terms with θ_i < tol
//!   skipped), stopping when its norm is below tol; scaled by Σ w_i ‖x_i‖. mergekit weighs
//!   the inputs equally: with uniform weights the two agree.
//! - `model_stock` with `filter_wise`, `nuslerp` with `nuslerp_flatten: false`: the same per
//!   row of the last dimension; `nuslerp` with `nuslerp_flatten: false` and
//!   `nuslerp_row_wise`: per column, the vectors along dim 0 ([`rows`]).
//! - `model_stock` (Θ0 and K ≥ 2 entries): cos = the mean over pairs i < j of clamp(δ_i·δ_j
//!   / max(‖δ_i‖‖δ_j‖, 1e-6), −1, 1); t = K cos / (1 + (K − 1) cos), or 0 where
//!   |1 + (K − 1) cos| < 1e-6; the result t Σ w_i x_i + (1 − t) Θ0 (mergekit's plain mean is
//!   the uniform weights).
//!
//! Precision: the Gram sums are exact ([`ExactSum`]) over the products of the values in
//! f64 (exact for F32, F16 and BF16 values; rounded once per product for F64), with δ taken
//! in the working precision as for the task-vector family; the coefficients are f64; the
//! output pass sums in f64 and rounds once. mergekit works in f32 for these dtypes, so the
//! two agree to about f32 rounding, except where a quantity sits at a threshold (slerp's
//! 0.9995, a norm at an epsilon) and the two may take different branches.

mod combine;
mod exact;
mod rows;

#[cfg(test)]
mod tests;

pub use combine::combine_chunk;
pub use exact::ExactSum;
use exact::Range32;
pub use rows::{
    column_stride, combine_rows, merge_rows, model_stock_rows, nuslerp_rows, row_len, Lines,
    RowChunk, RowCoefficients, RowGram,
};

use super::bits::{load_bits32, load_bits64, Bits};
use super::BLOCK;
use crate::math::dtype::FloatDtype;
use crate::math::MathError;

/// A geometric merge and its parameters (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Geometric {
    Slerp {
        t: f64,
    },
    Nuslerp {
        on_base: bool,
    },
    /// `normalize`: the weights were normalised to sum 1 (mergekit's `normalize_weights`);
    /// the coefficients take the weights as they are either way.
    Multislerp {
        on_base: bool,
        normalize: bool,
    },
    Karcher {
        max_iter: u32,
        tol: f64,
    },
    ModelStock,
    /// `model_stock` with `filter_wise`: a t per row ([`rows`]).
    ModelStockRows,
    /// `nuslerp` with `nuslerp_flatten: false`: a slerp per row ([`rows`]).
    NuslerpRows {
        on_base: bool,
    },
    /// `nuslerp` with `nuslerp_flatten: false` and `nuslerp_row_wise`: a slerp per column,
    /// along dim 0 ([`rows`]).
    NuslerpColumns {
        on_base: bool,
    },
}

/// Which vectors a method's Gram matrix is taken of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Space {
    /// x_1..x_K.
    Inputs,
    /// Θ0, then x_1..x_K (`slerp`).
    BaseAndInputs,
    /// δ_i = x_i − Θ0 in the working precision.
    Deltas,
}

impl Geometric {
    pub fn space(&self) -> Space {
        match *self {
            Geometric::Slerp { .. } => Space::BaseAndInputs,
            Geometric::ModelStock | Geometric::ModelStockRows => Space::Deltas,
            Geometric::Nuslerp { on_base }
            | Geometric::NuslerpRows { on_base }
            | Geometric::NuslerpColumns { on_base }
            | Geometric::Multislerp { on_base, .. }
                if on_base =>
            {
                Space::Deltas
            }
            _ => Space::Inputs,
        }
    }

    pub fn needs_base(&self) -> bool {
        self.space() != Space::Inputs
    }

    /// Whether the method has coefficients per vector: per row of the last dimension, or per
    /// column along dim 0 ([`rows`]).
    pub fn per_row(&self) -> bool {
        matches!(
            self,
            Geometric::ModelStockRows
                | Geometric::NuslerpRows { .. }
                | Geometric::NuslerpColumns { .. }
        )
    }

    /// Where a per-row method's vectors lie in a tensor of `shape`.
    pub fn lines(&self, shape: &[u64]) -> Lines {
        match self {
            Geometric::NuslerpColumns { .. } => Lines::Columns(column_stride(shape)),
            _ => Lines::Rows(row_len(shape)),
        }
    }

    /// The per-row methods' coefficients from the rows' sums ([`RowGram::add_to`]).
    pub fn row_coefficients(
        &self,
        total: &[f64],
        weights: &[f64],
    ) -> Result<RowCoefficients, MathError> {
        match *self {
            Geometric::ModelStockRows => model_stock_rows(total, weights),
            Geometric::NuslerpRows { on_base } | Geometric::NuslerpColumns { on_base } => {
                nuslerp_rows(total, weights, on_base)
            }
            _ => Err(MathError::Protocol(
                "row coefficients are for the per-row methods",
            )),
        }
    }

    /// The output's coefficients from the Gram matrix of the method's vectors (`gram`, m×m,
    /// row-major, m = K or K + 1 with the base first) and the selection's weights.
    pub fn coefficients(&self, gram: &[f64], weights: &[f64]) -> Result<Coefficients, MathError> {
        let k = weights.len();
        let m = k + (self.space() == Space::BaseAndInputs) as usize;
        if gram.len() != m * m {
            return Err(MathError::LengthMismatch {
                what: "Gram matrix entries (m × m)",
                expected: m * m,
                actual: gram.len(),
            });
        }
        if let Some(index) = gram.iter().position(|g| !g.is_finite()) {
            return Err(MathError::NonFinite {
                what: "the tensor's norms and dot products (values too large for f64)",
                index,
            });
        }
        let g = |i: usize, j: usize| gram[i * m + j];
        let deltas = self.space() == Space::Deltas;
        Ok(match *self {
            Geometric::Slerp { t } => {
                check_inputs("slerp", k, 1, Some(1))?;
                let (a, b) = slerp_coefficients(t, [g(0, 0), g(1, 1), g(0, 1)]);
                Coefficients::raw(a, vec![b])
            }
            Geometric::Nuslerp { .. } => {
                check_inputs("nuslerp", k, 2, Some(2))?;
                let total = weights[0] + weights[1];
                let t = if total.abs() < 1e-6 {
                    0.5
                } else {
                    weights[1] / total
                };
                let (a, b) = nuslerp_coefficients(t, [g(0, 0), g(1, 1), g(0, 1)]);
                Coefficients::on(deltas, vec![a, b])
            }
            Geometric::Multislerp { .. } if k == 1 => Coefficients::raw(0.0, vec![1.0]),
            Geometric::Multislerp { .. } => {
                Coefficients::on(deltas, multislerp_coefficients(&g, weights))
            }
            Geometric::Karcher { max_iter, tol } => {
                check_karcher(max_iter, tol)?;
                Coefficients::raw(0.0, karcher_coefficients(&g, weights, max_iter, tol))
            }
            Geometric::ModelStockRows
            | Geometric::NuslerpRows { .. }
            | Geometric::NuslerpColumns { .. } => {
                return Err(MathError::Protocol(
                    "the per-row methods have coefficients per row (row_coefficients)",
                ))
            }
            Geometric::ModelStock => {
                check_inputs("model_stock", k, 2, None)?;
                let t = model_stock_t(&g, k);
                Coefficients::raw(1.0 - t, weights.iter().map(|w| t * w).collect())
            }
        })
    }
}

fn check_inputs(
    method: &'static str,
    k: usize,
    min: usize,
    max: Option<usize>,
) -> Result<(), MathError> {
    if k < min || max.is_some_and(|m| k > m) {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: format!("{k} checkpoints for {method}"),
            expected: "slerp takes 1 entry (and the base), nuslerp 2, model_stock at least 2",
        });
    }
    Ok(())
}

pub fn check_karcher(max_iter: u32, tol: f64) -> Result<(), MathError> {
    if max_iter == 0 || max_iter > MAX_KARCHER_ITER {
        return Err(MathError::InvalidParameter {
            name: "max_iter",
            value: max_iter.to_string(),
            expected: "max_iter must be in 1..=10000 (default 10)",
        });
    }
    if !(tol.is_finite() && tol > 0.0) {
        return Err(MathError::InvalidParameter {
            name: "tol",
            value: tol.to_string(),
            expected: "tol must be a finite number > 0 (default 1e-5)",
        });
    }
    Ok(())
}

/// The most Karcher iterations a request may ask for (each costs O(K²) scalar work).
pub const MAX_KARCHER_ITER: u32 = 10_000;

/// The output of a geometric merge as a combination: `base` · Θ0 + Σ `inputs[i]` · y_i, with
/// y_i = x_i, or (`deltas`) y_i = δ_i and the base's coefficient 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Coefficients {
    pub base: f64,
    pub inputs: Vec<f64>,
    pub deltas: bool,
}

impl Coefficients {
    fn raw(base: f64, inputs: Vec<f64>) -> Self {
        Coefficients {
            base,
            inputs,
            deltas: false,
        }
    }

    fn on(deltas: bool, inputs: Vec<f64>) -> Self {
        Coefficients {
            base: if deltas { 1.0 } else { 0.0 },
            inputs,
            deltas,
        }
    }
}

/// mergekit's `slerp` on [‖a‖², ‖b‖², a·b]: the coefficients of a and b.
fn slerp_coefficients(t: f64, [aa, bb, ab]: [f64; 3]) -> (f64, f64) {
    let clamp_norm = |n: f64| if n > 1e-8 { n } else { 1.0 };
    let dot = (ab / (clamp_norm(aa.sqrt()) * clamp_norm(bb.sqrt()))).clamp(-1.0, 1.0);
    if dot.abs() > 0.9995 {
        return (1.0 - t, t);
    }
    let theta = dot.acos();
    let s = theta.sin();
    (((1.0 - t) * theta).sin() / s, (t * theta).sin() / s)
}

/// mergekit's `nuslerp` on [‖a‖², ‖b‖², a·b].
fn nuslerp_coefficients(t: f64, [aa, bb, ab]: [f64; 3]) -> (f64, f64) {
    let cos = (ab / (aa.sqrt().max(1e-7) * bb.sqrt().max(1e-7))).clamp(-1.0, 1.0);
    if 1.0 - cos * cos <= 1e-16 {
        return (1.0 - t, t);
    }
    let theta = cos.acos();
    let s = theta.sin();
    (((1.0 - t) * theta).sin() / s, (t * theta).sin() / s)
}

/// pᵀ G q for coefficient vectors over the method's vectors.
fn dot(g: &impl Fn(usize, usize) -> f64, p: &[f64], q: &[f64]) -> f64 {
    let mut s = 0.0;
    for (i, &pi) in p.iter().enumerate() {
        for (j, &qj) in q.iter().enumerate() {
            s += pi * qj * g(i, j);
        }
    }
    s
}

fn multislerp_coefficients(g: &impl Fn(usize, usize) -> f64, w: &[f64]) -> Vec<f64> {
    const EPS: f64 = 1e-8;
    let k = w.len();
    let norms: Vec<f64> = (0..k).map(|i| g(i, i).max(0.0).sqrt()).collect();
    let unit: Vec<f64> = norms.iter().map(|n| 1.0 / (n + EPS)).collect();
    let mean: Vec<f64> = (0..k).map(|j| w[j] * unit[j]).collect();
    let mean_norm = dot(g, &mean, &mean).max(0.0).sqrt();
    if mean_norm < EPS {
        return w.to_vec();
    }
    let mhat: Vec<f64> = mean.iter().map(|m| m / mean_norm).collect();
    // u_i · m̂, and the weighted sum of the tangents u_i − (u_i · m̂) m̂.
    let mut along = 0.0;
    for i in 0..k {
        let mut e = vec![0.0; k];
        e[i] = unit[i];
        along += w[i] * dot(g, &e, &mhat);
    }
    let tangent: Vec<f64> = (0..k).map(|j| w[j] * unit[j] - along * mhat[j]).collect();
    let n = dot(g, &tangent, &tangent).max(0.0).sqrt() + EPS;
    let avg_norm: f64 = norms.iter().zip(w).map(|(n, w)| n * w).sum();
    (0..k)
        .map(|j| avg_norm * (n.cos() * mhat[j] + n.sin() / n * tangent[j]))
        .collect()
}

fn karcher_coefficients(
    g: &impl Fn(usize, usize) -> f64,
    w: &[f64],
    max_iter: u32,
    tol: f64,
) -> Vec<f64> {
    let k = w.len();
    if k == 1 {
        return vec![1.0];
    }
    let norms: Vec<f64> = (0..k).map(|i| g(i, i).max(0.0).sqrt()).collect();
    let valid: Vec<usize> = (0..k).filter(|&i| norms[i] > tol).collect();
    let Some(&first) = valid.first() else {
        return vec![0.0; k];
    };
    let alpha_sum: f64 = valid.iter().map(|&i| w[i]).sum();
    let alpha = |i: usize| w[i] / alpha_sum;
    let unit = |i: usize| {
        let mut e = vec![0.0; k];
        e[i] = 1.0 / norms[i];
        e
    };
    let mut mean = vec![0.0; k];
    for &i in &valid {
        mean[i] = alpha(i) / norms[i];
    }
    let mean_norm = dot(g, &mean, &mean).max(0.0).sqrt();
    if mean_norm < tol {
        mean = unit(first);
    } else {
        mean.iter_mut().for_each(|m| *m /= mean_norm);
    }
    for _ in 0..max_iter {
        let mut tangent = vec![0.0; k];
        for &i in &valid {
            let u = unit(i);
            let d = dot(g, &mean, &u).clamp(-1.0, 1.0);
            let theta = d.acos();
            if theta < tol {
                continue;
            }
            let f = alpha(i) * theta / theta.sin();
            for j in 0..k {
                tangent[j] += f * (u[j] - d * mean[j]);
            }
        }
        let tn = dot(g, &tangent, &tangent).max(0.0).sqrt();
        if tn < tol {
            break;
        }
        for j in 0..k {
            mean[j] = tn.cos() * mean[j] + tn.sin() * tangent[j] / tn;
        }
        let un = dot(g, &mean, &mean).max(0.0).sqrt();
        if un > tol {
            mean.iter_mut().for_each(|m| *m /= un);
        }
    }
    let scale: f64 = norms.iter().zip(w).map(|(n, w)| n * w).sum();
    mean.iter().map(|m| scale * m).collect()
}

/// model_stock's interpolation factor t from the Gram matrix of the K deltas.
fn model_stock_t(g: &impl Fn(usize, usize) -> f64, k: usize) -> f64 {
    let (mut sum, mut pairs) = (0.0, 0usize);
    for i in 0..k {
        for j in i + 1..k {
            let norms = g(i, i).max(0.0).sqrt() * g(j, j).max(0.0).sqrt();
            sum += (g(i, j) / norms.max(1e-6)).clamp(-1.0, 1.0);
            pairs += 1;
        }
    }
    let cos = sum / pairs as f64;
    let den = 1.0 + (k as f64 - 1.0) * cos;
    if den.abs() < 1e-6 {
        0.0
    } else {
        k as f64 * cos / den
    }
}

/// The exact Gram matrix of a tensor's vectors (the upper triangle of m×m sums), fed piece by
/// piece in any order.
#[derive(Clone, Debug, PartialEq)]
pub struct Gram {
    space: Space,
    m: usize,
    sums: Vec<ExactSum>,
}

impl Gram {
    /// For `k` inputs in `space`.
    pub fn new(space: Space, k: usize) -> Gram {
        let m = k + (space == Space::BaseAndInputs) as usize;
        Gram {
            space,
            m,
            sums: vec![ExactSum::default(); m * (m + 1) / 2],
        }
    }

    /// Adds a piece: the same element range of every input and of the base (which the spaces
    /// other than [`Space::Inputs`] need).
    pub fn feed(
        &mut self,
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: Option<&[u8]>,
    ) -> Result<(), MathError> {
        let len = inputs.first().map_or(0, |x| x.len());
        let base = match (self.space, base) {
            (Space::Inputs, _) => None,
            (_, Some(b)) => Some(b),
            (_, None) => return Err(MathError::MissingBase),
        };
        if inputs.len() + (self.space == Space::BaseAndInputs) as usize != self.m
            || inputs.iter().chain(base.iter()).any(|x| x.len() != len)
            || !len.is_multiple_of(dtype.size())
        {
            return Err(MathError::LengthMismatch {
                what: "Gram piece (one per input, equal whole-element lengths)",
                expected: self.m,
                actual: inputs.len(),
            });
        }
        if dtype == FloatDtype::F64 {
            self.feed_bits::<u64>(dtype, inputs, base, load_bits64);
        } else {
            let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
            self.feed_bits::<u32>(dtype, inputs, base, load);
        }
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
        let mut raw = [B::default(); BLOCK];
        let mut bs = [B::default(); BLOCK];
        let mut vs = vec![[0.0f64; BLOCK]; self.m];
        // The products of f32 values (every dtype but F64) are exact: whole blocks go to the
        // block sum, whose short last block reads zeros past n.
        let exact_products = dtype != FloatDtype::F64;
        let mut ranges = Vec::with_capacity(self.m);
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            if n < BLOCK {
                for v in &mut vs {
                    v[n..].fill(0.0);
                }
            }
            let bytes = start * size..(start + n) * size;
            if let Some(b) = base {
                load(&b[bytes.clone()], &mut bs[..n]);
            }
            let mut v = 0;
            if self.space == Space::BaseAndInputs {
                for e in 0..n {
                    vs[0][e] = bs[e].value();
                }
                v = 1;
            }
            for x in inputs {
                load(&x[bytes.clone()], &mut raw[..n]);
                let out = &mut vs[v];
                if self.space == Space::Deltas {
                    for e in 0..n {
                        out[e] = raw[e].delta(bs[e]).0;
                    }
                } else {
                    for e in 0..n {
                        out[e] = raw[e].value();
                    }
                }
                v += 1;
            }
            if exact_products {
                ranges.clear();
                ranges.extend(vs.iter().map(Range32::of));
            }
            let mut s = 0;
            for a in 0..self.m {
                for b in a..self.m {
                    let sum = &mut self.sums[s];
                    if exact_products {
                        sum.add_products32(&vs[a], &ranges[a], &vs[b], &ranges[b]);
                    } else {
                        for (p, q) in vs[a][..n].iter().zip(&vs[b][..n]) {
                            sum.add(p * q);
                        }
                    }
                    s += 1;
                }
            }
        }
    }

    pub fn absorb(&mut self, other: &Gram) {
        for (a, b) in self.sums.iter_mut().zip(&other.sums) {
            a.absorb(b);
        }
    }

    /// The m×m matrix, row-major.
    pub fn matrix(&self) -> Vec<f64> {
        let m = self.m;
        let mut out = vec![0.0; m * m];
        let mut s = 0;
        for a in 0..m {
            for b in a..m {
                let v = self.sums[s].value();
                out[a * m + b] = v;
                out[b * m + a] = v;
                s += 1;
            }
        }
        out
    }
}

/// The server's procedure on one tensor in memory: the Gram pass in pieces of `chunk_elems`,
/// the coefficients, the output pass in the same pieces. For tests and benchmarks.
pub fn merge_tensor(
    dtype: FloatDtype,
    geometric: &Geometric,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let len = inputs.first().map_or(0, |x| x.len());
    let step = chunk_elems.max(1) * dtype.size();
    let mut gram = Gram::new(geometric.space(), inputs.len());
    fn piece(x: &[u8], s: usize, step: usize) -> &[u8] {
        &x[s..(s + step).min(x.len())]
    }
    for s in (0..len).step_by(step) {
        let ins: Vec<&[u8]> = inputs.iter().map(|x| piece(x, s, step)).collect();
        gram.feed(dtype, &ins, base.map(|b| piece(b, s, step)))?;
    }
    let c = geometric.coefficients(&gram.matrix(), weights)?;
    let mut out = vec![0u8; len];
    for s in (0..len).step_by(step) {
        let ins: Vec<&[u8]> = inputs.iter().map(|x| piece(x, s, step)).collect();
        let end = (s + step).min(len);
        combine_chunk(
            dtype,
            &c,
            &ins,
            base.map(|b| piece(b, s, step)),
            &mut out[s..end],
        )?;
    }
    Ok(out)
}
