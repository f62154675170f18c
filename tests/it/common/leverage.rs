//! Ridge leverage scores in f64, written out here so that tests check the server against a
//! computation of their own, not the crate's (docs/leverage.md): s_i = z_i^T A^{-1} z_i with
//! A = Z^T Z / n + lambda I (`normalization: rows`), through a Cholesky factor L of A, so that
//! s_i = |L^{-1} z_i|^2.

/// Every row's score, in the order of `rows` (each of the same length d), with c = n.
pub fn rows_leverage(rows: &[&[f32]], lambda: f64) -> Vec<f64> {
    let d = rows.first().map_or(0, |r| r.len());
    let l = cholesky(&ridge_gram(rows, d, lambda), d);
    rows.iter()
        .map(|z| forward_solve(&l, d, z).iter().map(|y| y * y).sum())
        .collect()
}

/// The lower triangle of A = Z^T Z / n + lambda I, row-major d x d.
fn ridge_gram(rows: &[&[f32]], d: usize, lambda: f64) -> Vec<f64> {
    let mut a = vec![0.0f64; d * d];
    for z in rows {
        for i in 0..d {
            for j in 0..=i {
                a[i * d + j] += z[i] as f64 * z[j] as f64;
            }
        }
    }
    let n = rows.len() as f64;
    for i in 0..d {
        for j in 0..=i {
            a[i * d + j] /= n;
        }
        a[i * d + i] += lambda;
    }
    a
}

/// L with L L^T = A, from A's lower triangle.
fn cholesky(a: &[f64], d: usize) -> Vec<f64> {
    let mut l = vec![0.0f64; d * d];
    for j in 0..d {
        let pivot = a[j * d + j] - (0..j).map(|k| l[j * d + k].powi(2)).sum::<f64>();
        assert!(pivot > 0.0, "A is positive definite (pivot {pivot} at {j})");
        l[j * d + j] = pivot.sqrt();
        for i in j + 1..d {
            let s = a[i * d + j] - (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum::<f64>();
            l[i * d + j] = s / l[j * d + j];
        }
    }
    l
}

/// y with L y = z.
fn forward_solve(l: &[f64], d: usize, z: &[f32]) -> Vec<f64> {
    let mut y = vec![0.0f64; d];
    for i in 0..d {
        let s = z[i] as f64 - (0..i).map(|k| l[i * d + k] * y[k]).sum::<f64>();
        y[i] = s / l[i * d + i];
    }
    y
}
