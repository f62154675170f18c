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

pub use dots::{dot_rows, dot_rows2, dot_rows2_par, dot_rows4, dot_rows4_par, dot_rows_par};

use std::sync::Arc;

use nalgebra::{Cholesky, DMatrix, DVector};

use super::leverage::{Gram, LeverageParams, Normalization};
use super::rng::Rng;
use super::MathError;

/// One fingerprint row. The engine reads Z as a list of rows, so that a codebook's snapshots
/// can share them: a change copies the list (a pointer per row), never the fingerprints.
pub type Row = Arc<[f32]>;

/// The rows of a row-major n x d block.
pub fn rows_of(z: &[f32], d: usize) -> Vec<Row> {
    z.chunks_exact(d).map(Row::from).collect()
}

/// The rows as one row-major block (for the from-scratch scorings, which take one).
pub fn flatten(z: &[Row]) -> Vec<f32> {
    z.iter().flat_map(|r| r.iter().copied()).collect()
}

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
    /// The caller computes refreshes elsewhere ([`Incremental::start_refresh`]): a due refresh
    /// runs inline only once it is `OVERDUE` times late (a job that never came back).
    pub refresh_elsewhere: bool,
}

/// With [`Tuning::refresh_elsewhere`], a refresh this many periods late runs inline.
const OVERDUE: usize = 4;

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            refresh_every: 0,
            max_shift_drift: 0.05,
            spot_tolerance: 1e-9,
            spot_checks: 4,
            refresh_elsewhere: false,
        }
    }
}

/// Counters, for tests and benchmarks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EngineStats {
    pub rebuilds: usize,
    pub refreshes: usize,
    pub updates: usize,
    /// Removals that took their dots from the insert before them ([`Incremental::insert_preparing`]).
    pub folded: usize,
}

/// A ranking's rows (index, exact score) in order, and how many rows it scored exactly.
#[derive(Clone, Debug, PartialEq)]
pub struct Ranked {
    pub rows: Vec<(usize, f64)>,
    pub candidates: usize,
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
    /// The updates since a refresh was handed out ([`Incremental::start_refresh`]), to replay
    /// on its result; None when none is out (or a rebuild made it moot).
    log: Option<RefreshLog>,
    /// Counts the refreshes handed out, so a result is taken in only by the state it was for.
    epoch: u64,
    /// Counts the times P was computed afresh (rebuilds, refreshes), so that dots prepared
    /// against one P are never used with another.
    generation: u64,
    /// The dots an insert prepared for the removal that may follow it.
    prepared: Option<Arc<Prepared>>,
    spot: Rng,
    stats: EngineStats,
}

/// What [`Incremental::insert_preparing`] computed for the removal of one row `row` (its index
/// after the insert) right after it: `a[i] = z_i · P y` and `b[i] = z_i · P P y` for every row
/// i, y the row's fingerprint and P the matrix after the insert. Valid only while the engine is
/// at `updates` and `generation`.
#[derive(Debug)]
struct Prepared {
    updates: usize,
    generation: u64,
    row: usize,
    fingerprint: Row,
    a: Vec<f64>,
    b: Vec<f64>,
}

/// The rows inserted (true) and removed (false), in order, since refresh `epoch` was handed out.
#[derive(Clone, Debug)]
struct RefreshLog {
    epoch: u64,
    updates: Vec<(Row, bool)>,
}

/// A refresh of P to compute away from the engine (off the codebook's lock):
/// (C + mu0 I)^{-1} from a copy of the Gram as it was when handed out. O(d^3).
pub struct RefreshJob {
    shifted: DMatrix<f64>,
    lambda: f64,
    epoch: u64,
}

/// The result of a [`RefreshJob`], for [`Incremental::finish_refresh`].
pub struct FreshInverse {
    p: Result<DMatrix<f64>, MathError>,
    epoch: u64,
}

impl RefreshJob {
    pub fn run(self) -> FreshInverse {
        let p = Cholesky::new(self.shifted).map(|c| c.inverse()).ok_or(
            MathError::NotPositiveDefinite {
                lambda: self.lambda,
            },
        );
        FreshInverse {
            p,
            epoch: self.epoch,
        }
    }
}

fn protocol(msg: &'static str) -> MathError {
    MathError::Protocol(msg)
}

impl Incremental {
    /// Builds the state for the n rows of `z` from scratch.
    pub fn new(
        z: &[Row],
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
            log: None,
            epoch: 0,
            generation: 0,
            prepared: None,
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

    /// Heap bytes held (P, the Gram, the per-row vectors, a prepared removal's dots); Z itself
    /// belongs to the caller.
    pub fn heap_bytes(&self) -> usize {
        let d = self.d;
        let prepared = self.prepared.as_ref().map_or(0, |p| p.a.len() + p.b.len());
        8 * (2 * d * d + d) + 8 * (self.m1.capacity() + self.m2.capacity() + prepared)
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

    fn check_rows(&self, z: &[Row], n: usize) -> Result<(), MathError> {
        if z.len() != n {
            return Err(MathError::LengthMismatch {
                what: "fingerprint rows",
                expected: n,
                actual: z.len(),
            });
        }
        if let Some(r) = z.iter().find(|r| r.len() != self.d) {
            return Err(MathError::LengthMismatch {
                what: "fingerprint",
                expected: self.d,
                actual: r.len(),
            });
        }
        Ok(())
    }

    /// Everything from Z at mu0 = the current shift: Gram, P, m1, m2. O(n d^2 + d^3).
    pub fn rebuild(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        self.gram = Gram::from_row_list(z, self.d)?;
        self.reshift(z, n)
    }

    /// Moves mu0 to the current shift with the kept Gram (whose drift is a rounding of running
    /// sums, ~1e-16 per update): P, m1, m2 from it. O(d^3 + n d^2), a third cheaper than
    /// [`Self::rebuild`].
    fn reshift(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.mu0 = self.shift_for(n);
        self.p = self.fresh_inverse()?;
        self.generation += 1;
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
            let x = columns(&z[start..start + b], d);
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
        // A refresh handed out before is of another shift or Gram: its result is dropped.
        self.log = None;
        self.stats.rebuilds += 1;
        Ok(())
    }

    fn fresh_inverse(&self) -> Result<DMatrix<f64>, MathError> {
        Ok(self.shifted_cholesky(self.mu0)?.inverse())
    }

    /// The Cholesky factor of Z^T Z + mu I.
    fn shifted_cholesky(&self, mu: f64) -> Result<Cholesky<f64, nalgebra::Dyn>, MathError> {
        Cholesky::new(self.shifted(mu)).ok_or(MathError::NotPositiveDefinite {
            lambda: self.params.lambda,
        })
    }

    /// Z^T Z + mu I, from the kept Gram.
    fn shifted(&self, mu: f64) -> DMatrix<f64> {
        let mut a = self.gram.sum_zzt().clone();
        for i in 0..self.d {
            a[(i, i)] += mu;
        }
        a
    }

    /// Recomputes P from the Gram and spot-checks a few kept rows against it.
    fn refresh(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.p = self.fresh_inverse()?;
        self.generation += 1;
        self.since_refresh = 0;
        self.log = None;
        self.stats.refreshes += 1;
        self.spot_check(z, n)
    }

    /// Whether [`Self::start_refresh`] would hand a refresh out.
    pub fn refresh_due(&self) -> bool {
        self.log.is_none() && self.since_refresh >= self.refresh_every()
    }

    /// The refresh that is due, to run elsewhere (see [`Tuning::refresh_elsewhere`]); None
    /// when none is due or one is out. The updates made until its result is taken in
    /// ([`Self::finish_refresh`]) are logged, to be replayed on it.
    pub fn start_refresh(&mut self) -> Option<RefreshJob> {
        if !self.refresh_due() {
            return None;
        }
        self.epoch += 1;
        self.log = Some(RefreshLog {
            epoch: self.epoch,
            updates: Vec::new(),
        });
        Some(RefreshJob {
            shifted: self.shifted(self.mu0),
            lambda: self.params.lambda,
            epoch: self.epoch,
        })
    }

    /// Takes in a refresh computed elsewhere: the updates logged since it was handed out are
    /// replayed on it as rank-1 changes (O(d^2) each), then a few kept rows are spot-checked
    /// against it, as an inline refresh does. A result for an older state (a rebuild came
    /// between) is dropped, and so is one whose replay meets a near-singular delete (the
    /// engine's own P stays).
    pub fn finish_refresh(
        &mut self,
        fresh: FreshInverse,
        z: &[Row],
        n: usize,
    ) -> Result<(), MathError> {
        self.check_kept(z, n, "Incremental::finish_refresh")?;
        match &self.log {
            Some(log) if log.epoch == fresh.epoch => {}
            _ => return Ok(()),
        }
        let log = self.log.take().expect("matched above");
        let mut p = fresh.p?;
        for (row, inserted) in &log.updates {
            let y = vector(row);
            let u = &p * &y;
            let Some(g) = gain(y.dot(&u), *inserted) else {
                return Ok(());
            };
            p.ger(-g, &u, &u, 1.0);
        }
        self.p = p;
        self.generation += 1;
        self.since_refresh = log.updates.len();
        self.stats.refreshes += 1;
        self.spot_check(z, n)
    }

    /// Rescores a few kept rows exactly against P; a drift beyond the tolerance rebuilds.
    fn spot_check(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        for _ in 0..self.tuning.spot_checks.min(n) {
            let i = self.spot.below(n as u64) as usize;
            let y = vector(&z[i]);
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
    fn maintain(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.stats.updates += 1;
        self.since_refresh += 1;
        if self.is_rows() {
            let eps = (self.shift_for(n) - self.mu0).abs() / self.mu0;
            if eps > self.tuning.max_shift_drift {
                return self.reshift(z, n);
            }
        }
        let due = match self.tuning.refresh_elsewhere {
            true => OVERDUE * self.refresh_every(),
            false => self.refresh_every(),
        };
        if self.since_refresh >= due {
            self.refresh(z, n)?;
        }
        Ok(())
    }

    /// Notes an update for the replay on a refresh that is out; `row` is called only then.
    fn log_update(&mut self, row: impl FnOnce() -> Row, inserted: bool) {
        if let Some(log) = &mut self.log {
            log.updates.push((row(), inserted));
        }
    }

    /// The last row of `z` (n rows in all) was just appended: take it in.
    pub fn insert(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        if n != self.m1.len() + 1 {
            return Err(protocol(
                "Incremental::insert: z must hold the kept rows plus one",
            ));
        }
        self.prepared = None;
        let row = &z[n - 1];
        self.gram.add(row)?;
        let y = vector(row);
        let u = &self.p * &y;
        let t = y.dot(&u);
        let g = gain(t, true).expect("an insert always has a gain");
        let uu = u.norm_squared();
        self.rank1(&z[..n - 1], &u, g, uu);
        self.push_inserted(z, t, g, uu)
    }

    /// The inserted row's own kept values, and the bookkeeping of every update.
    fn push_inserted(&mut self, z: &[Row], t: f64, g: f64, uu: f64) -> Result<(), MathError> {
        let n = z.len();
        self.m1.push(t * g);
        if self.is_rows() {
            self.m2.push(uu * g * g);
        }
        self.log_update(|| z[n - 1].clone(), true);
        self.maintain(z, n)
    }

    /// [`Self::insert`] for `rows`, preparing the removal that is likely to follow: an insert
    /// into a full codebook evicts the row of lowest score after it, which is nearly always
    /// the row of lowest score before it (among those `exclude` does not keep). The insert's
    /// pass over Z also takes that row's dots, so that its removal needs no pass of its own
    /// ([`Self::remove`] uses them when it removes that row next): an insert and its eviction
    /// read Z once instead of twice. With P the matrix before and P' = P - g u u^T after
    /// (u = P y_new), and w = P y for the prepared row y, the pass takes z_i · u, z_i · P u,
    /// z_i · w and z_i · P w, from which z_i · P' y and z_i · P' P' y follow exactly
    /// (docs/leverage.md, "An insert and its eviction in one pass").
    pub fn insert_preparing(
        &mut self,
        z: &[Row],
        n: usize,
        exclude: &dyn Fn(usize) -> bool,
    ) -> Result<(), MathError> {
        if !self.is_rows() {
            return self.insert(z, n);
        }
        let among: Vec<usize> = (0..self.m1.len()).filter(|&i| !exclude(i)).collect();
        let Some(&c) = End::Bottom.best(&among, &self.m1, 1).first() else {
            return self.insert(z, n);
        };
        self.check_rows(z, n)?;
        if n != self.m1.len() + 1 {
            return Err(protocol(
                "Incremental::insert_preparing: z must hold the kept rows plus one",
            ));
        }
        self.prepared = None;
        self.gram.add(&z[n - 1])?;
        let y = vector(&z[n - 1]);
        let u = &self.p * &y;
        let t = y.dot(&u);
        let g = gain(t, true).expect("an insert always has a gain");
        let uu = u.norm_squared();
        let v = &self.p * &u;
        let w = &self.p * vector(&z[c]);
        let pw = &self.p * &w;
        let vs = [u.as_slice(), v.as_slice(), w.as_slice(), pw.as_slice()];
        let mut dots = vec![[0.0; 4]; n];
        dot_rows4_par(z, &vs, &mut dots);
        let (a, b): (Vec<f64>, Vec<f64>) = dots[..n - 1].iter().map(|d| (d[0], d[1])).unzip();
        self.apply_rank1(&a, Some(&b), &u, g, uu);
        // z_i . P' y = z_i . w - g s a_i, s = u . y; z_i . P' P' y = z_i . P w - g s b_i
        // - g (u . w) a_i + g^2 s (u . u) a_i. The new row's a is t, its b is u . u.
        let (s, uw) = (dots[c][0], u.dot(&w));
        let (mut pa, mut pb) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for (i, d) in dots.iter().enumerate() {
            let (ai, bi) = if i + 1 == n { (t, uu) } else { (d[0], d[1]) };
            pa.push(d[2] - g * s * ai);
            pb.push(d[3] - g * s * bi - g * uw * ai + g * g * s * uu * ai);
        }
        // The dots are of this P': a rebuild or refresh in the insert's upkeep makes them moot.
        let generation = self.generation;
        self.push_inserted(z, t, g, uu)?;
        if self.generation != generation {
            return Ok(());
        }
        self.prepared = Some(Arc::new(Prepared {
            updates: self.stats.updates,
            generation,
            row: c,
            fingerprint: z[c].clone(),
            a: pa,
            b: pb,
        }));
        Ok(())
    }

    /// Row `i` of the previous block was removed; `z` (n rows) is the block without it and `row`
    /// the removed fingerprint.
    pub fn remove(&mut self, z: &[Row], n: usize, i: usize, row: &[f32]) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        if n + 1 != self.m1.len() || i > n || row.len() != self.d {
            return Err(protocol(
                "Incremental::remove: z must hold the kept rows minus row i",
            ));
        }
        let prepared = self.prepared.take().filter(|p| {
            p.updates == self.stats.updates
                && p.generation == self.generation
                && p.row == i
                && *p.fingerprint == *row
        });
        self.gram.remove(row)?;
        self.m1.remove(i);
        if self.is_rows() {
            self.m2.remove(i);
        }
        let y = vector(row);
        let u = &self.p * &y;
        let Some(g) = gain(y.dot(&u), false) else {
            return self.rebuild(z, n);
        };
        let uu = u.norm_squared();
        match prepared {
            Some(p) => {
                let without = |x: &[f64]| -> Vec<f64> {
                    x.iter()
                        .enumerate()
                        .filter(|&(j, _)| j != i)
                        .map(|(_, v)| *v)
                        .collect()
                };
                self.apply_rank1(&without(&p.a), Some(&without(&p.b)), &u, g, uu);
                self.stats.folded += 1;
            }
            None => self.rank1(z, &u, g, uu),
        }
        self.log_update(|| Row::from(row), false);
        self.maintain(z, n)
    }

    /// P -= g u u^T and the matching m1/m2 updates over the rows of `z`.
    fn rank1(&mut self, z: &[Row], u: &DVector<f64>, g: f64, uu: f64) {
        let n = z.len();
        let mut a = vec![0.0; n];
        if self.is_rows() {
            let v = &self.p * u;
            let mut b = vec![0.0; n];
            dot_rows2_par(z, u.as_slice(), v.as_slice(), &mut a, &mut b);
            self.apply_rank1(&a, Some(&b), u, g, uu);
        } else {
            dot_rows_par(z, u.as_slice(), &mut a);
            self.apply_rank1(&a, None, u, g, uu);
        }
    }

    /// [`Self::rank1`] given its dots: `a[i] = z_i · u` and, for `rows`, `b[i] = z_i · P u`.
    fn apply_rank1(&mut self, a: &[f64], b: Option<&[f64]>, u: &DVector<f64>, g: f64, uu: f64) {
        for (m, ai) in self.m1.iter_mut().zip(a) {
            *m -= g * ai * ai;
        }
        if let Some(b) = b {
            for ((m, ai), bi) in self.m2.iter_mut().zip(a).zip(b) {
                *m += g * ai * (g * uu * ai - 2.0 * bi);
            }
        }
        self.p.ger(-g, u, u, 1.0);
    }

    /// c for the current row count.
    fn c(&self) -> f64 {
        self.params.c(self.m1.len())
    }

    /// Every score, in row order, exact at the current shift. Read-only, so that readers can
    /// share one engine: the kept values when the shift has not moved since the last rebuild
    /// (always for `top_k`), else a scoring from the kept Gram (O(n d^2 + d^3)).
    pub fn scores(&self, z: &[Row], n: usize) -> Result<Vec<f64>, MathError> {
        self.check_kept(z, n, "Incremental::scores")?;
        if self.is_rows() && self.shift_for(n) != self.mu0 {
            return self.gram.scores(&flatten(z), n, &self.params);
        }
        let c = self.c();
        Ok(self.m1.iter().map(|m| c * m).collect())
    }

    /// Moves the kept values to the current shift if it moved (O(n d^2 + d^3)): for a
    /// codebook whose row count stays put (at its capacity), after which every score is an
    /// O(n) read again.
    pub fn settle(&mut self, z: &[Row], n: usize) -> Result<(), MathError> {
        self.check_kept(z, n, "Incremental::settle")?;
        if self.scores_are_kept() {
            return Ok(());
        }
        self.reshift(z, n)
    }

    /// Whether [`Self::scores`] is the O(n) read of the kept values.
    pub fn scores_are_kept(&self) -> bool {
        !self.is_rows() || self.shift_for(self.m1.len()) == self.mu0
    }

    /// The k best rows in selection order (highest score first; equal scores: later row first,
    /// which is larger seq because rows are kept in seq order), with their exact scores.
    pub fn top(&self, z: &[Row], n: usize, k: usize) -> Result<Vec<(usize, f64)>, MathError> {
        Ok(self.rank(z, n, k, End::Top, &|_| false)?.rows)
    }

    /// The k rows of lowest score, lowest first (equal scores: earlier row first: the reverse
    /// of the selection order), never a row `exclude` says: the eviction choice.
    pub fn bottom(
        &self,
        z: &[Row],
        n: usize,
        k: usize,
        exclude: &dyn Fn(usize) -> bool,
    ) -> Result<Vec<(usize, f64)>, MathError> {
        Ok(self.rank(z, n, k, End::Bottom, exclude)?.rows)
    }

    /// The k rows at one end of the leverage order, with exact scores. With `rows` and a shift
    /// that moved since the last rebuild, the kept values bound every row's score
    /// (docs/leverage.md, "The rows top-k"); only the rows whose bounds reach the k-th bound
    /// are scored exactly.
    pub fn rank(
        &self,
        z: &[Row],
        n: usize,
        k: usize,
        end: End,
        exclude: &dyn Fn(usize) -> bool,
    ) -> Result<Ranked, MathError> {
        self.check_kept(z, n, "Incremental::rank")?;
        let c = self.c();
        let among: Vec<usize> = (0..n).filter(|&i| !exclude(i)).collect();
        let mu = self.shift_for(n);
        if !self.is_rows() || mu == self.mu0 {
            let rows = end.best(&among, &self.m1, k);
            let rows = rows.into_iter().map(|i| (i, c * self.m1[i])).collect();
            return Ok(Ranked {
                rows,
                candidates: 0,
            });
        }
        let delta = mu - self.mu0;
        let eps = delta.abs() / self.mu0;
        let width = eps * delta.abs() / (1.0 - eps);
        let (mut lower, mut upper) = (vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            let base = self.m1[i] - delta * self.m2[i];
            let guard = BOUND_GUARD * (self.m1[i] + delta.abs() * self.m2[i]);
            lower[i] = base - guard;
            upper[i] = base + width * self.m2[i] + guard;
        }
        // Top: no row whose upper bound is below the k-th best lower bound can be among the k
        // best. Bottom: the mirror, with the k-th lowest upper bound.
        let (cut_key, reach) = match end {
            End::Top => (&lower, &upper),
            End::Bottom => (&upper, &lower),
        };
        let candidates: Vec<usize> = match end.best(&among, cut_key, k).last() {
            None => Vec::new(),
            Some(&at) => {
                let cut = cut_key[at];
                among
                    .iter()
                    .copied()
                    .filter(|&i| end.reaches(reach[i], cut))
                    .collect()
            }
        };
        let exact = self.refine(z, &candidates, mu, delta)?;
        let mut f = vec![f64::NAN; n];
        for (&i, &v) in candidates.iter().zip(&exact) {
            f[i] = v;
        }
        let rows = end.best(&candidates, &f, k);
        Ok(Ranked {
            rows: rows.into_iter().map(|i| (i, c * f[i])).collect(),
            candidates: candidates.len(),
        })
    }

    fn check_kept(&self, z: &[Row], n: usize, what: &'static str) -> Result<(), MathError> {
        self.check_rows(z, n)?;
        if n != self.m1.len() {
            return Err(protocol(what));
        }
        Ok(())
    }

    /// Exact f_i = z_i^T (C + mu I)^{-1} z_i for the given rows, by preconditioned iterative
    /// refinement (docs/leverage.md, "The rows top-k").
    fn refine(
        &self,
        z: &[Row],
        rows: &[usize],
        mu: f64,
        delta: f64,
    ) -> Result<Vec<f64>, MathError> {
        let d = self.d;
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(BLOCK_ROWS) {
            let m = chunk.len();
            let y = DMatrix::from_fn(d, m, |r, j| z[chunk[j]][r] as f64);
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

/// The Sherman-Morrison gain g of a rank-1 change of P for the row y with t = y^T P y: the new
/// P is P - g (P y)(P y)^T, g = 1 / (1 + t) for an insert and -1 / (1 - t) for a delete. None
/// for a delete whose row carries almost all of its own direction ([`NEAR_SINGULAR`]).
fn gain(t: f64, inserted: bool) -> Option<f64> {
    match inserted {
        true => Some(1.0 / (1.0 + t)),
        false if 1.0 - t < NEAR_SINGULAR => None,
        false => Some(-1.0 / (1.0 - t)),
    }
}

fn rel(kept: f64, exact: f64) -> f64 {
    (kept - exact).abs() / exact.abs().max(f64::MIN_POSITIVE)
}

fn vector(row: &[f32]) -> DVector<f64> {
    DVector::from_iterator(row.len(), row.iter().map(|&x| x as f64))
}

/// Rows as the columns of a d x b f64 matrix.
fn columns(rows: &[Row], d: usize) -> DMatrix<f64> {
    DMatrix::from_iterator(
        d,
        rows.len(),
        rows.iter().flat_map(|r| r.iter().map(|&x| x as f64)),
    )
}

/// One end of the leverage order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum End {
    /// Highest first, equal keys: larger index first (the selection order of
    /// `select::top_leverage`).
    Top,
    /// Lowest first, equal keys: smaller index first (the reverse of the selection order).
    Bottom,
}

impl End {
    /// The k first of `among` by `key` at this end, in that order. O(len) selection plus
    /// O(k log k) sort.
    pub fn best(self, among: &[usize], key: &[f64], k: usize) -> Vec<usize> {
        let order = |a: &usize, b: &usize| {
            let o = key[*b].total_cmp(&key[*a]).then_with(|| b.cmp(a));
            match self {
                End::Top => o,
                End::Bottom => o.reverse(),
            }
        };
        let mut idx = among.to_vec();
        if k < idx.len() {
            idx.select_nth_unstable_by(k, order);
            idx.truncate(k);
        }
        idx.sort_unstable_by(order);
        idx
    }

    /// Whether a row whose score can reach `bound` may still be among the first k, given the
    /// k-th bound `cut` at this end.
    fn reaches(self, bound: f64, cut: f64) -> bool {
        match self {
            End::Top => bound >= cut,
            End::Bottom => bound <= cut,
        }
    }
}

/// The k best of `among` by `key` (highest first, equal: larger index first), in that order.
pub fn best_k(among: &[usize], key: &[f64], k: usize) -> Vec<usize> {
    End::Top.best(among, key, k)
}
