//! Incremental exact ridge leverage scores for one codebook's own parameters (spec §3.2, §9):
//! every insert and delete updates the kept state in O(n d + d^2) instead of the O(n d^2 + d^3)
//! of a recompute, and every score a caller gets agrees with [`super::leverage::exact_scores`].
//!
//! Notation: C = Z^T Z (kept, f64, in a [`Gram`]), A = C / c + lambda I, so A^{-1} = c (C + c
//! lambda I)^{-1} and s_i = c z_i^T (C + c lambda I)^{-1} z_i. The engine keeps, for a frozen shift
//! mu0, P = (C + mu0 I)^{-1} (f64, d x d, symmetric) and per row m1_i = z_i^T P z_i (and, for
//! `rows`, m2_i = |P z_i|^2).
//!
//! An insert (sign +) or delete (sign -) of y is a rank-1 change of C: u = P y, t = y^T u,
//! P' = P - g u u^T with g = 1/(1 + t) (insert) or g = -1/(1 - t) (delete); with a_i = z_i^T u and
//! b_i = z_i^T P u, m1_i' = m1_i - g a_i^2 and m2_i' = m2_i - 2 g a_i b_i + g^2 |u|^2 a_i^2. That is
//! the Sherman–Morrison update of §9 written for C + mu0 I instead of A (same numbers, c folded
//! in). Cost: two or three d x d matrix-vector products and rank-1 update (O(d^2), 8 MiB of P
//! per pass at d = 1024) plus one pass over Z computing one or two dot products per row (O(n d),
//! the memory-bandwidth floor; [`dot_rows`] is that pass, in f64, with AVX2/FMA when the CPU has
//! it).
//!
//! `top_k` normalization: c = K and mu0 = K lambda never move, so s_i = K m1_i exactly, kept
//! current per update; a top-k query is an O(n) partial selection.
//!
//! `rows` normalization (c = n): the shift n lambda moves on every insert, which is not rank-1.
//! Route: the frozen shift of §9 with an exact finish. With mu = n lambda and delta = mu - mu0,
//! f_i = z_i^T (C + mu I)^{-1} z_i = m1_i - delta m2_i + R_i with 0 <= R_i <= eps |delta| m2_i /
//! (1 - eps), eps = |delta| / mu0 (Neumann series in delta P, whose norm is <= eps because C is
//! positive semi-definite). Those intervals, widened by a guard for rounding, give the k-th best
//! lower bound as a cut; only rows whose upper bound reaches it are candidates (a handful when
//! eps is small), and those get an exact score by preconditioned iterative refinement on the true
//! matrix C + mu I: X += (P - delta P^2) R, R = Y - (C + mu I) X, which contracts the error by
//! eps^2 per step; the reported value y^T x + x^T r is second-order accurate. A select is thus one
//! O(n) scan plus O(d^2) per candidate per step. When eps would exceed [`Tuning::max_shift_drift`]
//! the engine rebuilds at mu0 = n lambda: O(d^3 + n d^2), amortised over eps n0 updates, i.e.
//! O(d^2 / eps) per insert whatever n. All scores at once (`GET .../leverage`) rebuild at the
//! current n first, so they are exact m1 values with delta = 0.
//!
//! Drift control: P is recomputed from the kept Gram every ~d updates (O(d^3)) and a few rows,
//! chosen by the pinned generator, are rescored exactly against it; a relative difference above
//! [`Tuning::spot_tolerance`] rebuilds everything from Z. A delete with 1 - t < 1e-2 (the row
//! carries almost all of its direction; §9 says 1e-6, see [`NEAR_SINGULAR`] for the stricter
//! choice) rebuilds instead of downdating.
//!
//! `center: true` is not handled here: its mean moves with every row (not a rank-1 change of C
//! in a fixed frame), and callers take the from-scratch path for it.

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

/// A delete whose row carries this much of its own direction (1 - t below it) rebuilds. §9 asks
/// for 1e-6 at least; a downdate amplifies the rounding already in P and m by 1 / (1 - t), and
/// the property tests (which delete the top row half the time) only hold 1e-9 after hundreds of
/// operations with the amplification capped at 100. Such deletes are rare at scale: t is about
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

    /// Exact f_i = z_i^T (C + mu I)^{-1} z_i for the given rows (see the module docs).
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

/// out[i] = z_i . u for the rows of a row-major f32 block, accumulated in f64: one pass over Z.
pub fn dot_rows(z: &[f32], d: usize, u: &[f64], out: &mut [f64]) {
    assert!(u.len() == d && z.len() == out.len() * d);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU was just checked to support the features the function is compiled for.
        unsafe { dot_rows_avx2(z, d, u, out) };
        return;
    }
    dot_rows_body::<false>(z, d, u, out);
}

/// Two dot products per row in the same pass: out_a[i] = z_i . u, out_b[i] = z_i . v.
pub fn dot_rows2(z: &[f32], d: usize, u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]) {
    assert!(u.len() == d && v.len() == d && z.len() == a.len() * d && a.len() == b.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: as in `dot_rows`.
        unsafe { dot_rows2_avx2(z, d, u, v, a, b) };
        return;
    }
    dot_rows2_body::<false>(z, d, u, v, a, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_rows_avx2(z: &[f32], d: usize, u: &[f64], out: &mut [f64]) {
    dot_rows_body::<true>(z, d, u, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_rows2_avx2(z: &[f32], d: usize, u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]) {
    dot_rows2_body::<true>(z, d, u, v, a, b)
}

const LANES: usize = 16;

#[inline(always)]
fn madd<const FMA: bool>(acc: f64, x: f64, y: f64) -> f64 {
    if FMA {
        x.mul_add(y, acc)
    } else {
        acc + x * y
    }
}

// Sixteen independent f64 accumulators: enough to keep two FMA ports busy and vectorisable by
// the compiler; the sum order is fixed, so results do not depend on the CPU path beyond FMA's
// single rounding.
#[inline(always)]
fn dot_rows_body<const FMA: bool>(z: &[f32], d: usize, u: &[f64], out: &mut [f64]) {
    for (row, o) in z.chunks_exact(d).zip(out.iter_mut()) {
        let mut acc = [0.0f64; LANES];
        let rc = row.chunks_exact(LANES);
        let uc = u.chunks_exact(LANES);
        let (rt, ut) = (rc.remainder(), uc.remainder());
        for (r, w) in rc.zip(uc) {
            for l in 0..LANES {
                acc[l] = madd::<FMA>(acc[l], r[l] as f64, w[l]);
            }
        }
        let mut s = 0.0;
        for (r, w) in rt.iter().zip(ut) {
            s = madd::<FMA>(s, *r as f64, *w);
        }
        *o = acc.iter().sum::<f64>() + s;
    }
}

#[inline(always)]
fn dot_rows2_body<const FMA: bool>(
    z: &[f32],
    d: usize,
    u: &[f64],
    v: &[f64],
    a: &mut [f64],
    b: &mut [f64],
) {
    const H: usize = LANES / 2;
    for ((row, oa), ob) in z.chunks_exact(d).zip(a.iter_mut()).zip(b.iter_mut()) {
        let mut acc_a = [0.0f64; H];
        let mut acc_b = [0.0f64; H];
        // Zipped exact chunks, not indexing: no bounds checks, so the loop vectorises.
        let rc = row.chunks_exact(H);
        let uc = u.chunks_exact(H);
        let vc = v.chunks_exact(H);
        let (rt, ut, vt) = (rc.remainder(), uc.remainder(), vc.remainder());
        for ((r, wu), wv) in rc.zip(uc).zip(vc) {
            for l in 0..H {
                let x = r[l] as f64;
                acc_a[l] = madd::<FMA>(acc_a[l], x, wu[l]);
                acc_b[l] = madd::<FMA>(acc_b[l], x, wv[l]);
            }
        }
        let (mut sa, mut sb) = (0.0, 0.0);
        for ((r, wu), wv) in rt.iter().zip(ut).zip(vt) {
            let x = *r as f64;
            sa = madd::<FMA>(sa, x, *wu);
            sb = madd::<FMA>(sb, x, *wv);
        }
        *oa = acc_a.iter().sum::<f64>() + sa;
        *ob = acc_b.iter().sum::<f64>() + sb;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::leverage::exact_scores;

    fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
        assert!(
            (got - want).abs() <= tol * want.abs(),
            "{what}: got {got}, want {want} (rel {:e})",
            (got - want).abs() / want.abs()
        );
    }

    #[test]
    fn dot_rows_matches_a_plain_f64_sum_on_both_cpu_paths() {
        let mut r = Rng::new(3);
        for d in [1, 7, 16, 37, 64] {
            let n = 5;
            let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
            let u: Vec<f64> = (0..d).map(|_| r.normal()).collect();
            let v: Vec<f64> = (0..d).map(|_| r.normal()).collect();
            let want =
                |w: &[f64], i: usize| -> f64 { (0..d).map(|j| z[i * d + j] as f64 * w[j]).sum() };
            let (mut a, mut a2, mut b2, mut g) =
                (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
            dot_rows(&z, d, &u, &mut a);
            dot_rows2(&z, d, &u, &v, &mut a2, &mut b2);
            dot_rows_body::<false>(&z, d, &u, &mut g);
            for i in 0..n {
                let scale: f64 = (0..d).map(|j| (z[i * d + j] as f64 * u[j]).abs()).sum();
                for got in [a[i], a2[i], g[i]] {
                    assert!((got - want(&u, i)).abs() <= 1e-14 * scale, "d={d}");
                }
                let scale_v: f64 = (0..d).map(|j| (z[i * d + j] as f64 * v[j]).abs()).sum();
                assert!((b2[i] - want(&v, i)).abs() <= 1e-14 * scale_v);
            }
        }
    }

    #[test]
    fn best_k_orders_like_top_leverage() {
        let key = [1.0, 3.0, 3.0, 0.5, 2.0, 3.0];
        let all: Vec<usize> = (0..key.len()).collect();
        let seqs: Vec<u64> = (0..key.len() as u64).map(|i| 10 + 3 * i).collect();
        for k in 1..=key.len() + 1 {
            let want = crate::math::select::top_leverage(&seqs, &key, k).unwrap();
            assert_eq!(best_k(&all, &key, k), want, "k={k}");
        }
    }

    /// Random fingerprints, some scaled up so that deleting them is a large, high-leverage
    /// downdate, and some exact duplicates (ties at the cut).
    fn random_row(r: &mut Rng, d: usize, step: usize) -> Vec<f32> {
        let scale = if step % 7 == 3 { 8.0 } else { 1.0 };
        (0..d).map(|_| (r.normal() * scale) as f32 + 0.2).collect()
    }

    fn check_against_exact(
        e: &mut Incremental,
        z: &[f32],
        n: usize,
        d: usize,
        k: usize,
        tol: f64,
        what: &str,
    ) {
        let want = exact_scores(z, n, d, e.params()).unwrap();
        let seqs: Vec<u64> = (0..n as u64).collect();
        let want_top = crate::math::select::top_leverage(&seqs, &want, k).unwrap();
        let got_top = e.top(z, n, k).unwrap();
        assert_eq!(got_top.len(), want_top.len(), "{what}");
        for (&(i, s), &w) in got_top.iter().zip(&want_top) {
            // Near-ties may legitimately swap within the tolerance; the scores must still agree.
            if i != w {
                assert_close(want[i], want[w], 1e-9, &format!("{what}: order near a tie"));
            }
            assert_close(s, want[i], tol, &format!("{what}: top score of row {i}"));
        }
        if e.params().normalization == Normalization::TopK {
            // top_k keeps every score current: compare them all without a rebuild.
            let rebuilds = e.stats().rebuilds;
            let all = e.scores(z, n).unwrap();
            assert_eq!(e.stats().rebuilds, rebuilds);
            for i in 0..n {
                assert_close(all[i], want[i], tol, &format!("{what}: score {i}"));
            }
        }
    }

    fn run_sequence(
        norm: Normalization,
        seed: u64,
        d: usize,
        steps: usize,
        tuning: Tuning,
    ) -> EngineStats {
        let mut r = Rng::new(seed);
        let params = LeverageParams {
            lambda: 1e-2,
            normalization: norm,
            center: false,
            top_k: 3,
        };
        let mut z: Vec<f32> = Vec::new();
        for step in 0..3 {
            z.extend(random_row(&mut r, d, step));
        }
        let mut n = 3;
        let mut e = Incremental::new(&z, n, d, &params, tuning).unwrap();
        for step in 0..steps {
            let delete = n > 4 && r.below(3) == 0;
            if delete {
                // Half the deletes take the current best row: the largest downdates.
                let i = if r.below(2) == 0 {
                    e.top(&z, n, 1).unwrap()[0].0
                } else {
                    r.below(n as u64) as usize
                };
                let row: Vec<f32> = z.drain(i * d..(i + 1) * d).collect();
                n -= 1;
                e.remove(&z, n, i, &row).unwrap();
            } else {
                let row = if step % 11 == 5 {
                    z[..d].to_vec()
                } else {
                    random_row(&mut r, d, step)
                };
                z.extend(row);
                n += 1;
                e.insert(&z, n).unwrap();
            }
            let what = format!("{norm:?} seed {seed} step {step} n {n}");
            check_against_exact(&mut e, &z, n, d, 3, 1e-9, &what);
        }
        e.stats()
    }

    #[test]
    fn random_insert_delete_sequences_match_exact_scores_after_every_operation() {
        for norm in [Normalization::TopK, Normalization::Rows] {
            for (seed, d) in [(1, 5), (2, 12), (3, 24)] {
                run_sequence(norm, seed, d, 150, Tuning::default());
            }
        }
    }

    #[test]
    fn wide_shift_drift_and_rare_refreshes_still_give_exact_top_scores() {
        // Few rebuilds: the `rows` bounds are wide, many candidates, refinement does the work.
        let tuning = Tuning {
            refresh_every: 1000,
            max_shift_drift: 0.6,
            ..Tuning::default()
        };
        let stats = run_sequence(Normalization::Rows, 9, 10, 200, tuning);
        assert!(stats.rebuilds < 20, "{stats:?}");
    }

    #[test]
    fn a_delete_of_a_row_that_holds_its_direction_alone_rebuilds() {
        // d = 3, lambda tiny: the third row is the only one along e3, so t = y^T P y ~ 1.
        let params = LeverageParams {
            lambda: 1e-9,
            normalization: Normalization::TopK,
            center: false,
            top_k: 2,
        };
        let mut z = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0];
        let mut e = Incremental::new(&z, 4, 3, &params, Tuning::default()).unwrap();
        let before = e.stats().rebuilds;
        let row: Vec<f32> = z.drain(6..9).collect();
        e.remove(&z, 3, 2, &row).unwrap();
        assert_eq!(e.stats().rebuilds, before + 1);
        let want = exact_scores(&z, 3, 3, &params).unwrap();
        let got = e.scores(&z, 3).unwrap();
        for i in 0..3 {
            assert_close(got[i], want[i], 1e-9, "after near-singular delete");
        }
    }

    #[test]
    fn drift_past_the_spot_tolerance_is_caught_and_rebuilt() {
        let params = LeverageParams {
            lambda: 1e-2,
            normalization: Normalization::TopK,
            center: false,
            top_k: 3,
        };
        let mut r = Rng::new(4);
        let d = 6;
        let mut z: Vec<f32> = (0..10 * d).map(|_| r.normal() as f32).collect();
        let tuning = Tuning {
            refresh_every: 1,
            spot_checks: 10,
            ..Tuning::default()
        };
        let mut e = Incremental::new(&z, 10, d, &params, tuning).unwrap();
        // Corrupt every kept score as drift would; the next refresh must notice.
        for m in &mut e.m1 {
            *m *= 1.0 + 1e-6;
        }
        let before = e.stats().rebuilds;
        z.extend((0..d).map(|_| r.normal() as f32));
        e.insert(&z, 11).unwrap();
        assert_eq!(e.stats().rebuilds, before + 1);
        let want = exact_scores(&z, 11, d, &params).unwrap();
        let got = e.scores(&z, 11).unwrap();
        for i in 0..11 {
            assert_close(got[i], want[i], 1e-9, "after drift rebuild");
        }
    }

    #[test]
    fn centred_parameters_are_refused() {
        let params = LeverageParams {
            lambda: 1e-2,
            normalization: Normalization::Rows,
            center: true,
            top_k: 3,
        };
        assert!(matches!(
            Incremental::new(&[1.0, 2.0], 1, 2, &params, Tuning::default()),
            Err(MathError::Protocol(_))
        ));
    }
}
