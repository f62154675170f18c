//! The geometric merges against references written here from mergekit's definitions, on the
//! element vectors themselves in f64 (norms and dots summed over the elements, `karcher`
//! iterated over the vectors), not through the Gram matrix and coefficients the server uses.

use super::super::tests::{dec, enc};
use super::*;
use crate::math::rng::Rng;

mod columns;
mod row_order;

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}
fn dotv(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
fn axpy(out: &mut [f64], c: f64, v: &[f64]) {
    for (o, x) in out.iter_mut().zip(v) {
        *o += c * x;
    }
}
fn minus(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}
fn plus(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// mergekit's slerp(t, v0, v1).
fn ref_slerp(t: f64, v0: &[f64], v1: &[f64]) -> Vec<f64> {
    let unit = |v: &[f64]| {
        let n = norm(v);
        let n = if n > 1e-8 { n } else { 1.0 };
        v.iter().map(|x| x / n).collect::<Vec<f64>>()
    };
    let d = dotv(&unit(v0), &unit(v1)).clamp(-1.0, 1.0);
    let (a, b) = if d.abs() > 0.9995 {
        (1.0 - t, t)
    } else {
        let th = d.acos();
        (((1.0 - t) * th).sin() / th.sin(), (t * th).sin() / th.sin())
    };
    v0.iter().zip(v1).map(|(x, y)| a * x + b * y).collect()
}

/// mergekit's nuslerp(t, v0, v1) with flatten.
fn ref_nuslerp(t: f64, v0: &[f64], v1: &[f64]) -> Vec<f64> {
    let unit = |v: &[f64]| {
        let n = norm(v).max(1e-7);
        v.iter().map(|x| x / n).collect::<Vec<f64>>()
    };
    let c = dotv(&unit(v0), &unit(v1)).clamp(-1.0, 1.0);
    if 1.0 - c * c <= 1e-16 {
        return v0
            .iter()
            .zip(v1)
            .map(|(x, y)| (1.0 - t) * x + t * y)
            .collect();
    }
    let th = c.acos();
    v0.iter()
        .zip(v1)
        .map(|(x, y)| (((1.0 - t) * th).sin() * x + (t * th).sin() * y) / th.sin())
        .collect()
}

fn ref_multislerp(w: &[f64], ys: &[Vec<f64>]) -> Vec<f64> {
    let eps = 1e-8;
    let n = ys[0].len();
    let norms: Vec<f64> = ys.iter().map(|y| norm(y)).collect();
    let units: Vec<Vec<f64>> = ys
        .iter()
        .zip(&norms)
        .map(|(y, nn)| y.iter().map(|x| x / (nn + eps)).collect())
        .collect();
    let mut mean = vec![0.0; n];
    for (u, wi) in units.iter().zip(w) {
        axpy(&mut mean, *wi, u);
    }
    let mn = norm(&mean);
    if mn < eps {
        let mut out = vec![0.0; n];
        for (y, wi) in ys.iter().zip(w) {
            axpy(&mut out, *wi, y);
        }
        return out;
    }
    let mean: Vec<f64> = mean.iter().map(|m| m / mn).collect();
    let mut tangent = vec![0.0; n];
    for (u, wi) in units.iter().zip(w) {
        let d = dotv(u, &mean);
        let tv: Vec<f64> = u.iter().zip(&mean).map(|(x, m)| x - d * m).collect();
        axpy(&mut tangent, *wi, &tv);
    }
    let tn = norm(&tangent) + eps;
    let avg: f64 = norms.iter().zip(w).map(|(a, b)| a * b).sum();
    mean.iter()
        .zip(&tangent)
        .map(|(m, t)| avg * (m * tn.cos() + t * tn.sin() / tn))
        .collect()
}

fn ref_karcher(w: &[f64], xs: &[Vec<f64>], max_iter: u32, tol: f64) -> Vec<f64> {
    let n = xs[0].len();
    if xs.len() == 1 {
        return xs[0].clone();
    }
    let norms: Vec<f64> = xs.iter().map(|x| norm(x)).collect();
    let units: Vec<Vec<f64>> = xs
        .iter()
        .zip(&norms)
        .map(|(x, &nn)| {
            if nn == 0.0 {
                vec![0.0; n]
            } else {
                x.iter().map(|v| v / nn).collect()
            }
        })
        .collect();
    let valid: Vec<usize> = (0..xs.len()).filter(|&i| norms[i] > tol).collect();
    if valid.is_empty() {
        return vec![0.0; n];
    }
    let asum: f64 = valid.iter().map(|&i| w[i]).sum();
    let mut mean = vec![0.0; n];
    for &i in &valid {
        axpy(&mut mean, w[i] / asum, &units[i]);
    }
    let mn = norm(&mean);
    mean = if mn < tol {
        units[valid[0]].clone()
    } else {
        mean.iter().map(|m| m / mn).collect()
    };
    for _ in 0..max_iter {
        let mut tangent = vec![0.0; n];
        for &i in &valid {
            let d = dotv(&mean, &units[i]).clamp(-1.0, 1.0);
            let th = d.acos();
            if th < tol {
                continue;
            }
            let f = w[i] / asum * th / th.sin();
            let tv: Vec<f64> = units[i].iter().zip(&mean).map(|(u, m)| u - d * m).collect();
            axpy(&mut tangent, f, &tv);
        }
        let tn = norm(&tangent);
        if tn < tol {
            break;
        }
        mean = mean
            .iter()
            .zip(&tangent)
            .map(|(m, t)| tn.cos() * m + tn.sin() * t / tn)
            .collect();
        let un = norm(&mean);
        if un > tol {
            mean.iter_mut().for_each(|m| *m /= un);
        }
    }
    let scale: f64 = norms.iter().zip(w).map(|(a, b)| a * b).sum();
    mean.iter().map(|m| scale * m).collect()
}

fn ref_model_stock(w: &[f64], base: &[f64], xs: &[Vec<f64>]) -> Vec<f64> {
    let ds: Vec<Vec<f64>> = xs.iter().map(|x| minus(x, base)).collect();
    let k = xs.len();
    let mut cos = Vec::new();
    for i in 0..k {
        for j in i + 1..k {
            let np = (norm(&ds[i]) * norm(&ds[j])).max(1e-6);
            cos.push((dotv(&ds[i], &ds[j]) / np).clamp(-1.0, 1.0));
        }
    }
    let c = cos.iter().sum::<f64>() / cos.len() as f64;
    let den = 1.0 + (k as f64 - 1.0) * c;
    let t = if den.abs() < 1e-6 {
        0.0
    } else {
        k as f64 * c / den
    };
    let mut avg = vec![0.0; base.len()];
    for (x, wi) in xs.iter().zip(w) {
        axpy(&mut avg, *wi, x);
    }
    avg.iter()
        .zip(base)
        .map(|(a, b)| t * a + (1.0 - t) * b)
        .collect()
}

/// Runs `g` on f64 vectors stored as `dtype` (values rounded to it first), in pieces of
/// `chunk` elements; returns (rounded inputs, rounded base, output).
fn run(
    dtype: FloatDtype,
    g: Geometric,
    w: &[f64],
    xs: &[Vec<f64>],
    base: Option<&[f64]>,
    chunk: usize,
) -> (Vec<Vec<f64>>, Option<Vec<f64>>, Vec<f64>) {
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
    let bb = base.map(|b| enc(dtype, b));
    let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
    let out = merge_tensor(dtype, &g, &ins, w, bb.as_deref(), chunk).unwrap();
    let rounded = xb.iter().map(|x| dec(dtype, x)).collect();
    (rounded, bb.map(|b| dec(dtype, &b)), dec(dtype, &out))
}

/// |got − exact| ≤ 1e-6 (max |input| + |exact|), the spec's F32/F64 tolerance.
fn assert_within(got: &[f64], exact: &[f64], inputs: &[&[f64]], what: &str) {
    let max_in = inputs
        .iter()
        .flat_map(|v| v.iter())
        .fold(0.0f64, |m, x| m.max(x.abs()));
    assert_eq!(got.len(), exact.len());
    for (e, (g, x)) in got.iter().zip(exact).enumerate() {
        assert!(
            (g - x).abs() <= 1e-6 * (max_in + x.abs()),
            "{what}: element {e}: {g} vs exact {x}"
        );
    }
}

fn random(seed: u64, n: usize, sd: f64) -> Vec<f64> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.normal() * sd).collect()
}

/// A base and K fine-tunes of it: base + a shared direction + each one's own.
fn family(k: usize, n: usize) -> (Vec<f64>, Vec<Vec<f64>>) {
    let base = random(1, n, 1.0);
    let shared = random(2, n, 0.05);
    let xs = (0..k)
        .map(|i| {
            let own = random(10 + i as u64, n, 0.05);
            base.iter()
                .zip(&shared)
                .zip(&own)
                .map(|((b, s), o)| b + s + o)
                .collect()
        })
        .collect();
    (base, xs)
}

const N: usize = 3001;

#[test]
fn slerp_matches_mergekits_definition() {
    let (base, xs) = family(1, N);
    for dtype in [FloatDtype::F32, FloatDtype::F64] {
        for t in [0.0, 0.3, 0.5, 1.0] {
            let (x, b, out) = run(dtype, Geometric::Slerp { t }, &[1.0], &xs, Some(&base), 500);
            let b = b.unwrap();
            assert_within(&out, &ref_slerp(t, &b, &x[0]), &[&b, &x[0]], "slerp");
        }
    }
    // Unrelated vectors are far from colinear: the spherical branch.
    let (a, c) = (random(3, N, 1.0), random(4, N, 1.0));
    let (x, b, out) = run(
        FloatDtype::F32,
        Geometric::Slerp { t: 0.25 },
        &[1.0],
        &[c],
        Some(&a),
        64,
    );
    let (b, x) = (b.unwrap(), &x[0]);
    assert_within(&out, &ref_slerp(0.25, &b, x), &[&b, x], "slerp, far apart");
    let lerp: Vec<f64> = b.iter().zip(x).map(|(p, q)| 0.75 * p + 0.25 * q).collect();
    assert!(out.iter().zip(&lerp).any(|(o, l)| (o - l).abs() > 1e-3));
}

#[test]
fn slerp_falls_back_to_lerp_when_colinear_and_handles_zero_norms() {
    let a = random(5, N, 1.0);
    let lerp = |t: f64, p: &[f64], q: &[f64]| -> Vec<f64> {
        p.iter()
            .zip(q)
            .map(|(x, y)| (1.0 - t) * x + t * y)
            .collect()
    };
    // Parallel (dot 1), antiparallel (dot −1) and nearly parallel (dot just above 0.9995).
    let twice: Vec<f64> = a.iter().map(|x| 2.0 * x).collect();
    let opposite: Vec<f64> = a.iter().map(|x| -x).collect();
    let noise = random(6, N, 0.01);
    let near = plus(&a, &noise);
    assert!(dotv(&a, &near) / (norm(&a) * norm(&near)) > 0.9995);
    for other in [twice, opposite, near] {
        let g = Geometric::Slerp { t: 0.4 };
        let (x, b, out) = run(FloatDtype::F64, g, &[1.0], &[other], Some(&a), 100);
        let b = b.unwrap();
        assert_within(&out, &lerp(0.4, &b, &x[0]), &[&b, &x[0]], "colinear slerp");
    }
    // A zero base: its norm counts as 1, the dot is 0, θ = π/2.
    let zero = vec![0.0; N];
    let g = Geometric::Slerp { t: 0.4 };
    let (x, _, out) = run(
        FloatDtype::F64,
        g,
        &[1.0],
        std::slice::from_ref(&a),
        Some(&zero),
        100,
    );
    let s = (0.4 * std::f64::consts::FRAC_PI_2).sin();
    let exact: Vec<f64> = x[0].iter().map(|v| s * v).collect();
    assert_within(&out, &exact, &[&x[0]], "slerp from zero");
    assert_within(
        &out,
        &ref_slerp(0.4, &zero, &x[0]),
        &[&x[0]],
        "slerp from zero (ref)",
    );
}

#[test]
fn nuslerp_matches_on_inputs_and_on_deltas() {
    let (base, xs) = family(2, N);
    let w = [0.7, 0.3];
    for dtype in [FloatDtype::F32, FloatDtype::F64] {
        let g = Geometric::Nuslerp { on_base: false };
        let (x, _, out) = run(dtype, g, &w, &xs, None, 777);
        let exact = ref_nuslerp(0.3, &x[0], &x[1]);
        assert_within(&out, &exact, &[&x[0], &x[1]], "nuslerp");
        let g = Geometric::Nuslerp { on_base: true };
        let (x, b, out) = run(dtype, g, &w, &xs, Some(&base), 777);
        let b = b.unwrap();
        let exact = plus(&b, &ref_nuslerp(0.3, &minus(&x[0], &b), &minus(&x[1], &b)));
        assert_within(&out, &exact, &[&x[0], &x[1], &b], "nuslerp on deltas");
    }
    // Colinear deltas: the linear combination.
    let d: Vec<f64> = random(7, N, 0.1);
    let x1 = plus(&base, &d);
    let x2: Vec<f64> = base.iter().zip(&d).map(|(b, d)| b - 3.0 * d).collect();
    let g = Geometric::Nuslerp { on_base: true };
    let (x, b, out) = run(FloatDtype::F64, g, &w, &[x1, x2], Some(&base), 50);
    let b = b.unwrap();
    let exact: Vec<f64> = (0..N)
        .map(|e| b[e] + 0.7 * (x[0][e] - b[e]) + 0.3 * (x[1][e] - b[e]))
        .collect();
    assert_within(&out, &exact, &[&x[0], &x[1], &b], "colinear nuslerp");
}

#[test]
fn multislerp_matches_for_several_inputs_and_falls_back_when_the_mean_vanishes() {
    let (base, xs) = family(4, N);
    let w = [0.4, 0.3, 0.2, 0.1];
    for dtype in [FloatDtype::F32, FloatDtype::F64] {
        let (x, _, out) = run(
            dtype,
            Geometric::Multislerp {
                on_base: false,
                normalize: true,
            },
            &w,
            &xs,
            None,
            300,
        );
        let r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
        assert_within(&out, &ref_multislerp(&w, &x), &r, "multislerp");
        let g = Geometric::Multislerp {
            on_base: true,
            normalize: true,
        };
        let (x, b, out) = run(dtype, g, &w, &xs, Some(&base), 300);
        let b = b.unwrap();
        let ds: Vec<Vec<f64>> = x.iter().map(|v| minus(v, &b)).collect();
        let mut r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
        r.push(&b);
        assert_within(
            &out,
            &plus(&b, &ref_multislerp(&w, &ds)),
            &r,
            "multislerp on deltas",
        );
    }
    // One input is itself, bit for bit.
    let (_, _, out) = run(
        FloatDtype::F32,
        Geometric::Multislerp {
            on_base: true,
            normalize: true,
        },
        &[1.0],
        &xs[..1],
        Some(&base),
        10,
    );
    assert_eq!(out, dec(FloatDtype::F32, &enc(FloatDtype::F32, &xs[0])));
    // Antipodal inputs with equal weights: the mean is 0, the result the weighted sum (0).
    let a = random(8, N, 1.0);
    let na: Vec<f64> = a.iter().map(|v| -v).collect();
    let (_, _, out) = run(
        FloatDtype::F64,
        Geometric::Multislerp {
            on_base: false,
            normalize: true,
        },
        &[0.5, 0.5],
        &[a, na],
        None,
        64,
    );
    assert!(out.iter().all(|v| *v == 0.0));
}

#[test]
fn karcher_in_coefficient_space_is_the_iteration_over_the_tensors() {
    let (_, xs) = family(3, N);
    let w = [0.5, 0.3, 0.2];
    for (max_iter, tol) in [(1, 1e-5), (3, 1e-5), (10, 1e-5), (100, 1e-12)] {
        for dtype in [FloatDtype::F32, FloatDtype::F64] {
            let g = Geometric::Karcher { max_iter, tol };
            let (x, _, out) = run(dtype, g, &w, &xs, None, 1000);
            let r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
            assert_within(&out, &ref_karcher(&w, &x, max_iter, tol), &r, "karcher");
        }
    }
    // Spread-out inputs take several iterations to converge.
    let ys: Vec<Vec<f64>> = (0..3).map(|i| random(20 + i, N, 1.0)).collect();
    let g = Geometric::Karcher {
        max_iter: 50,
        tol: 1e-9,
    };
    let (x, _, out) = run(FloatDtype::F64, g, &w, &ys, None, 256);
    let r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
    assert_within(&out, &ref_karcher(&w, &x, 50, 1e-9), &r, "karcher, spread");
    assert!(out
        .iter()
        .zip(&ref_karcher(&w, &x, 1, 1e-9))
        .any(|(a, b)| (a - b).abs() > 1e-4));
    // A zero input is left out of the mean (its weight still scales by its norm, 0); all zero
    // gives zeros.
    let zero = vec![0.0; N];
    let with_zero = vec![ys[0].clone(), zero.clone(), ys[1].clone()];
    let (x, _, out) = run(
        FloatDtype::F64,
        Geometric::Karcher {
            max_iter: 10,
            tol: 1e-5,
        },
        &w,
        &with_zero,
        None,
        256,
    );
    let r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
    assert_within(
        &out,
        &ref_karcher(&w, &x, 10, 1e-5),
        &r,
        "karcher with a zero input",
    );
    let zeros = vec![zero.clone(), zero.clone()];
    let (_, _, out) = run(
        FloatDtype::F32,
        Geometric::Karcher {
            max_iter: 10,
            tol: 1e-5,
        },
        &[0.5, 0.5],
        &zeros,
        None,
        256,
    );
    assert!(out.iter().all(|v| *v == 0.0));
}

#[test]
fn model_stock_matches_and_keeps_the_base_at_its_singularity() {
    let (base, xs) = family(3, N);
    let w = [0.5, 0.3, 0.2];
    for dtype in [FloatDtype::F32, FloatDtype::F64] {
        let (x, b, out) = run(dtype, Geometric::ModelStock, &w, &xs, Some(&base), 999);
        let b = b.unwrap();
        let mut r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
        r.push(&b);
        assert_within(&out, &ref_model_stock(&w, &b, &x), &r, "model_stock");
    }
    // Two opposite deltas: cos = −1, 1 + (K − 1) cos = 0: the base. Unchanged inputs (δ = 0):
    // cos = 0, t = 0: the base too.
    let d = random(9, N, 0.1);
    let pair = vec![plus(&base, &d), minus(&base, &d)];
    let same = vec![base.clone(), base.clone()];
    for xs in [pair, same] {
        let (_, b, out) = run(
            FloatDtype::F64,
            Geometric::ModelStock,
            &[0.5, 0.5],
            &xs,
            Some(&base),
            128,
        );
        assert_eq!(out, b.unwrap());
    }
}

#[test]
fn results_do_not_depend_on_the_chunking() {
    let (base, xs) = family(3, N);
    let w = [0.5, 0.3, 0.2];
    let methods = [
        Geometric::ModelStock,
        Geometric::Multislerp {
            on_base: true,
            normalize: true,
        },
        Geometric::Karcher {
            max_iter: 10,
            tol: 1e-5,
        },
    ];
    for dtype in [FloatDtype::F32, FloatDtype::BF16, FloatDtype::F64] {
        for g in methods {
            let (_, _, whole) = run(dtype, g, &w, &xs, Some(&base), N);
            for chunk in [1, 7, 256, 1000] {
                let (_, _, split) = run(dtype, g, &w, &xs, Some(&base), chunk);
                assert_eq!(split, whole, "{g:?} {dtype:?} in pieces of {chunk}");
            }
        }
    }
}

#[test]
fn bf16_results_are_the_exact_value_rounded_within_one_unit() {
    let (base, xs) = family(1, N);
    let (x, b, out) = run(
        FloatDtype::BF16,
        Geometric::Slerp { t: 0.3 },
        &[1.0],
        &xs,
        Some(&base),
        333,
    );
    let exact = ref_slerp(0.3, &b.unwrap(), &x[0]);
    for (o, e) in out.iter().zip(&exact) {
        let ulp = f64::from(half::bf16::from_f64(*e).to_f32()).abs() * 2f64.powi(-7);
        assert!((o - e).abs() <= ulp.max(1e-38), "{o} vs {e}");
    }
}

#[test]
fn wrong_input_counts_and_karcher_parameters_are_refused() {
    let gram = vec![1.0; 9];
    assert!(Geometric::Slerp { t: 0.5 }
        .coefficients(&gram, &[0.5, 0.5])
        .is_err());
    assert!(Geometric::Nuslerp { on_base: false }
        .coefficients(&gram, &[0.2, 0.3, 0.5])
        .is_err());
    assert!(Geometric::ModelStock.coefficients(&[1.0], &[1.0]).is_err());
    let two = vec![1.0; 4];
    assert!(Geometric::Karcher {
        max_iter: 0,
        tol: 1e-5
    }
    .coefficients(&two, &[0.5, 0.5])
    .is_err());
    assert!(Geometric::Karcher {
        max_iter: 5,
        tol: 0.0
    }
    .coefficients(&two, &[0.5, 0.5])
    .is_err());
    assert!(Geometric::ModelStock
        .coefficients(&[f64::INFINITY, 0.0, 0.0, 1.0], &[0.5, 0.5])
        .is_err());
}

/// mergekit's filter-wise model_stock: `ref_model_stock` on each row of `row` elements.
fn ref_model_stock_rows(w: &[f64], base: &[f64], xs: &[Vec<f64>], row: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(base.len());
    for r in (0..base.len()).step_by(row) {
        let end = (r + row).min(base.len());
        let xr: Vec<Vec<f64>> = xs.iter().map(|x| x[r..end].to_vec()).collect();
        out.extend(ref_model_stock(w, &base[r..end], &xr));
    }
    out
}

fn run_rows(
    dtype: FloatDtype,
    shape: &[u64],
    w: &[f64],
    xs: &[Vec<f64>],
    base: &[f64],
    chunk: usize,
) -> (Vec<Vec<f64>>, Vec<f64>, Vec<f64>) {
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
    let bb = enc(dtype, base);
    let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
    let g = Geometric::ModelStockRows;
    let out = merge_rows(dtype, &g, shape, &ins, w, Some(&bb), chunk).unwrap();
    let rounded = xb.iter().map(|x| dec(dtype, x)).collect();
    (rounded, dec(dtype, &bb), dec(dtype, &out))
}

#[test]
fn filter_wise_model_stock_has_a_t_per_row_of_the_last_dimension_whatever_the_chunking() {
    let (rows, cols) = (23usize, 131usize);
    let (base, mut xs) = family(3, rows * cols);
    // Row 4: the first two deltas opposite, the third zero: cos = (−1 + 0 + 0) / 3, so
    // t = 3 cos / (1 + 2 cos) = −3, a row far from the others' t.
    // Row 7: every delta zero: t = 0, the base.
    for e in 7 * cols..8 * cols {
        xs.iter_mut().for_each(|x| x[e] = base[e]);
    }
    for e in 4 * cols..5 * cols {
        let d = xs[0][e] - base[e];
        xs[1][e] = base[e] - d;
        xs[2][e] = base[e];
    }
    let w = [0.5, 0.3, 0.2];
    let shape = [rows as u64, cols as u64];
    for dtype in [FloatDtype::F32, FloatDtype::F64] {
        for chunk in [rows * cols, 1000, 131, 97] {
            let (x, b, out) = run_rows(dtype, &shape, &w, &xs, &base, chunk);
            let mut r: Vec<&[f64]> = x.iter().map(|v| v.as_slice()).collect();
            r.push(&b);
            let exact = ref_model_stock_rows(&w, &b, &x, cols);
            assert_within(&out, &exact, &r, &format!("{dtype:?} chunk {chunk}"));
            assert_eq!(&out[7 * cols..8 * cols], &b[7 * cols..8 * cols]);
        }
    }
    // A 1-D tensor is one row: the per-tensor model_stock.
    let (base, xs) = family(3, N);
    let (x, b, out) = run_rows(FloatDtype::F64, &[N as u64], &w, &xs, &base, 500);
    assert_within(&out, &ref_model_stock(&w, &b, &x), &[&b], "1-D");
    // Rows are the last dimension: a [2, 3, 5] tensor has 6 rows of 5.
    assert_eq!(row_len(&[2, 3, 5]), 5);
    assert_eq!(row_len(&[7]), 7);
    assert_eq!(row_len(&[]), 1);
}

#[test]
fn nuslerp_without_flatten_slerps_each_row_on_inputs_and_on_deltas() {
    let (rows, cols) = (17usize, 59usize);
    let (base, mut xs) = family(2, rows * cols);
    // Row 3: the second entry a multiple of the first (colinear: the linear branch).
    let (first, second) = xs.split_at_mut(1);
    let row3 = 3 * cols..4 * cols;
    for (y, x) in second[0][row3.clone()].iter_mut().zip(&first[0][row3]) {
        *y = 2.0 * x;
    }
    let w = [0.25, 0.75];
    let shape = [rows as u64, cols as u64];
    for on_base in [false, true] {
        let g = Geometric::NuslerpRows { on_base };
        for dtype in [FloatDtype::F32, FloatDtype::F64] {
            for chunk in [rows * cols, 100, 59, 31] {
                let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
                let bb = enc(dtype, &base);
                let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
                let b = on_base.then_some(&bb[..]);
                let out = dec(
                    dtype,
                    &merge_rows(dtype, &g, &shape, &ins, &w, b, chunk).unwrap(),
                );
                let x: Vec<Vec<f64>> = xb.iter().map(|x| dec(dtype, x)).collect();
                let b = dec(dtype, &bb);
                let mut exact = Vec::new();
                for r in 0..rows {
                    let span = r * cols..(r + 1) * cols;
                    let (y0, y1) = (&x[0][span.clone()], &x[1][span.clone()]);
                    if on_base {
                        let bs = &b[span.clone()];
                        let s = ref_nuslerp(0.75, &minus(y0, bs), &minus(y1, bs));
                        exact.extend(plus(&s, bs));
                    } else {
                        exact.extend(ref_nuslerp(0.75, y0, y1));
                    }
                }
                let what = format!("{dtype:?} on_base {on_base} chunk {chunk}");
                assert_within(&out, &exact, &[&x[0], &x[1], &b], &what);
            }
        }
    }
    // Without a base on inputs, none is needed; on deltas it is.
    let g = Geometric::NuslerpRows { on_base: true };
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(FloatDtype::F32, x)).collect();
    let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
    let err = merge_rows(FloatDtype::F32, &g, &shape, &ins, &w, None, 100).unwrap_err();
    assert!(matches!(err, MathError::MissingBase), "{err}");
}
