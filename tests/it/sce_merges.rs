//! SCE (`sce`) over HTTP, against a float64 reference computed here from mergekit's
//! definition on the uploaded values: a tensor of two stored chunks whose first chunk is the
//! base's in every input (so the passes count it as zeros and the output copies it) and whose
//! second spans the threads, a small tensor, one of equal variances at the cut, a frozen one
//! and an integer one; with three inputs, the bytes of the in-memory procedure; the metadata;
//! the GET form; and the 422s, which change nothing.

use crate::common::*;
use codemerge::math::dtype::FloatDtype;
use codemerge::math::merge::{merge_tensor, Method};
use codemerge::math::rng::Rng;
use serde_json::{json, Value};

/// Elements of `big`: 4.8 MB of F32, two 4 MiB chunks, the first of 2^20 elements.
const BIG: usize = 1_200_000;
const FIRST_CHUNK: usize = 1 << 20;
const SMALL: usize = 1000;

fn noise(seed: u64, n: usize, sd: f64) -> Vec<f64> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.normal() * sd).collect()
}

struct Model {
    big: Vec<f32>,
    small: Vec<f32>,
    /// Small integers moved by -1..2: many equal variances, so the cut splits equal keys and
    /// the counting pass runs.
    grid: Vec<f32>,
}

/// Elements of `grid`: two chunks, equal keys in both.
const GRID: usize = 1_100_000;

/// The base (index 0) and three fine-tunes: base + a shared direction + their own, except
/// in `big`'s first chunk, which every fine-tune leaves as the base's.
fn models() -> Vec<Model> {
    let (base_big, base_small) = (noise(1, BIG, 0.02), noise(2, SMALL, 1.0));
    let (shared_big, shared_small) = (noise(3, BIG, 0.004), noise(4, SMALL, 0.3));
    (0..4)
        .map(|i| {
            let own_big = noise(10 + i, BIG, 0.004);
            let own_small = noise(20 + i, SMALL, 0.3);
            let big = (0..BIG)
                .map(|e| {
                    let moved = i > 0 && e >= FIRST_CHUNK;
                    let d = if moved {
                        shared_big[e] + own_big[e]
                    } else {
                        0.0
                    };
                    (base_big[e] + d) as f32
                })
                .collect();
            let small = (0..SMALL)
                .map(|e| {
                    let d = if i > 0 {
                        shared_small[e] + own_small[e]
                    } else {
                        0.0
                    };
                    (base_small[e] + d) as f32
                })
                .collect();
            let mut r = Rng::new(30 + i);
            let grid = (0..GRID)
                .map(|e| (e % 5) as f32 + if i > 0 { r.below(4) as f32 - 1.0 } else { 0.0 })
                .collect();
            Model { big, small, grid }
        })
        .collect()
}

fn file(m: &Model) -> Vec<u8> {
    safetensors_file(&[
        f32_tensor("big", &m.big),
        f32_tensor("frozen", &[1.5, -2.0, 0.25]),
        f32_tensor("small", &m.small),
        f32_tensor("grid", &m.grid),
        i64_tensor("steps", &[3, 4]),
    ])
}

/// Codebook `sce` with the base and seqs 1..3; `nobase` with one entry and no base.
async fn codebook(c: &reqwest::Client, s: &Server, ms: &[Model]) {
    create(c, s, "sce", json!({"fingerprint_dim": 3})).await;
    for (i, m) in ms[1..].iter().enumerate() {
        let (st, body) = upload(c, s, "sce", entry_form(&FP[i], file(m))).await;
        assert_eq!(st, 201, "{body}");
    }
    let r = c
        .put(s.url("/v1/codebooks/sce/base"))
        .body(file(&ms[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    create(c, s, "nobase", json!({"fingerprint_dim": 3})).await;
    let (st, _) = upload(c, s, "nobase", entry_form(&FP[0], file(&ms[1]))).await;
    assert_eq!(st, 201);
}

/// mergekit's SCE on F32 values in f64: δ in f32 (as torch), the variance across the inputs
/// ranked as f32 (equal ones: the lower index first), the top floor(topk · non-zero) kept,
/// weights from the mean selected δ², the sign of the plain sum elected, and the clamped
/// weighted mean of the agreeing δ added to the base.
fn sce(topk: f64, base: &[f32], xs: &[&[f32]]) -> Vec<f64> {
    let (k, n) = (xs.len(), base.len());
    let mut ds: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| x.iter().zip(base).map(|(x, b)| (x - b) as f64).collect())
        .collect();
    if topk < 1.0 {
        let var: Vec<f32> = (0..n)
            .map(|e| {
                let mean = ds.iter().map(|d| d[e]).sum::<f64>() / k as f64;
                let v = ds.iter().map(|d| (d[e] - mean).powi(2)).sum::<f64>() / k as f64;
                v as f32
            })
            .collect();
        let nonzero = var.iter().filter(|v| **v != 0.0).count();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| var[b].total_cmp(&var[a]).then(a.cmp(&b)));
        let mut keep = vec![false; n];
        for &e in &order[..(nonzero as f64 * topk) as usize] {
            keep[e] = true;
        }
        for d in ds.iter_mut() {
            d.iter_mut()
                .zip(&keep)
                .for_each(|(x, k)| *x *= *k as u8 as f64);
        }
    }
    let means: Vec<f64> = ds
        .iter()
        .map(|d| d.iter().map(|x| x * x).sum::<f64>() / n as f64)
        .collect();
    let total: f64 = means.iter().sum();
    let w: Vec<f64> = if total < 1e-6 {
        vec![1.0 / k as f64; k]
    } else {
        means.iter().map(|m| m / total).collect()
    };
    (0..n)
        .map(|e| {
            let positive = ds.iter().map(|d| d[e]).sum::<f64>() >= 0.0;
            let (mut num, mut den) = (0.0, 0.0);
            for (d, w) in ds.iter().zip(&w) {
                if (positive && d[e] > 0.0) || (!positive && d[e] < 0.0) {
                    num += w * d[e];
                    den += w;
                }
            }
            base[e] as f64 + num / den.max(1e-6)
        })
        .collect()
}

/// |got − exact| ≤ 1e-6 (max |input| + |exact|).
fn assert_within(got: &[f32], exact: &[f64], inputs: &[&[f32]], what: &str) {
    let max_in = inputs
        .iter()
        .flat_map(|v| v.iter())
        .fold(0.0f64, |m, x| m.max(x.abs() as f64));
    assert_eq!(got.len(), exact.len(), "{what}");
    for (e, (&g, &x)) in got.iter().zip(exact).enumerate() {
        assert!(
            (g as f64 - x).abs() <= 1e-6 * (max_in + x.abs()),
            "{what}: element {e}: {g} vs {x}"
        );
    }
}

fn metadata(bytes: &[u8]) -> std::collections::HashMap<String, String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    meta.metadata().clone().unwrap_or_default()
}

#[tokio::test]
async fn sce_matches_mergekits_definition_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let ms = models();
    codebook(&c, &s, &ms).await;
    let (base, x) = (&ms[0], &ms[1..]);
    for (seqs, topk) in [(vec![1, 2, 3], Some(0.3)), (vec![1, 3], None)] {
        let mut req = json!({"method": "sce", "strategy": "explicit", "seqs": seqs});
        if let Some(t) = topk {
            req["select_topk"] = json!(t);
        }
        let bytes = merge_bytes(&c, &s, "sce", req).await.1;
        let meta = metadata(&bytes);
        assert_eq!(meta["codemerge.method"], "sce");
        let want = json!(topk.unwrap_or(1.0)).to_string();
        assert_eq!(meta["codemerge.select_topk"], want);
        assert_eq!(meta["codemerge.copied"], "[\"steps\"]");
        assert_eq!(read_f32(&bytes, "frozen"), vec![1.5, -2.0, 0.25]);
        let ins: Vec<&Model> = seqs.iter().map(|&q| &x[q as usize - 1]).collect();
        for name in ["big", "small", "grid"] {
            let pick = |m: &Model| match name {
                "big" => m.big.clone(),
                "small" => m.small.clone(),
                _ => m.grid.clone(),
            };
            let xs: Vec<Vec<f32>> = ins.iter().map(|m| pick(m)).collect();
            let xr: Vec<&[f32]> = xs.iter().map(|v| v.as_slice()).collect();
            let b = pick(base);
            let exact = sce(topk.unwrap_or(1.0), &b, &xr);
            let got = read_f32(&bytes, name);
            let mut inputs = xr.clone();
            inputs.push(&b);
            assert_within(&got, &exact, &inputs, &format!("sce {name} {topk:?}"));
            if seqs.len() == 3 {
                // The server's bytes are the in-memory procedure's (each chunk's squares added
                // in chunk order, whichever thread summed it): with three inputs its pieces
                // hold whole blocks, so the sums group as the procedure's do.
                let bytes_of = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect();
                let xb: Vec<Vec<u8>> = xs.iter().map(|v| bytes_of(v)).collect();
                let ins: Vec<&[u8]> = xb.iter().map(|v| v.as_slice()).collect();
                let method = Method::Sce {
                    select_topk: topk.unwrap_or(1.0),
                };
                let bb: Vec<u8> = bytes_of(&b);
                let w = [1.0 / 3.0; 3];
                let want =
                    merge_tensor(FloatDtype::F32, &method, name, &ins, &w, Some(&bb), 1 << 20);
                let want: Vec<f32> = want
                    .unwrap()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                assert!(
                    got == want,
                    "sce {name} {topk:?}: not the in-memory procedure's bytes"
                );
            }
            if name == "big" {
                // The chunk every input shares with the base comes out as the base's.
                assert_eq!(&got[..FIRST_CHUNK], &b[..FIRST_CHUNK]);
                if topk.is_some() {
                    // Unselected elements are the base's, bit for bit.
                    let same = (FIRST_CHUNK..BIG).filter(|&e| got[e] == b[e]).count();
                    let expect = (FIRST_CHUNK..BIG).filter(|&e| exact[e] == b[e] as f64);
                    assert_eq!(same, expect.count());
                }
            }
        }
    }
    // The same merge from query parameters gives the same bytes.
    let req = json!({"method": "sce", "select_topk": 0.5, "strategy": "explicit", "seqs": [2, 3]});
    let body = merge_bytes(&c, &s, "sce", req).await.1;
    let q = "/v1/codebooks/sce/merged?method=sce&select_topk=0.5&strategy=explicit&seqs=2,3";
    assert_eq!(get_bytes(&c, &s, q).await, body);
}

#[tokio::test]
async fn bad_sce_requests_are_422_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let ms = models();
    codebook(&c, &s, &ms).await;
    let three = json!({"strategy": "explicit", "seqs": [1, 2, 3]});
    let with = |extra: Value| {
        let mut r = three.clone();
        r.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        r
    };
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        (
            "sce",
            with(json!({"method": "sce", "select_topk": 0.0})),
            "invalid_parameter",
            "select_topk",
        ),
        (
            "sce",
            with(json!({"method": "sce", "select_topk": 1.5})),
            "invalid_parameter",
            "select_topk",
        ),
        (
            "sce",
            with(json!({"method": "sce", "select_topk": -1})),
            "invalid_parameter",
            "(0, 1]",
        ),
        (
            "sce",
            with(json!({"method": "sce", "density": 0.5})),
            "invalid_parameter",
            "`density`",
        ),
        (
            "sce",
            with(json!({"method": "sce", "scale": 0.5})),
            "invalid_parameter",
            "`scale`",
        ),
        (
            "sce",
            with(json!({"method": "sce", "t": 0.5})),
            "invalid_parameter",
            "`t`",
        ),
        (
            "sce",
            with(json!({"method": "sce", "weights": [1, 2, 3]})),
            "invalid_parameter",
            "weights",
        ),
        (
            "sce",
            with(json!({"method": "ties", "select_topk": 0.5})),
            "invalid_parameter",
            "select_topk",
        ),
        (
            "sce",
            with(json!({"method": "slerp", "t": 0.5, "select_topk": 0.5})),
            "invalid_parameter",
            "select_topk",
        ),
        (
            "nobase",
            json!({"method": "sce", "strategy": "explicit", "seqs": [1]}),
            "base_required",
            "sce",
        ),
    ];
    let (_, before) = get_json(&c, &s, "/v1/codebooks/sce").await;
    for (name, req, code, mentions) in cases {
        let r = c
            .post(s.url(&format!("/v1/codebooks/{name}/merge")))
            .json(&req)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, 422, "{req}: {body}");
        assert_eq!(body["error"]["code"], code, "{req}: {body}");
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(msg.contains(mentions), "{req}: {msg}");
    }
    let r = c
        .get(s.url("/v1/codebooks/sce/merged?method=sce&select_topk=most"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let (_, after) = get_json(&c, &s, "/v1/codebooks/sce").await;
    assert_eq!(before, after);
}

#[tokio::test]
async fn the_band_pass_and_the_radix_passes_give_the_same_sce_bytes() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let bands = Server::start_with(a.path(), &["--merge-cache-bytes", "0"]);
    // No trimming memory: every band outgrows it, so the radix passes find every cut.
    let passes = Server::start_with(
        b.path(),
        &["--merge-cache-bytes", "0", "--trim-memory-bytes", "0"],
    );
    let c = client();
    let ms = models();
    codebook(&c, &bands, &ms).await;
    codebook(&c, &passes, &ms).await;
    for (seqs, topk) in [(vec![1, 2, 3], 0.3), (vec![1, 3], 0.5), (vec![2, 3], 0.9)] {
        let req =
            json!({"method": "sce", "strategy": "explicit", "seqs": seqs, "select_topk": topk});
        let (_, want) = merge_bytes(&c, &passes, "sce", req.clone()).await;
        let (_, got) = merge_bytes(&c, &bands, "sce", req.clone()).await;
        assert!(got == want, "{req}: the band and the radix passes differ");
    }
    // Three merged tensors (big, small, grid) per merge: the bands found every cut.
    let way = |w: &str| format!("codemerge_trim_cuts_total{{way=\"{w}\"}}");
    let band_cuts = metric(&c, &bands, &way("band")).await;
    let passes_there = metric(&c, &bands, &way("passes")).await;
    assert_eq!((band_cuts, passes_there), (9.0, 0.0));
    let radix_cuts = metric(&c, &passes, &way("passes")).await;
    assert_eq!(
        (radix_cuts, metric(&c, &passes, &way("band")).await),
        (9.0, 0.0)
    );
}
