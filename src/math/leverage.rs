//! Ridge leverage scores (docs/leverage.md): s_i = z_i^T (Z^T Z / c + lambda I)^{-1} z_i, all in
//! f64.
//!
//! Two entry points:
//! - [`exact_scores`]: from scratch, the reference any faster path is checked against;
//! - [`Gram`]: the kept sum Z^T Z (and the row sum, for centring), updated per insert/delete in
//!   O(d^2), so a scoring never rebuilds the O(n d^2) Gram.
//!
//! Route: Cholesky A = L L^T, then s_i = |L^{-1} z_i|^2 — a sum of squares, so no cancellation.
//! L^{-1} is formed once (d^3/2 flops) so that L^{-1} Z^T is one matrix product (matrixmultiply
//! through nalgebra) instead of n scalar triangular solves. When n < d the dual n x n form is
//! cheaper: with G = Z Z^T and M = G + c lambda I = L L^T, push-through gives
//! Z A^{-1} Z^T = c G M^{-1} = c (I - c lambda M^{-1}), so s_i = c (1 - c lambda |L^{-1} e_i|^2).
//! That subtraction loses log2(c / s_i) bits, harmless unless a score is many orders of
//! magnitude below c (the fixtures include such a badly scaled case and still meet 1e-9).

use nalgebra::{Cholesky, DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::MathError;

/// What c is in A = Z^T Z / c + lambda I.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalization {
    /// c = n, the number of scored rows (default; the released code).
    Rows,
    /// c = the codebook's `top_k` (the paper's printed formula).
    TopK,
}

/// The parameters of one scoring.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeverageParams {
    pub lambda: f64,
    pub normalization: Normalization,
    pub center: bool,
    /// The codebook's `top_k`; only used as c by [`Normalization::TopK`].
    pub top_k: usize,
}

impl LeverageParams {
    /// c for `n` scored rows.
    pub fn c(&self, n: usize) -> f64 {
        match self.normalization {
            Normalization::Rows => n as f64,
            Normalization::TopK => self.top_k as f64,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), MathError> {
        if !(self.lambda.is_finite() && self.lambda > 0.0) {
            return Err(MathError::InvalidParameter {
                name: "lambda",
                value: self.lambda.to_string(),
                expected: "lambda must be a finite number > 0 (default 1e-3)",
            });
        }
        if self.normalization == Normalization::TopK && self.top_k == 0 {
            return Err(MathError::InvalidParameter {
                name: "top_k",
                value: "0".into(),
                expected: "normalization top_k needs top_k >= 1",
            });
        }
        Ok(())
    }
}

fn check_block(z: &[f32], n: usize, d: usize) -> Result<(), MathError> {
    let expected = n.checked_mul(d).ok_or(MathError::InvalidParameter {
        name: "n x d",
        value: format!("{n} x {d}"),
        expected: "the fingerprint block is too large to address",
    })?;
    if z.len() != expected {
        return Err(MathError::LengthMismatch {
            what: "fingerprint block (n rows of d values, row-major)",
            expected,
            actual: z.len(),
        });
    }
    if let Some(index) = z.iter().position(|x| !x.is_finite()) {
        return Err(MathError::NonFinite {
            what: "fingerprint block",
            index,
        });
    }
    Ok(())
}

/// Z^T as a d x n column-major f64 matrix (column j = row j of Z), optionally centred.
fn transposed_rows(z: &[f32], n: usize, d: usize, mean: Option<&DVector<f64>>) -> DMatrix<f64> {
    let mut zt = DMatrix::from_iterator(d, n, z.iter().map(|&x| x as f64));
    if let Some(mu) = mean {
        for mut col in zt.column_iter_mut() {
            col -= mu;
        }
    }
    zt
}

fn column_mean(z: &[f32], n: usize, d: usize) -> DVector<f64> {
    let mut mu = DVector::<f64>::zeros(d);
    for row in z.chunks_exact(d) {
        for (m, &x) in mu.iter_mut().zip(row) {
            *m += x as f64;
        }
    }
    mu / n as f64
}

/// L^{-1} for the Cholesky factor of `a` (a is consumed).
fn inverse_cholesky_factor(a: DMatrix<f64>, lambda: f64) -> Result<DMatrix<f64>, MathError> {
    let dim = a.nrows();
    let chol = Cholesky::new(a).ok_or(MathError::NotPositiveDefinite { lambda })?;
    chol.l()
        .solve_lower_triangular(&DMatrix::identity(dim, dim))
        .ok_or(MathError::NotPositiveDefinite { lambda })
}

/// Primal route: A (d x d) given; s_i = |L^{-1} z_i|^2 over the columns of `zt`.
fn primal_scores(a: DMatrix<f64>, zt: &DMatrix<f64>, lambda: f64) -> Result<Vec<f64>, MathError> {
    let linv = inverse_cholesky_factor(a, lambda)?;
    let y = linv * zt;
    Ok(y.column_iter().map(|c| c.norm_squared()).collect())
}

/// Exact ridge leverage scores of the n rows of `z` (row-major n x d), from scratch in f64.
pub fn exact_scores(
    z: &[f32],
    n: usize,
    d: usize,
    params: &LeverageParams,
) -> Result<Vec<f64>, MathError> {
    params.validate()?;
    check_block(z, n, d)?;
    if n == 0 {
        return Ok(Vec::new());
    }
    let c = params.c(n);
    let mean = params.center.then(|| column_mean(z, n, d));
    let zt = transposed_rows(z, n, d, mean.as_ref());
    if n < d {
        // Dual form (see the module docs).
        let mut m = zt.transpose() * &zt;
        let shift = c * params.lambda;
        for i in 0..n {
            m[(i, i)] += shift;
        }
        let linv = inverse_cholesky_factor(m, params.lambda)?;
        Ok(linv
            .column_iter()
            // Clamped: the subtraction can round a zero score (a centred single row) to -1e-16.
            .map(|col| (c * (1.0 - shift * col.norm_squared())).max(0.0))
            .collect())
    } else {
        let mut a = &zt * zt.transpose();
        a /= c;
        for i in 0..d {
            a[(i, i)] += params.lambda;
        }
        primal_scores(a, &zt, params.lambda)
    }
}

/// The kept sufficient statistics of the scored set: sum of z z^T and sum of z, in f64.
///
/// f32 products are exact in f64, so the only drift from adds and removes is the rounding of the
/// running sums (relative ~1e-16 per operation); callers rebuild it when they refactor anyway.
#[derive(Clone, Debug)]
pub struct Gram {
    d: usize,
    count: usize,
    sum_zzt: DMatrix<f64>,
    sum_z: DVector<f64>,
}

impl Gram {
    /// An empty Gram for fingerprints of dimension `d`.
    pub fn new(d: usize) -> Self {
        Gram {
            d,
            count: 0,
            sum_zzt: DMatrix::zeros(d, d),
            sum_z: DVector::zeros(d),
        }
    }

    /// The Gram of the n rows of `z` (row-major n x d), formed with matrix products in blocks
    /// (one rank-b update per block instead of n rank-1 updates: the difference between a
    /// compute-bound O(n d^2) and n passes over the d x d matrix).
    pub fn from_rows(z: &[f32], n: usize, d: usize) -> Result<Self, MathError> {
        check_block(z, n, d)?;
        Ok(Gram::of_rows(z.chunks_exact(d), n, d))
    }

    /// The Gram of a list of rows (each of d values), as [`Gram::from_rows`].
    pub fn from_row_list<R: AsRef<[f32]>>(rows: &[R], d: usize) -> Result<Self, MathError> {
        if let Some(r) = rows.iter().find(|r| r.as_ref().len() != d) {
            return Err(MathError::LengthMismatch {
                what: "fingerprint",
                expected: d,
                actual: r.as_ref().len(),
            });
        }
        Ok(Gram::of_rows(
            rows.iter().map(|r| r.as_ref()),
            rows.len(),
            d,
        ))
    }

    fn of_rows<'a>(mut rows: impl Iterator<Item = &'a [f32]>, n: usize, d: usize) -> Self {
        let mut g = Gram::new(d);
        const BLOCK_ROWS: usize = 256;
        let mut left = n;
        while left > 0 {
            let b = BLOCK_ROWS.min(left);
            let block = rows
                .by_ref()
                .take(b)
                .flat_map(|r| r.iter().map(|&v| v as f64));
            // Columns are rows of Z, so x * x^T is this block's sum of z z^T.
            let x = DMatrix::from_iterator(d, b, block);
            g.sum_zzt.gemm(1.0, &x, &x.transpose(), 1.0);
            for col in x.column_iter() {
                g.sum_z += col;
            }
            left -= b;
        }
        g.count = n;
        g
    }

    /// Rows currently included.
    pub fn count(&self) -> usize {
        self.count
    }

    /// The kept sum of z z^T (d x d, symmetric).
    pub fn sum_zzt(&self) -> &DMatrix<f64> {
        &self.sum_zzt
    }

    fn update(&mut self, z: &[f32], sign: f64) -> Result<(), MathError> {
        if z.len() != self.d {
            return Err(MathError::LengthMismatch {
                what: "fingerprint",
                expected: self.d,
                actual: z.len(),
            });
        }
        if let Some(index) = z.iter().position(|x| !x.is_finite()) {
            return Err(MathError::NonFinite {
                what: "fingerprint",
                index,
            });
        }
        let v = DVector::from_iterator(self.d, z.iter().map(|&x| x as f64));
        self.sum_zzt.ger(sign, &v, &v, 1.0);
        self.sum_z.axpy(sign, &v, 1.0);
        Ok(())
    }

    /// Includes one fingerprint.
    pub fn add(&mut self, z: &[f32]) -> Result<(), MathError> {
        self.update(z, 1.0)?;
        self.count += 1;
        Ok(())
    }

    /// Removes a fingerprint that was added before (the caller guarantees it was).
    pub fn remove(&mut self, z: &[f32]) -> Result<(), MathError> {
        if self.count == 0 {
            return Err(MathError::Protocol(
                "Gram::remove on an empty Gram: the row was never added",
            ));
        }
        self.update(z, -1.0)?;
        self.count -= 1;
        Ok(())
    }

    /// Scores of the n rows of `z`, which must be exactly the rows this Gram holds.
    ///
    /// With `center`, the centred Gram is formed as sum z z^T - n mu mu^T. That subtraction loses
    /// about log10(|mu|^2 / smallest centred variance) digits; for fingerprints (random
    /// projections, mean comparable to spread) that is a few digits out of 16, well inside the
    /// 1e-6 the README promises, and the tests check it against [`exact_scores`] to 1e-9. A caller with
    /// fingerprints far from the origin can call [`exact_scores`] instead.
    pub fn scores(
        &self,
        z: &[f32],
        n: usize,
        params: &LeverageParams,
    ) -> Result<Vec<f64>, MathError> {
        params.validate()?;
        check_block(z, n, self.d)?;
        if n != self.count {
            return Err(MathError::LengthMismatch {
                what: "rows scored against the kept Gram (must be the rows it holds)",
                expected: self.count,
                actual: n,
            });
        }
        if n == 0 {
            return Ok(Vec::new());
        }
        let c = params.c(n);
        let mut a = self.sum_zzt.clone();
        let mean = if params.center {
            let mu = &self.sum_z / n as f64;
            a.ger(-(n as f64), &mu, &mu, 1.0);
            Some(mu)
        } else {
            None
        };
        a /= c;
        for i in 0..self.d {
            a[(i, i)] += params.lambda;
        }
        let zt = transposed_rows(z, n, self.d, mean.as_ref());
        primal_scores(a, &zt, params.lambda)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rng::Rng;

    const WORKED: [f32; 15] = [1., 0., 2., 0., 1., 1., 2., 1., 0., 1., 1., 1., 3., 0., 1.];

    fn params(normalization: Normalization, center: bool) -> LeverageParams {
        LeverageParams {
            lambda: 0.5,
            normalization,
            center,
            top_k: 3,
        }
    }

    fn assert_close(got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1e-300),
                "{got:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn worked_example() {
        let cases = [
            (
                Normalization::Rows,
                false,
                [2.285206, 1.449733, 2.032392, 1.143591, 2.840213],
            ),
            (
                Normalization::TopK,
                false,
                [1.589840, 1.049859, 1.409219, 0.788335, 1.862653],
            ),
            (
                Normalization::Rows,
                true,
                [1.396340, 1.338429, 1.303683, 0.270558, 1.848043],
            ),
        ];
        for (norm, center, want) in cases {
            let p = params(norm, center);
            let s = exact_scores(&WORKED, 5, 3, &p).unwrap();
            for (g, w) in s.iter().zip(want) {
                assert!((g - w).abs() < 1e-6, "{norm:?} {center}: {s:?}");
            }
            // The dual form (n < d) on the transposed problem is a different code path; check
            // it on a case with n < d below. Here the Gram path must agree too.
            let mut g = Gram::new(3);
            for row in WORKED.chunks(3) {
                g.add(row).unwrap();
            }
            assert_close(&g.scores(&WORKED, 5, &p).unwrap(), &s, 1e-12);
        }
    }

    #[test]
    fn dual_and_primal_routes_agree() {
        // n < d takes the dual route; padding the same rows with zero columns (d grows) does not
        // change any score, and with d < n the primal route is used on the unpadded rows.
        let mut r = Rng::new(5);
        let (n, d) = (6, 4);
        let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
        let padded: Vec<f32> = z
            .chunks(d)
            .flat_map(|row| row.iter().copied().chain(std::iter::repeat_n(0.0, 8)))
            .collect();
        for center in [false, true] {
            let p = LeverageParams {
                lambda: 1e-2,
                normalization: Normalization::Rows,
                center,
                top_k: 5,
            };
            let primal = exact_scores(&z, n, d, &p).unwrap();
            let dual = exact_scores(&padded, n, d + 8, &p).unwrap();
            assert_close(&dual, &primal, 1e-10);
        }
    }

    #[test]
    fn bad_parameters_are_rejected_and_empty_is_empty() {
        for lambda in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let p = LeverageParams {
                lambda,
                ..params(Normalization::Rows, false)
            };
            assert!(matches!(
                exact_scores(&WORKED, 5, 3, &p),
                Err(MathError::InvalidParameter { name: "lambda", .. })
            ));
        }
        let p = params(Normalization::Rows, false);
        assert!(exact_scores(&WORKED, 4, 3, &p).is_err());
        assert_eq!(exact_scores(&[], 0, 3, &p).unwrap(), Vec::<f64>::new());
        assert_eq!(Gram::new(3).scores(&[], 0, &p).unwrap(), Vec::<f64>::new());
        let mut nan = WORKED;
        nan[4] = f32::NAN;
        assert!(matches!(
            exact_scores(&nan, 5, 3, &p),
            Err(MathError::NonFinite { index: 4, .. })
        ));
        assert!(Gram::new(3).remove(&[1.0, 2.0, 3.0]).is_err());
    }

    #[test]
    fn gram_add_remove_sequences_match_exact_scores() {
        let mut r = Rng::new(77);
        let d = 7;
        let mut g = Gram::new(d);
        let mut rows: Vec<Vec<f32>> = Vec::new();
        for step in 0..120 {
            if rows.len() > 2 && r.below(3) == 0 {
                let i = r.below(rows.len() as u64) as usize;
                let row = rows.remove(i);
                g.remove(&row).unwrap();
            } else {
                let scale = if step % 10 == 0 { 5.0 } else { 1.0 };
                let row: Vec<f32> = (0..d).map(|_| (r.normal() * scale) as f32 + 0.3).collect();
                g.add(&row).unwrap();
                rows.push(row);
            }
            let n = rows.len();
            let z: Vec<f32> = rows.concat();
            for (norm, center, lambda) in [
                (Normalization::Rows, false, 1e-3),
                (Normalization::TopK, false, 0.5),
                (Normalization::Rows, true, 1e-2),
            ] {
                let p = LeverageParams {
                    lambda,
                    normalization: norm,
                    center,
                    top_k: 5,
                };
                let want = exact_scores(&z, n, d, &p).unwrap();
                let got = g.scores(&z, n, &p).unwrap();
                assert_close(&got, &want, 1e-9);
            }
        }
    }

    #[test]
    #[ignore = "timing information only; run optimised: cargo test --config 'profile.dev.package.codemerge.opt-level=3' --lib leverage_speed -- --ignored --nocapture"]
    fn leverage_speed_n1000_d1024() {
        let mut r = Rng::new(1);
        let (n, d) = (1000, 1024);
        let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
        let p = params(Normalization::Rows, false);
        let t = std::time::Instant::now();
        let s = exact_scores(&z, n, d, &p).unwrap();
        println!("exact_scores n={n} d={d}: {:?}", t.elapsed());
        let z2: Vec<f32> = (0..1100 * d).map(|_| r.normal() as f32).collect();
        let t = std::time::Instant::now();
        let s2 = exact_scores(&z2, 1100, d, &p).unwrap();
        println!("exact_scores n=1100 d={d} (primal): {:?}", t.elapsed());
        assert!(s.iter().chain(&s2).all(|x| x.is_finite() && *x > 0.0));
    }
}
