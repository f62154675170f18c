//! Checks `codemerge::math` against the independent float64 references written by
//! `tests/fixtures/math/generate.py` (numpy, and exact rationals for the badly scaled leverage
//! cases), plus property tests of invariants that hold for any input.

use codemerge::math::dtype::{load, store, FloatDtype};
use codemerge::math::leverage::{exact_scores, Gram, LeverageParams, Normalization};
use codemerge::math::merge::{merge_tensor, Method};
use codemerge::math::rng::Rng;
use codemerge::math::select;
use serde::Deserialize;

fn fixture(name: &str) -> String {
    let path = format!("{}/tests/fixtures/math/{name}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

#[derive(Deserialize)]
struct Cases<T> {
    cases: Vec<T>,
}

#[derive(Deserialize)]
struct LeverageCase {
    name: String,
    n: usize,
    d: usize,
    lam: f64,
    normalization: Normalization,
    center: bool,
    top_k: usize,
    z: Vec<f64>,
    scores: Vec<f64>,
}

#[derive(Deserialize)]
struct MergeCase {
    name: String,
    dtype: String,
    method: String,
    renormalize: Option<bool>,
    density: Option<f64>,
    scale: Option<f64>,
    weights: Vec<f64>,
    inputs: Vec<Vec<f64>>,
    base: Option<Vec<f64>>,
    exact: Vec<f64>,
}

fn max_rel(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(g, w)| ((g - w) / w).abs())
        .fold(0.0, f64::max)
}

#[test]
fn leverage_matches_float64_reference_to_1e_9_relative() {
    let cases: Cases<LeverageCase> = serde_json::from_str(&fixture("leverage.json")).unwrap();
    assert!(cases.cases.len() >= 30);
    for c in &cases.cases {
        let z: Vec<f32> = c.z.iter().map(|&x| x as f32).collect();
        let p = LeverageParams {
            lambda: c.lam,
            normalization: c.normalization,
            center: c.center,
            top_k: c.top_k,
        };
        let s = exact_scores(&z, c.n, c.d, &p).unwrap();
        let e = max_rel(&s, &c.scores);
        assert!(e < 1e-9, "{}: exact_scores off by {e:e}", c.name);
        let mut g = Gram::new(c.d);
        for row in z.chunks(c.d) {
            g.add(row).unwrap();
        }
        let s = g.scores(&z, c.n, &p).unwrap();
        let e = max_rel(&s, &c.scores);
        assert!(e < 1e-9, "{}: Gram::scores off by {e:e}", c.name);
    }
}

fn dtype_of(name: &str) -> FloatDtype {
    FloatDtype::from_safetensors_name(name).expect("fixture dtype")
}

fn encode(dtype: FloatDtype, v: &[f64]) -> Vec<u8> {
    let mut b = vec![0u8; v.len() * dtype.size()];
    store(dtype, v, &mut b).unwrap();
    b
}

/// One unit in the last place of `dtype` at |x| (the gap above the rounded magnitude).
fn ulp(dtype: FloatDtype, x: f64) -> f64 {
    let b = encode(dtype, &[x.abs()]);
    let bits = u16::from_le_bytes([b[0], b[1]]);
    let mut v = [0.0; 2];
    let both = [
        b[0],
        b[1],
        (bits + 1).to_le_bytes()[0],
        (bits + 1).to_le_bytes()[1],
    ];
    load(dtype, &both, &mut v).unwrap();
    v[1] - v[0]
}

/// Merges a whole tensor as the server does: TrimFinder passes over chunks, then merge_chunk
/// per chunk, all K inputs for the same element range.
fn merge_in_chunks(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[Vec<u8>],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Vec<u8> {
    let ins: Vec<&[u8]> = inputs.iter().map(|x| x.as_slice()).collect();
    merge_tensor(dtype, method, "fixture", &ins, weights, base, chunk_elems).unwrap()
}

#[test]
fn merges_match_float64_reference_within_the_merge_tolerance() {
    let cases: Cases<MergeCase> = serde_json::from_str(&fixture("merge.json")).unwrap();
    assert_eq!(cases.cases.len(), 64);
    for c in &cases.cases {
        let dtype = dtype_of(&c.dtype);
        let method = match c.method.as_str() {
            "sign_consistent" => Method::SignConsistent {
                renormalize: c.renormalize.unwrap(),
            },
            "linear" => Method::Linear,
            "ties" => Method::Ties {
                density: c.density.unwrap(),
                scale: c.scale.unwrap(),
                renormalize: c.renormalize.unwrap(),
            },
            other => panic!("unknown method {other}"),
        };
        let inputs: Vec<Vec<u8>> = c.inputs.iter().map(|x| encode(dtype, x)).collect();
        let base = c.base.as_ref().map(|b| encode(dtype, b));
        let max_in = c
            .inputs
            .iter()
            .flatten()
            .chain(c.base.iter().flatten())
            .fold(0.0f64, |m, x| m.max(x.abs()));
        let n = c.exact.len();
        for chunk in [n, 7, 1] {
            let out = merge_in_chunks(dtype, &method, &inputs, &c.weights, base.as_deref(), chunk);
            let mut got = vec![0.0; n];
            load(dtype, &out, &mut got).unwrap();
            for (e, (&m, &x)) in got.iter().zip(&c.exact).enumerate() {
                // The merge tolerance (the one tests/e2e/e2e_test.py and docs/PERFORMANCE.md's
                // mergekit comparison use).
                let tol = match dtype {
                    FloatDtype::F32 | FloatDtype::F64 => 1e-6 * (max_in + x.abs()),
                    FloatDtype::F16 | FloatDtype::BF16 => ulp(dtype, x),
                };
                assert!(
                    (m - x).abs() <= tol,
                    "{} chunk {chunk}: element {e}: got {m}, exact {x}",
                    c.name
                );
                // f64 arithmetic and one rounding: F32 results are within half an f32 ulp
                // (plus f64 noise), far tighter than the tolerance above.
                if dtype == FloatDtype::F32 {
                    let half_ulp = (x as f32).abs().max(f32::MIN_POSITIVE) as f64 * 2f64.powi(-24);
                    assert!(
                        (m - x).abs() <= half_ulp * 1.0001 + 1e-300,
                        "{}: f32 rounding",
                        c.name
                    );
                }
                let s = dtype.size();
                let identical = inputs
                    .iter()
                    .all(|x| x[e * s..(e + 1) * s] == inputs[0][e * s..(e + 1) * s]);
                if identical && c.method != "ties" {
                    assert_eq!(
                        out[e * s..(e + 1) * s],
                        inputs[0][e * s..(e + 1) * s],
                        "{}: bit-identical rule",
                        c.name
                    );
                }
            }
        }
    }
}

#[test]
fn gram_add_remove_sequences_track_exact_scores_at_scale() {
    let mut r = Rng::new(1001);
    let d = 24;
    let mut g = Gram::new(d);
    let mut rows: Vec<Vec<f32>> = Vec::new();
    for step in 0..300 {
        if rows.len() > 3 && r.below(4) == 0 {
            let i = r.below(rows.len() as u64) as usize;
            g.remove(&rows.swap_remove(i)).unwrap();
        } else {
            let row: Vec<f32> = (0..d).map(|_| r.normal() as f32).collect();
            g.add(&row).unwrap();
            rows.push(row);
        }
        if step % 25 != 24 {
            continue;
        }
        let z = rows.concat();
        for (normalization, center) in [
            (Normalization::Rows, false),
            (Normalization::TopK, false),
            (Normalization::Rows, true),
        ] {
            let p = LeverageParams {
                lambda: 1e-3,
                normalization,
                center,
                top_k: 5,
            };
            let want = exact_scores(&z, rows.len(), d, &p).unwrap();
            let got = g.scores(&z, rows.len(), &p).unwrap();
            let e = max_rel(&got, &want);
            assert!(
                e < 1e-9,
                "step {step} {normalization:?} center={center}: {e:e}"
            );
            // Leverage scores of a ridge problem lie in (0, c) and sum to less than d.
            let c = p.c(rows.len());
            assert!(want.iter().all(|&s| s > 0.0 && s < c));
            if normalization == Normalization::Rows {
                // sum s_i = c * sum_k mu_k / (mu_k + c lambda) < c * min(n, d).
                assert!(want.iter().sum::<f64>() < c * d.min(rows.len()) as f64);
            }
        }
    }
}

#[test]
fn selection_invariants_hold_for_random_inputs() {
    let mut r = Rng::new(4242);
    for trial in 0..200 {
        let n = r.below(30) as usize;
        let k = 1 + r.below(8) as usize;
        let mut seqs: Vec<u64> = Vec::new();
        let mut next = 1;
        for _ in 0..n {
            next += 1 + r.below(3);
            seqs.push(next);
        }
        // Coarse scores so that equal scores occur.
        let scores: Vec<f64> = (0..n).map(|_| r.below(5) as f64).collect();
        let d = 3;
        let z: Vec<f32> = (0..n * d).map(|_| r.below(4) as f32).collect();
        let want_len = n.min(k);
        let lev = select::top_leverage(&seqs, &scores, k).unwrap();
        let rec = select::recent(&seqs, k).unwrap();
        let rnd = select::random(&seqs, k, trial).unwrap();
        let kpp = select::kmeans_pp(&z, d, &seqs, k, trial).unwrap();
        for sel in [&lev, &rec, &rnd, &kpp] {
            assert_eq!(sel.len(), want_len);
            let mut s = sel.to_vec();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), want_len, "distinct");
            assert!(sel.iter().all(|&i| i < n));
        }
        // top_leverage: ordered by (score desc, seq desc), and nothing left out beats the last.
        for w in lev.windows(2) {
            assert!((scores[w[0]], seqs[w[0]]) > (scores[w[1]], seqs[w[1]]));
        }
        if let Some(&last) = lev.last() {
            for i in (0..n).filter(|i| !lev.contains(i)) {
                assert!((scores[i], seqs[i]) < (scores[last], seqs[last]));
            }
        }
        // recent: exactly the newest, newest first.
        let mut newest: Vec<usize> = (0..n).rev().take(k).collect();
        assert_eq!(rec, newest);
        newest.clear();
        assert_eq!(rnd, select::random(&seqs, k, trial).unwrap());
        // kmeans++: while some unchosen point is away from every centre, a pick never lands on a
        // point at distance 0 (D^2 sampling gives those probability 0).
        for j in 1..kpp.len() {
            let dist0 = |i: usize| {
                kpp[..j]
                    .iter()
                    .any(|&c| z[c * d..(c + 1) * d] == z[i * d..(i + 1) * d])
            };
            let any_far = (0..n).any(|i| !kpp[..j].contains(&i) && !dist0(i));
            if any_far {
                assert!(!dist0(kpp[j]), "trial {trial}: kmeans++ picked a duplicate");
            }
        }
        if want_len > 0 {
            let w = select::leverage_weights(&lev.iter().map(|&i| scores[i]).collect::<Vec<_>>());
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(w.iter().all(|&x| x >= 0.0));
        }
    }
}
