//! SCE against a float64 reference written here from mergekit's definition (`sce_merge`,
//! `sce_mask`, `sce_weight` and the "sum" sign consensus): a full sort of the variances, the
//! weights from the means of the selected squares, the election and the clamped division.

use super::sce::sce_cut;
use super::task_tests::{delta_ref, inputs, ulp};
use super::tests::{dec, enc, FLOATS};
use super::*;
use crate::math::rng::Rng;

/// One rounding to the dtype (F16's subnormals are 2^-24 apart); for F64, a few of the
/// reference's own roundings.
fn tolerance(dtype: FloatDtype, x: f64) -> f64 {
    match dtype {
        FloatDtype::F64 => 1e-13 * (1.0 + x.abs()),
        FloatDtype::F16 => ulp(dtype, x).max(2f64.powi(-24)),
        _ => ulp(dtype, x),
    }
}

/// The population variance of `d` in f64, as the documented key: rounded to f32 except for
/// F64.
fn variance_ref(dtype: FloatDtype, d: &[f64]) -> f64 {
    let k = d.len() as f64;
    let mean = d.iter().sum::<f64>() / k;
    let v = d.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / k;
    match dtype {
        FloatDtype::F64 => v,
        _ => v as f32 as f64,
    }
}

/// mergekit's SCE on stored values (decoded to f64), element by element.
fn sce_ref(dtype: FloatDtype, topk: f64, xs: &[Vec<f64>], base: &[f64]) -> Vec<f64> {
    let (k, n) = (xs.len(), base.len());
    let mut ds: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| {
            x.iter()
                .zip(base)
                .map(|(x, b)| delta_ref(dtype, *x, *b))
                .collect()
        })
        .collect();
    if topk < 1.0 {
        let var: Vec<f64> = (0..n)
            .map(|e| variance_ref(dtype, &ds.iter().map(|d| d[e]).collect::<Vec<_>>()))
            .collect();
        let nonzero = var.iter().filter(|v| **v != 0.0).count();
        let keep = (nonzero as f64 * topk) as usize;
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| var[b].total_cmp(&var[a]).then(a.cmp(&b)));
        let mut mask = vec![false; n];
        for &e in &order[..keep] {
            mask[e] = true;
        }
        for d in ds.iter_mut() {
            for (x, m) in d.iter_mut().zip(&mask) {
                if !m {
                    *x = 0.0;
                }
            }
        }
    }
    let means: Vec<f64> = ds
        .iter()
        .map(|d| d.iter().map(|x| x * x).sum::<f64>() / n as f64)
        .collect();
    let total: f64 = means.iter().sum();
    let w: Vec<f64> = if total.abs() < 1e-6 {
        vec![1.0 / k as f64; k]
    } else {
        means.iter().map(|m| m / total).collect()
    };
    (0..n)
        .map(|e| {
            let sum: f64 = ds.iter().map(|d| d[e]).sum();
            let sign = if sum >= 0.0 { 1.0 } else { -1.0 };
            let (mut num, mut den) = (0.0, 0.0);
            for (d, w) in ds.iter().zip(&w) {
                if d[e] != 0.0 && d[e].signum() == sign {
                    num += w * d[e];
                    den += w;
                }
            }
            base[e] + num / f64::max(den, 1e-6)
        })
        .collect()
}

fn sce(dtype: FloatDtype, topk: f64, xs: &[Vec<u8>], base: &[u8], chunk: usize) -> Vec<u8> {
    let ins: Vec<&[u8]> = xs.iter().map(|x| &x[..]).collect();
    let w = vec![1.0 / xs.len() as f64; xs.len()];
    let m = Method::Sce { select_topk: topk };
    merge_tensor(dtype, &m, "layer.weight", &ins, &w, Some(base), chunk).unwrap()
}

fn check_against_ref(dtype: FloatDtype, topk: f64, xs: &[Vec<f64>], base: &[f64], chunk: usize) {
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
    let bb = enc(dtype, base);
    let stored: Vec<Vec<f64>> = xb.iter().map(|x| dec(dtype, x)).collect();
    let want = sce_ref(dtype, topk, &stored, &dec(dtype, &bb));
    let got = dec(dtype, &sce(dtype, topk, &xb, &bb, chunk));
    for (e, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (g - w).abs() <= tolerance(dtype, *w),
            "{dtype:?} topk {topk} K {} chunk {chunk}: element {e} is {g}, reference {w}",
            xs.len()
        );
    }
}

#[test]
fn sce_matches_a_float64_reference_in_every_dtype_share_and_chunking() {
    let mut r = Rng::new(18);
    for dtype in FLOATS {
        for k in [1, 2, 3, 5] {
            let (xs, base) = inputs(&mut r, k, 1000);
            for topk in [1.0, 0.7, 0.3, 0.1, 0.01] {
                for chunk in [1000, 256, 37] {
                    check_against_ref(dtype, topk, &xs, &base, chunk);
                }
            }
        }
    }
}

#[test]
fn equal_variances_at_the_cut_go_to_the_lower_flat_index_whatever_the_chunking() {
    // Deltas of a few small integers: many elements share each variance.
    let mut r = Rng::new(7);
    let n = 600;
    let base: Vec<f64> = (0..n).map(|e| (e % 5) as f64).collect();
    let xs: Vec<Vec<f64>> = (0..3)
        .map(|_| base.iter().map(|b| b + r.below(4) as f64 - 1.0).collect())
        .collect();
    for dtype in FLOATS {
        for topk in [0.5, 0.25, 0.9] {
            let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
            let bb = enc(dtype, &base);
            let whole = sce(dtype, topk, &xb, &bb, n);
            for chunk in [1, 13, 256] {
                assert_eq!(
                    sce(dtype, topk, &xb, &bb, chunk),
                    whole,
                    "{dtype:?} chunk {chunk}"
                );
            }
            check_against_ref(dtype, topk, &xs, &base, 13);
        }
    }
}

#[test]
fn zero_variance_shifts_are_merged_with_select_topk_1_and_never_selected_below_it() {
    // Every input moves elements 0..4 by the same 0.5 (variance 0) and element 4 apart.
    let base = vec![1.0; 8];
    let mut xs = vec![vec![1.5; 8]; 3];
    for x in xs.iter_mut() {
        x[4..].fill(1.0);
    }
    xs[0][4] = 2.0;
    xs[1][4] = 3.0;
    let dtype = FloatDtype::F32;
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
    let bb = enc(dtype, &base);
    let all = dec(dtype, &sce(dtype, 1.0, &xb, &bb, 8));
    assert_eq!(&all[..4], &[1.5; 4]);
    // Element 4: deltas 1, 2, 0; mean squares 2/8, 5/8 and 1/8 (weights 1/4, 5/8, 1/8); the
    // third's 0 is erased: (1/4 · 1 + 5/8 · 2) / (1/4 + 5/8) = 12/7.
    assert!((all[4] - (1.0 + 12.0 / 7.0)).abs() < 1e-6, "{}", all[4]);
    // One non-zero variance (element 4), so any share below 1 keeps floor(share) = 0 of it.
    let some = dec(dtype, &sce(dtype, 0.99, &xb, &bb, 8));
    assert_eq!(some, base);
}

#[test]
fn tiny_task_vectors_are_weighed_equally_and_a_tiny_agreeing_weight_is_clamped() {
    let dtype = FloatDtype::F64;
    let n = 64;
    let base = vec![0.0; n];
    // Mean squares 1e-8 and 4e-8: their sum is under 1e-6, so the weights are 1/2 each.
    let xs = [vec![1e-4; n], vec![-2e-4; n]];
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
    let out = dec(dtype, &sce(dtype, 1.0, &xb, &enc(dtype, &base), n));
    // Sum -1e-4 elects minus: only -2e-4 agrees, weight 1/2: (-1e-4) / (1/2) = -2e-4.
    assert!(out.iter().all(|v| (v + 2e-4).abs() < 1e-18), "{out:?}");
    // Input 1 of weight about 1, input 2 non-zero at one element only where input 1 is 0:
    // w_2 = (1e-8 / 64) / (63/64 + 1e-8 / 64), and the result there w_2 · 1e-4 / 1e-6.
    let mut a = vec![1.0; n];
    a[5] = 0.0;
    let mut b = vec![0.0; n];
    b[5] = 1e-4;
    let xb = vec![enc(dtype, &a), enc(dtype, &b)];
    let out = dec(dtype, &sce(dtype, 1.0, &xb, &enc(dtype, &base), 7));
    let w2 = (1e-8 / 64.0) / (63.0 / 64.0 + 1e-8 / 64.0);
    assert!((out[5] - w2 * 1e-4 / 1e-6).abs() < 1e-20, "{}", out[5]);
    assert_eq!(out[0], 1.0);
}

#[test]
fn select_topk_outside_0_1_is_refused_by_name() {
    let dtype = FloatDtype::F32;
    let x = enc(dtype, &[1.0, 2.0]);
    let b = enc(dtype, &[0.0, 0.0]);
    for topk in [0.0, -0.5, 1.5, f64::NAN] {
        let m = Method::Sce { select_topk: topk };
        let err = merge_tensor(dtype, &m, "t", &[&x, &x], &[0.5, 0.5], Some(&b), 2).unwrap_err();
        assert!(
            matches!(
                err,
                MathError::InvalidParameter {
                    name: "select_topk",
                    ..
                }
            ),
            "{topk}: {err}"
        );
    }
    let m = Method::Sce { select_topk: 0.5 };
    let err = merge_tensor(dtype, &m, "t", &[&x], &[1.0], None, 2).unwrap_err();
    assert!(matches!(err, MathError::MissingBase), "{err}");
}

/// Each chunk's state, in order, from a cut and its chunks' counts of
/// keys equal to it.
fn states_of(cut: &TrimCut, equal: &[u64]) -> Vec<TrimState> {
    let mut before = 0;
    equal
        .iter()
        .map(|&n| {
            let s = cut.state(before);
            before += n;
            s
        })
        .collect()
}

#[test]
fn a_band_pass_over_the_variance_keys_gives_the_radix_cut_or_says_it_missed() {
    // Deltas of a few small integers: many equal variances, so cuts split runs of equal keys.
    let mut r = Rng::new(11);
    let n = 3000;
    let base: Vec<f64> = (0..n).map(|e| (e % 5) as f64).collect();
    let xs: Vec<Vec<f64>> = (0..3)
        .map(|_| base.iter().map(|b| b + r.below(5) as f64 - 2.0).collect())
        .collect();
    let (mut found, mut missed) = (0, 0);
    for dtype in FLOATS {
        let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
        let ins: Vec<&[u8]> = xb.iter().map(|x| &x[..]).collect();
        let bb = enc(dtype, &base);
        let step = 37 * dtype.size();
        let chunks: Vec<(Vec<&[u8]>, &[u8])> = (0..bb.len())
            .step_by(step)
            .map(|s| {
                let e = (s + step).min(bb.len());
                (ins.iter().map(|x| &x[s..e]).collect(), &bb[s..e])
            })
            .collect();
        let keys: Vec<Vec<i64>> = chunks
            .iter()
            .map(|(x, b)| {
                let mut k = Vec::new();
                sce_keys(dtype, x, b, &mut k).unwrap();
                k
            })
            .collect();
        let all: Vec<i64> = keys.concat();
        let nonzero = all.iter().filter(|&&k| k != 0).count() as u64;
        for topk in [0.9, 0.5, 0.25, 0.01] {
            let radix = sce_cut(dtype, topk, &ins, &bb, step).unwrap();
            let radix_equal: Vec<u64> = keys
                .iter()
                .map(|k| k.iter().filter(|&&x| x == radix.threshold()).count() as u64)
                .collect();
            // Samples of every key, of some, and planned for the wrong share (a band that
            // may miss).
            for (every, planned_topk) in [(1, topk), (3, topk), (40, topk), (7, topk * 0.5)] {
                let mut sample: Vec<i64> = all.iter().step_by(every).copied().collect();
                let share = sce_share(nonzero, planned_topk);
                let TrimPlan::Band(band) =
                    TrimBand::plan(n as u64, share, Some(&mut sample)).unwrap()
                else {
                    continue;
                };
                let mut above = 0;
                let lists: Vec<Vec<i64>> = keys
                    .iter()
                    .map(|k| {
                        let mut kept = Vec::new();
                        above += band.collect_keys(k, &mut kept);
                        kept
                    })
                    .collect();
                let lists: Vec<(&[i64], u64)> = lists.iter().map(|l| (&l[..], 0)).collect();
                match sce_band_cut(&band, (nonzero, topk), above, &lists) {
                    Some((cut, equal)) => {
                        found += 1;
                        assert_eq!(cut.threshold(), radix.threshold(), "{dtype:?} {topk}");
                        assert_eq!(
                            states_of(&cut, &equal),
                            states_of(&radix, &radix_equal),
                            "{dtype:?} topk {topk} sample 1 in {every}"
                        );
                    }
                    None => missed += 1,
                }
            }
        }
    }
    // Whole samples never miss; the test exercised both outcomes.
    assert!(found >= 16 && missed >= 1, "found {found}, missed {missed}");
}

#[test]
fn the_dispatched_sce_kernels_give_the_bytes_of_the_baseline_copy() {
    // The baseline compile of the bodies (this test's own) against the copy the CPU picks
    // (AVX2 where present), with a cut that splits equal keys and with none.
    let mut r = Rng::new(23);
    for dtype in FLOATS {
        for k in [1, 3, 6] {
            let (xs, base) = inputs(&mut r, k, 1000);
            let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
            let ins: Vec<&[u8]> = xb.iter().map(|x| &x[..]).collect();
            let bb = enc(dtype, &base);
            for topk in [1.0, 0.4] {
                let cut = sce_cut(dtype, topk, &ins, &bb, bb.len()).unwrap();
                let (mut fast, mut slow) = (vec![0.0; k], vec![0.0; k]);
                let (mut s1, mut s2) = (cut.state(0), cut.state(0));
                sce_squares(dtype, &ins, &bb, &mut s1, &mut fast).unwrap();
                super::sce::squares_body(dtype, &ins, &bb, &mut s2, &mut slow).unwrap();
                assert_eq!(fast, slow, "{dtype:?} K {k} topk {topk}: squares");
                let weights = sce_weights(&fast, 1000);
                let (mut a, mut b) = (vec![0u8; bb.len()], vec![0u8; bb.len()]);
                let (mut s1, mut s2) = (cut.state(0), cut.state(0));
                let c = |state| SceChunk {
                    weights: &weights,
                    state,
                };
                sce_chunk(dtype, &ins, &bb, c(&mut s1), &mut a).unwrap();
                super::sce::chunk_body(dtype, &ins, &bb, c(&mut s2), &mut b).unwrap();
                assert_eq!(a, b, "{dtype:?} K {k} topk {topk}: output");
            }
        }
    }
}
