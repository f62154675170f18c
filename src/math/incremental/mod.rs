//! The incremental ridge leverage engine for one codebook's own parameters (center false): it
//! keeps P = (Z^T Z + mu0 I)^{-1} and per-row quadratic forms, so an insert or a delete costs
//! O(n d + d^2) (a rank-1 update of P and one pass over Z) instead of a recompute's
//! O(n d^2 + d^3), and every score it returns agrees with [`super::leverage::exact_scores`].
//!
//! What is kept, the update formulas, why the `rows` top-k stays exact while its shift moves,
//! and the checks against drift: docs/leverage.md.

mod dots;

#[cfg(test)]
mod tests;

pub use dots::{dot_rows, dot_rows2};

use nalgebra::{Cholesky, DMatrix, DVector};

use super::leverage::{Gram, LeverageParams, Normalization};
use super::rng::Rng;
use super::MathError;

/// Knobs of the engine; the defaults are what the server uses, tests turn them to force paths.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tuning {
    /// Recompute P from the Gram after this many updates (0: after d updates, at least 16).
    pub refresh_every: usize,
    /// `rows`: rebuild at the current shift once |n lambda - mu0| / mu0 exceeds this.
    pub max_shift_drift: f64,
    /// A spot-checked row differing from its exact value by more than this (relative) rebuilds.
    pub spot_tolerance: f64,
    /// Rows rescored exactly at each refresh.
    pub spot_checks: usize,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            refresh_every: 0,
            max_shift_drift: 0.05,
            spot_tolerance: 1e-9,
            spot_checks: 4,
        }
    }
}

/// Counters, for tests and benchmarks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EngineStats {
    pub rebuilds: usize,
    pub refreshes: usize,
    pub updates: usize,
    /// Candidates rescored exactly by the last `rows` top-k query.
    pub last_candidates: usize,
}

/// A delete whose row carries this much of its own direction (1 - t below it) rebuilds. A
/// downdate amplifies the rounding already in P and m by 1 / (1 - t), and the property tests
/// (which delete the top row half the time) only hold 1e-9 after hundreds of operations with
/// the amplification capped at 100, so this is far stricter than the 1e-6 that would only
/// guard against dividing by almost nothing. Such deletes are rare at scale: t is about
/// d / n for a typical row.
const NEAR_SINGULAR: f64 = 1e-2;
/// Relative guard added to the `rows` bounds for the rounding in the kept m1, m2 (spot checks
/// hold them to 1e-9, so 1e-8 is a safe margin that costs almost no extra candidates).
const BOUND_GUARD: f64 = 1e-8;
/// Refinement stops when the proven bound |r|^2 / mu on the error of the reported value is
/// below this times the value.
const REFINE_TOLERANCE: f64 = 1e-12;
const REFINE_MAX_STEPS: usize = 40;
/// Rows per block when Z is turned into f64 columns for a matrix product.
const BLOCK_ROWS: usize = 256;

/// The kept state for one set of parameters (center false).
#[derive(Clone, Debug)]
pub struct Incremental {
    d: usize,
    params: LeverageParams,
    tuning: Tuning,
    gram: Gram,
    /// The frozen shift and the row count it was set at.
    mu0: f64,
    /// P = (C + mu0 I)^{-1}, full symmetric.
    p: DMatrix<f64>,
    m1: Vec<f64>,
    /// Empty for `top_k`.
    m2: Vec<f64>,
    since_refresh: usize,
    spot: Rng,
    stats: EngineStats,
}

fn protocol(msg: &'static str) -> MathError {
    MathError::Protocol(msg)
}

impl Incremental {
    /// Builds the state for the n rows of `z` (row-major n x d) from scratch.
    pub fn new(
        z: &[f32],
        n: usize,
        d: usize,
        params: &LeverageParams,
        tuning: Tuning,
    ) -> Result<Self, MathError> {
        if params.center {
            return Err(protocol(
                "the incremental engine does not keep centred scores; use exact_scores",
            ));
        }
        params.validate()?;
        let mut e = Incremental {
            d,
            params: *params,
            tuning,
            gram: Gram::new(d),
            mu0: 0.0,
            p: DMatrix::zeros(0, 0),
            m1: Vec::new(),
            m2: Vec::new(),
            since_refresh: 0,
            spot: Rng::stream(0x5eed_1e7e, d as u64),
            stats: EngineStats::default(),
        };
        e.rebuild(z, n)?;
        Ok(e)
    }

    pub fn params(&self) -> &LeverageParams {
        &self.params
    }

    pub fn stats(&self) -> EngineStats {
        self.stats
    }

    /// Rows currently held.
    pub fn len(&self) -> usize {
        self.m1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m1.is_empty()
    }

    /// The kept Gram of the rows (for scoring with other parameters).
    pub fn gram(&self) -> &Gram {
        &self.gram
    }

    /// Heap bytes held (P, the Gram, the per-row vectors); Z itself belongs to the caller.
    pub fn heap_bytes(&self) -> usize {
        let d = self.d;
        8 * (2 * d * d + d) + 8 * (self.m1.capacity() + self.m2.capacity())
    }

    fn is_rows(&self) -> bool {
        self.params.normalization == Normalization::Rows
    }

    fn refresh_every(&self) -> usize {
        match self.tuning.refresh_every {
            0 => self.d.max(16),
            k => k,
        }
    }

    fn shift_for(&self, n: usize) -> f64 {
        // With no rows a `rows` shift would be 0; any positive value is as good (nothing to score).
        self.params.c(n.max(1)) * self.params.lambda
    }

    fn check_rows(&self, z: &[f32], n: usize) -> Result<(), MathError> {
        if z.len() != n * self.d {
            return Err(MathError::LengthMismatch {
                what: "fingerprint block (n rows of d values, row-major)",
                expected: n * self.d,
                actual: z.len(),
            });
        }
        Ok(())
    }

    /// Everything from Z at mu0 = the current shift: Gram, P, m1, m2. O(n d^2 + d^3).
    pub fn rebuild(&mut self, z: &[f32], n: usize) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        self.gram = Gram::from_rows(z, n, self.d)?;
        self.reshift(z, n)
    }

    /// Moves mu0 to the current shift with the kept Gram (whose drift is a rounding of running
    /// sums, ~1e-16 per update): P, m1, m2 from it. O(d^3 + n d^2), a third cheaper than
    /// [`Self::rebuild`].
    fn reshift(&mut self, z: &[f32], n: usize) -> Result<(), MathError> {
        self.mu0 = self.shift_for(n);
        self.p = self.fresh_inverse()?;
        self.m1 = vec![0.0; n];
        self.m2 = if self.is_rows() {
            vec![0.0; n]
        } else {
            Vec::new()
        };
        let d = self.d;
        let mut start = 0;
        while start < n {
            let b = BLOCK_ROWS.min(n - start);
            let x = columns(&z[start * d..(start + b) * d], b, d);
            let y = &self.p * &x;
            for j in 0..b {
                self.m1[start + j] = x.column(j).dot(&y.column(j));
                if self.is_rows() {
                    self.m2[start + j] = y.column(j).norm_squared();
                }
            }
            start += b;
        }
        self.since_refresh = 0;
        self.stats.rebuilds += 1;
        Ok(())
    }

    fn fresh_inverse(&self) -> Result<DMatrix<f64>, MathError> {
        Ok(self.shifted_cholesky(self.mu0)?.inverse())
    }

    /// The Cholesky factor of Z^T Z + mu I.
    fn shifted_cholesky(&self, mu: f64) -> Result<Cholesky<f64, nalgebra::Dyn>, MathError> {
        let mut a = self.gram.sum_zzt().clone();
        for i in 0..self.d {
            a[(i, i)] += mu;
        }
        Cholesky::new(a).ok_or(MathError::NotPositiveDefinite {
            lambda: self.params.lambda,
        })
    }

    /// Recomputes P from the Gram and spot-checks a few kept rows against it.
    fn refresh(&mut self, z: &[f32], n: usize) -> Result<(), MathError> {
        self.p = self.fresh_inverse()?;
        self.since_refresh = 0;
        self.stats.refreshes += 1;
        for _ in 0..self.tuning.spot_checks.min(n) {
            let i = self.spot.below(n as u64) as usize;
            let y = vector(&z[i * self.d..(i + 1) * self.d]);
            let py = &self.p * &y;
            let m1 = y.dot(&py);
            let mut drift = rel(self.m1[i], m1);
            if self.is_rows() {
                drift = drift.max(rel(self.m2[i], py.norm_squared()));
            }
            if drift > self.tuning.spot_tolerance {
                return self.rebuild(z, n);
            }
        }
        Ok(())
    }

    /// After any update: scheduled refresh, and for `rows` a rebuild once the shift drifted.
    fn maintain(&mut self, z: &[f32], n: usize) -> Result<(), MathError> {
        self.stats.updates += 1;
        self.since_refresh += 1;
        if self.is_rows() {
            let eps = (self.shift_for(n) - self.mu0).abs() / self.mu0;
            if eps > self.tuning.max_shift_drift {
                return self.reshift(z, n);
            }
        }
        if self.since_refresh >= self.refresh_every() {
            self.refresh(z, n)?;
        }
        Ok(())
    }

    /// The last row of `z` (n rows in all) was just appended: take it in.
    pub fn insert(&mut self, z: &[f32], n: usize) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        if n != self.m1.len() + 1 {
            return Err(protocol(
                "Incremental::insert: z must hold the kept rows plus one",
            ));
        }
        let d = self.d;
        let row = &z[(n - 1) * d..];
        self.gram.add(row)?;
        let y = vector(row);
        let u = &self.p * &y;
        let t = y.dot(&u);
        let g = 1.0 / (1.0 + t);
        let uu = u.norm_squared();
        self.rank1(&z[..(n - 1) * d], &u, g, uu);
        self.m1.push(t * g);
        if self.is_rows() {
            self.m2.push(uu * g * g);
        }
        self.maintain(z, n)
    }

    /// Row `i` of the previous block was removed; `z` (n rows) is the block without it and `row`
    /// the removed fingerprint.
    pub fn remove(&mut self, z: &[f32], n: usize, i: usize, row: &[f32]) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        if n + 1 != self.m1.len() || i > n || row.len() != self.d {
            return Err(protocol(
                "Incremental::remove: z must hold the kept rows minus row i",
            ));
        }
        self.gram.remove(row)?;
        self.m1.remove(i);
        if self.is_rows() {
            self.m2.remove(i);
        }
        let y = vector(row);
        let u = &self.p * &y;
        let t = y.dot(&u);
        if 1.0 - t < NEAR_SINGULAR {
            return self.rebuild(z, n);
        }
        let g = -1.0 / (1.0 - t);
        let uu = u.norm_squared();
        self.rank1(z, &u, g, uu);
        self.maintain(z, n)
    }

    /// P -= g u u^T and the matching m1/m2 updates over the rows of `z`.
    fn rank1(&mut self, z: &[f32], u: &DVector<f64>, g: f64, uu: f64) {
        let n = z.len() / self.d;
        let mut a = vec![0.0; n];
        if self.is_rows() {
            let v = &self.p * u;
            let mut b = vec![0.0; n];
            dot_rows2(z, self.d, u.as_slice(), v.as_slice(), &mut a, &mut b);
            for i in 0..n {
                let ai = a[i];
                self.m1[i] -= g * ai * ai;
                self.m2[i] += g * ai * (g * uu * ai - 2.0 * b[i]);
            }
        } else {
            dot_rows(z, self.d, u.as_slice(), &mut a);
            for (m, ai) in self.m1.iter_mut().zip(&a) {
                *m -= g * ai * ai;
            }
        }
        self.p.ger(-g, u, u, 1.0);
    }

    /// c for the current row count.
    fn c(&self) -> f64 {
        self.params.c(self.m1.len())
    }

    /// Every score, in row order. `rows` with a drifted shift rebuilds first (O(n d^2 + d^3):
    /// the inspection path), after which the kept values are exact.
    pub fn scores(&mut self, z: &[f32], n: usize) -> Result<Vec<f64>, MathError> {
        self.check_rows(z, n)?;
        if self.is_rows() && self.shift_for(n) != self.mu0 {
            self.reshift(z, n)?;
        }
        let c = self.c();
        Ok(self.m1.iter().map(|m| c * m).collect())
    }

    /// The k best rows in selection order (highest score first; equal scores: later row first,
    /// which is larger seq because rows are kept in seq order), with their exact scores.
    pub fn top(&mut self, z: &[f32], n: usize, k: usize) -> Result<Vec<(usize, f64)>, MathError> {
        self.check_rows(z, n)?;
        if n != self.m1.len() {
            return Err(protocol(
                "Incremental::top: z must hold exactly the kept rows",
            ));
        }
        let c = self.c();
        let mu = self.shift_for(n);
        if !self.is_rows() || mu == self.mu0 {
            let all: Vec<usize> = (0..n).collect();
            let best = best_k(&all, &self.m1, k);
            return Ok(best.into_iter().map(|i| (i, c * self.m1[i])).collect());
        }
        let delta = mu - self.mu0;
        let eps = delta.abs() / self.mu0;
        let width = eps * delta.abs() / (1.0 - eps);
        let bounds = |i: usize| {
            let base = self.m1[i] - delta * self.m2[i];
            let guard = BOUND_GUARD * (self.m1[i] + delta.abs() * self.m2[i]);
            (base - guard, base + width * self.m2[i] + guard)
        };
        let lower: Vec<f64> = (0..n).map(|i| bounds(i).0).collect();
        let all: Vec<usize> = (0..n).collect();
        let cut = best_k(&all, &lower, k)
            .last()
            .map(|&i| lower[i])
            .unwrap_or(f64::NEG_INFINITY);
        let candidates: Vec<usize> = (0..n).filter(|&i| bounds(i).1 >= cut).collect();
        self.stats.last_candidates = candidates.len();
        let exact = self.refine(z, &candidates, mu, delta)?;
        let mut f = vec![f64::NEG_INFINITY; n];
        for (&i, &v) in candidates.iter().zip(&exact) {
            f[i] = v;
        }
        let best = best_k(&candidates, &f, k);
        Ok(best.into_iter().map(|i| (i, c * f[i])).collect())
    }

    /// Exact f_i = z_i^T (C + mu I)^{-1} z_i for the given rows, by preconditioned iterative
    /// refinement (docs/leverage.md, "The rows top-k").
    fn refine(
        &self,
        z: &[f32],
        rows: &[usize],
        mu: f64,
        delta: f64,
    ) -> Result<Vec<f64>, MathError> {
        let d = self.d;
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(BLOCK_ROWS) {
            let m = chunk.len();
            let y = DMatrix::from_fn(d, m, |r, j| z[chunk[j] * d + r] as f64);
            let precondition = |r: &DMatrix<f64>| {
                let pr = thin_product(&self.p, r);
                let ppr = thin_product(&self.p, &pr);
                pr - ppr * delta
            };
            let mut x = precondition(&y);
            let c = self.gram.sum_zzt();
            let mut converged = false;
            let mut f = vec![0.0; m];
            for _ in 0..REFINE_MAX_STEPS {
                let mx = thin_product(c, &x) + &x * mu;
                let r = &y - mx;
                converged = true;
                for (j, fj) in f.iter_mut().enumerate() {
                    let xr = x.column(j).dot(&r.column(j));
                    *fj = y.column(j).dot(&x.column(j)) + xr;
                    // The error of f is e^T M e = r^T M^-1 r <= |r|^2 / mu, since M >= mu I.
                    if r.column(j).norm_squared() / mu > REFINE_TOLERANCE * fj.abs() {
                        converged = false;
                    }
                }
                if converged {
                    break;
                }
                x += precondition(&r);
            }
            if !converged {
                // Only reachable with a badly drifted P; a direct solve is slow but exact.
                let x = self.shifted_cholesky(mu)?.solve(&y);
                for (j, fj) in f.iter_mut().enumerate() {
                    *fj = y.column(j).dot(&x.column(j));
                }
            }
            out.extend(f);
        }
        Ok(out)
    }
}

/// a * b for a d x d matrix and a thin d x m block: one pass over `a` for all m columns.
/// (nalgebra's general product packs all of `a` on every call, several times slower here.)
fn thin_product(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (d, m) = (a.nrows(), b.ncols());
    let mut out = DMatrix::<f64>::zeros(d, m);
    for (j, col) in a.column_iter().enumerate() {
        let col = col.as_slice();
        for c in 0..m {
            let w = b[(j, c)];
            let o = &mut out.as_mut_slice()[c * d..(c + 1) * d];
            for (oi, ai) in o.iter_mut().zip(col) {
                *oi += ai * w;
            }
        }
    }
    out
}

fn rel(kept: f64, exact: f64) -> f64 {
    (kept - exact).abs() / exact.abs().max(f64::MIN_POSITIVE)
}

fn vector(row: &[f32]) -> DVector<f64> {
    DVector::from_iterator(row.len(), row.iter().map(|&x| x as f64))
}

/// The b rows of a row-major block as the columns of a d x b f64 matrix.
fn columns(block: &[f32], b: usize, d: usize) -> DMatrix<f64> {
    DMatrix::from_iterator(d, b, block.iter().map(|&x| x as f64))
}

/// The k best of `among` by `key` (highest first, equal: larger index first), in that order.
/// O(len) selection plus O(k log k) sort; the comparator is the one of `select::top_leverage`.
pub fn best_k(among: &[usize], key: &[f64], k: usize) -> Vec<usize> {
    let order = |a: &usize, b: &usize| key[*b].total_cmp(&key[*a]).then_with(|| b.cmp(a));
    let mut idx = among.to_vec();
    if k < idx.len() {
        idx.select_nth_unstable_by(k, order);
        idx.truncate(k);
    }
    idx.sort_unstable_by(order);
    idx
}
