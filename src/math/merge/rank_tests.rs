//! Breadcrumbs (`breadcrumbs`, `breadcrumbs_ties`) against a float64 reference written here from
//! mergekit's definition (`magnitude_outliers`: an ascending sort, the n_bot smallest dropped,
//! the next floor(density · n) kept), and DELLA (`della`, `della_linear`) against its recipe
//! (naive ranks, the DELLA mask v1 recomputed from its documented key), its kept fraction, its
//! rank-dependent chances, its rescaling, and the independence of its bytes from the chunking.

use super::task_tests::{combine_ref, delta_ref, inputs, splitmix_ref, ulp};
use super::tests::{dec, enc, FLOATS};
use super::*;
use crate::math::rng::Rng;

/// One rounding to the dtype (F16's subnormals are 2^-24 apart, below the helper's floor); for
/// F64, the reference's own rounding.
fn tolerance(dtype: FloatDtype, x: f64) -> f64 {
    match dtype {
        FloatDtype::F64 => 1e-13 * (1.0 + x.abs()),
        FloatDtype::F16 => ulp(dtype, x).max(2f64.powi(-24)),
        _ => ulp(dtype, x),
    }
}

fn task(sparsify: Sparsify, consensus: bool, scale: f64, normalize: bool) -> Method {
    Method::TaskVector(TaskVector {
        sparsify,
        consensus,
        scale,
        normalize,
    })
}

/// mergekit's `magnitude_outliers` on one δ in f64: sort ascending by |δ| (equal magnitudes:
/// the higher flat index first, which is codemerge's documented order: descending by |δ|, the
/// lower index first), keep sorted positions n_bot..n_bot + target.
fn breadcrumbs_ref(d: &[f64], density: f64, gamma: f64) -> Vec<f64> {
    if density >= 1.0 {
        return d.to_vec();
    }
    let n = d.len();
    let target = (density * n as f64) as usize;
    let top = (gamma * n as f64) as usize;
    let bot = n.saturating_sub(target + top);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| d[a].abs().total_cmp(&d[b].abs()).then(b.cmp(&a)));
    let mut out = vec![0.0; n];
    for &e in &order[bot..bot + target] {
        out[e] = d[e];
    }
    out
}

fn crumbs_merge_ref(
    dtype: FloatDtype,
    tv: &TaskVector,
    xs: &[Vec<f64>],
    base: &[f64],
    w: &[f64],
) -> Vec<f64> {
    let Sparsify::Breadcrumbs { density, gamma } = tv.sparsify else {
        panic!("breadcrumbs only")
    };
    let ds: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| {
            let d: Vec<f64> = x
                .iter()
                .zip(base)
                .map(|(x, b)| delta_ref(dtype, *x, *b))
                .collect();
            breadcrumbs_ref(&d, density, gamma)
        })
        .collect();
    combine_ref(tv, &ds, base, w)
}

fn merged(
    m: &Method,
    dtype: FloatDtype,
    shape: &[u64],
    xs: &[Vec<u8>],
    w: &[f64],
    base: &[u8],
    chunk: usize,
) -> Vec<u8> {
    let ins: Vec<&[u8]> = xs.iter().map(|x| &x[..]).collect();
    merge_shaped(
        dtype,
        m,
        ("layer.weight", shape),
        &ins,
        w,
        Some(base),
        chunk,
    )
    .unwrap()
}

#[test]
fn breadcrumbs_match_the_float64_reference_in_every_dtype_and_chunking() {
    let mut r = Rng::new(77);
    // (density, gamma): the usual, outliers cut back to leave the density, nothing dropped
    // above (plain top-k), and density 1 (δ as it is).
    let params = [(0.3, 0.05), (0.9, 0.3), (0.5, 0.0), (1.0, 0.1)];
    for dtype in FLOATS {
        for (round, &(density, gamma)) in params.iter().enumerate() {
            for consensus in [false, true] {
                let (k, n) = (1 + round % 3, 900);
                let (xs, base) = inputs(&mut r, k, n);
                let xs: Vec<Vec<f64>> = xs.iter().map(|x| dec(dtype, &enc(dtype, x))).collect();
                let base = dec(dtype, &enc(dtype, &base));
                let w: Vec<f64> = (0..k).map(|i| [0.5, 1.0, 0.25][i]).collect();
                let tv = TaskVector {
                    sparsify: Sparsify::Breadcrumbs { density, gamma },
                    consensus,
                    scale: 0.8,
                    normalize: consensus,
                };
                let want = crumbs_merge_ref(dtype, &tv, &xs, &base, &w);
                let bytes: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
                let b = enc(dtype, &base);
                let m = Method::TaskVector(tv);
                let whole = merged(&m, dtype, &[n as u64], &bytes, &w, &b, n);
                for chunk in [77, 256] {
                    assert_eq!(merged(&m, dtype, &[n as u64], &bytes, &w, &b, chunk), whole);
                }
                for (e, (g, x)) in dec(dtype, &whole).iter().zip(&want).enumerate() {
                    let tol = tolerance(dtype, *x);
                    assert!(
                        (g - x).abs() <= tol,
                        "{dtype:?} {tv:?} element {e}: got {g}, reference {x}"
                    );
                }
            }
        }
    }
}

/// Many equal magnitudes straddle both cuts: the documented order (the lower flat index first
/// among equal |δ|, from the largest down) decides which are kept.
#[test]
fn breadcrumbs_ties_at_both_cuts_go_by_flat_index() {
    let n = 40;
    let base = vec![0.0; n];
    // |δ| takes 4 values, 10 elements each, interleaved.
    let x: Vec<f64> = (0..n).map(|e| [0.5, -0.25, 0.125, 1.0][e % 4]).collect();
    let m = task(
        Sparsify::Breadcrumbs {
            density: 0.5,
            gamma: 0.2,
        },
        false,
        1.0,
        false,
    );
    let dtype = FloatDtype::F32;
    let out = dec(
        dtype,
        &merged(
            &m,
            dtype,
            &[n as u64],
            &[enc(dtype, &x)],
            &[1.0],
            &enc(dtype, &base),
            7,
        ),
    );
    // Descending: ten 1.0 (e = 3, 7, ...), ten 0.5, ten 0.25, ten 0.125. gamma 0.2 drops the
    // top 8 (the 1.0s at e = 3..31); the next 20 kept: the 1.0s at 35, 39, the ten 0.5s and
    // the first eight 0.25s (e = 1, 5, ..., 29).
    let want = breadcrumbs_ref(&x, 0.5, 0.2);
    assert_eq!(out, want);
    let kept: Vec<usize> = (0..n).filter(|&e| out[e] != 0.0).collect();
    assert_eq!(kept.len(), 20);
    assert!(kept.contains(&35) && kept.contains(&39) && !kept.contains(&31));
    assert!(kept.contains(&29) && !kept.contains(&33));
}

/// The DELLA mask v1 of the module docs, written again: the chance of 0-based mean rank `r`
/// in a group of `b`, and the draw of element `e` of input `i`.
fn della_kept_ref(seed: u64, i: usize, tensor: &str, e: u64, p: f64) -> bool {
    let della_seed = Rng::stream(seed, 0xDE11A).next_u64();
    let mut t: u64 = 0xCBF2_9CE4_8422_2325;
    for b in tensor.bytes() {
        t = (t ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    let key = Rng::stream(Rng::stream(della_seed, i as u64).next_u64(), t).next_u64();
    let u = splitmix_ref(key.wrapping_add(e.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
    ((u >> 11) as f64) < (p * 2f64.powi(53)).ceil()
}

/// DELLA on one δ of a [rows, cols] tensor in f64 from the recipe: ranks counted naively per
/// row, the mask recomputed, the L1 rescaling.
fn della_ref(
    d: &[f64],
    cols: usize,
    (density, epsilon, seed): (f64, f64, u64),
    i: usize,
    rescale: bool,
) -> Vec<f64> {
    let mut out = vec![0.0; d.len()];
    for (row, chunk) in d.chunks(cols).enumerate() {
        for (c, v) in chunk.iter().enumerate() {
            let less = chunk.iter().filter(|u| u.abs() < v.abs()).count() as f64;
            let equal = chunk.iter().filter(|u| u.abs() == v.abs()).count() as f64;
            let r = less + (equal - 1.0) / 2.0;
            let p = if cols == 1 {
                density
            } else {
                density - epsilon + 2.0 * epsilon * r / (cols - 1) as f64
            };
            let e = row * cols + c;
            if della_kept_ref(seed, i, "layer.weight", e as u64, p) {
                out[e] = *v;
            }
        }
    }
    let before: f64 = d.iter().map(|v| v.abs()).sum();
    let after: f64 = out.iter().map(|v| v.abs()).sum();
    if rescale && before >= 1e-7 && after >= 1e-7 {
        out.iter_mut().for_each(|v| *v *= before / after);
    }
    out
}

fn della(density: f64, epsilon: f64, rescale: bool, seed: u64) -> Sparsify {
    Sparsify::Della {
        density,
        epsilon,
        rescale,
        seed,
    }
}

#[test]
fn della_matches_its_recipe_in_every_dtype() {
    let mut r = Rng::new(91);
    let (rows, cols) = (6, 150);
    for dtype in FLOATS {
        for (consensus, rescale) in [(false, true), (true, true), (true, false)] {
            let k = 3;
            let (xs, base) = inputs(&mut r, k, rows * cols);
            let xs: Vec<Vec<f64>> = xs.iter().map(|x| dec(dtype, &enc(dtype, x))).collect();
            let base = dec(dtype, &enc(dtype, &base));
            let w = [0.5, 1.0, 0.25];
            let params = (0.4, 0.2, 5);
            let tv = TaskVector {
                sparsify: della(params.0, params.1, rescale, params.2),
                consensus,
                scale: 1.0,
                normalize: consensus,
            };
            let ds: Vec<Vec<f64>> = xs
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    let d: Vec<f64> = x
                        .iter()
                        .zip(&base)
                        .map(|(x, b)| delta_ref(dtype, *x, *b))
                        .collect();
                    della_ref(&d, cols, params, i, rescale)
                })
                .collect();
            let want = combine_ref(&tv, &ds, &base, &w);
            let bytes: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
            let shape = [rows as u64, cols as u64];
            let m = Method::TaskVector(tv);
            let out = merged(&m, dtype, &shape, &bytes, &w, &enc(dtype, &base), 97);
            for (e, (g, x)) in dec(dtype, &out).iter().zip(&want).enumerate() {
                let tol = 2.0 * tolerance(dtype, *x);
                assert!(
                    (g - x).abs() <= tol,
                    "{dtype:?} {consensus} element {e}: got {g}, reference {x}"
                );
            }
        }
    }
}

/// The same request gives the same bytes whatever the chunking; another seed other bytes.
#[test]
fn della_bytes_depend_on_the_seed_and_not_on_the_chunking() {
    let mut r = Rng::new(8);
    let shape = [4u64, 3, 50]; // groups along dim 1 of 3 elements, 50 apart
    let n = 600;
    for dtype in FLOATS {
        let (xs, base) = inputs(&mut r, 2, n);
        let xs: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
        let base = enc(dtype, &base);
        let w = [0.6, 0.4];
        let m = task(della(0.5, 0.3, true, 3), true, 1.0, true);
        let whole = merged(&m, dtype, &shape, &xs, &w, &base, n);
        for chunk in [1, 61, 150, 256] {
            assert_eq!(
                merged(&m, dtype, &shape, &xs, &w, &base, chunk),
                whole,
                "{dtype:?} {chunk}"
            );
        }
        let other = task(della(0.5, 0.3, true, 4), true, 1.0, true);
        assert_ne!(merged(&other, dtype, &shape, &xs, &w, &base, n), whole);
    }
}

/// Over many rows: the kept share is the density, it grows with the rank as the chances do
/// (density ∓ 2/3 epsilon in the bottom and top thirds), and with `rescale` the kept values are
/// multiplied by one factor per tensor that restores the L1 norm.
#[test]
fn della_keeps_the_density_by_rank_and_rescales_to_the_l1_norm() {
    let (rows, cols) = (400, 300);
    let (density, epsilon) = (0.3, 0.15);
    let mut r = Rng::new(12);
    let base = vec![0.0; rows * cols];
    let x: Vec<f64> = (0..rows * cols).map(|_| r.normal() * 0.01).collect();
    let dtype = FloatDtype::F32;
    let x = dec(dtype, &enc(dtype, &x));
    let m = task(della(density, epsilon, true, 21), false, 1.0, false);
    let shape = [rows as u64, cols as u64];
    let out = dec(
        dtype,
        &merged(
            &m,
            dtype,
            &shape,
            &[enc(dtype, &x)],
            &[1.0],
            &enc(dtype, &base),
            4096,
        ),
    );
    let (mut kept, mut low, mut high) = (0usize, 0usize, 0usize);
    let mut factors = Vec::new();
    for (row, o) in x.chunks(cols).zip(out.chunks(cols)) {
        let mut order: Vec<usize> = (0..cols).collect();
        order.sort_by(|&a, &b| row[a].abs().total_cmp(&row[b].abs()));
        for (rank, &c) in order.iter().enumerate() {
            if o[c] != 0.0 {
                kept += 1;
                low += (rank < cols / 3) as usize;
                high += (rank >= cols - cols / 3) as usize;
                factors.push(o[c] / row[c]);
            }
        }
    }
    let total = (rows * cols) as f64;
    let third = (rows * (cols / 3)) as f64;
    // Binomial spreads: sqrt(n p (1 - p)) / n is about 0.0013 overall, 0.002 per third.
    assert!(
        (kept as f64 / total - density).abs() < 0.006,
        "kept {}",
        kept as f64 / total
    );
    assert!((low as f64 / third - (density - 2.0 * epsilon / 3.0)).abs() < 0.01);
    assert!((high as f64 / third - (density + 2.0 * epsilon / 3.0)).abs() < 0.012);
    let f = factors[0];
    assert!(
        factors.iter().all(|g| (g / f - 1.0).abs() < 1e-6),
        "one factor"
    );
    let l1 = |v: &[f64]| v.iter().map(|a| a.abs()).sum::<f64>();
    assert!((l1(&out) / l1(&x) - 1.0).abs() < 1e-5);
    // About 1 / density: the kept values are the larger ones, so a little less.
    assert!(
        f > 1.0 / (density + epsilon) && f < 1.0 / density,
        "factor {f}"
    );
}

#[test]
fn della_refuses_an_epsilon_that_leaves_0_1() {
    for (density, epsilon) in [(0.2, 0.2), (0.9, 0.1), (0.5, -0.1), (0.5, f64::NAN)] {
        assert!(
            check_della(density, epsilon).is_err(),
            "{density} {epsilon}"
        );
    }
    assert!(check_della(0.5, 0.49).is_ok());
    assert!(check_della(1.0, 5.0).is_ok(), "density 1 keeps everything");
}
