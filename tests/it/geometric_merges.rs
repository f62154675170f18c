//! The geometric merges over HTTP (`slerp`, `nuslerp`, `multislerp`, `karcher`,
//! `model_stock`): each against a float64 reference computed here from mergekit's definition
//! on the uploaded values, with a tensor that spans two stored chunks (so the first pass sums
//! over chunks and threads), a frozen tensor that is copied, and an integer tensor; the
//! metadata they record; `model_stock` with `filter_wise`, `nuslerp` with
//! `nuslerp_flatten: false` and with `nuslerp_row_wise` on a 2-D tensor whose rows (and so
//! every column) straddle its two chunks; and the 422s, which change nothing.

use crate::common::*;
use codemerge::math::rng::Rng;
use serde_json::{json, Value};

/// Elements of `big`: 4.8 MB of F32, two 4 MiB chunks.
const BIG: usize = 1_200_000;
/// Elements of `small`, one chunk.
const SMALL: usize = 1000;

fn noise(seed: u64, n: usize, sd: f64) -> Vec<f64> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.normal() * sd).collect()
}

struct Model {
    big: Vec<f32>,
    small: Vec<f32>,
}

/// The base (index 0) and three fine-tunes: base + a shared direction + their own.
fn models() -> Vec<Model> {
    let (base_big, base_small) = (noise(1, BIG, 0.02), noise(2, SMALL, 1.0));
    let (shared_big, shared_small) = (noise(3, BIG, 0.004), noise(4, SMALL, 0.3));
    (0..4)
        .map(|i| {
            let own = |n, sd| noise(10 + i, n, sd);
            let f = |b: &[f64], s: &[f64], o: Vec<f64>| -> Vec<f32> {
                (0..b.len())
                    .map(|e| if i == 0 { b[e] } else { b[e] + s[e] + o[e] } as f32)
                    .collect()
            };
            Model {
                big: f(&base_big, &shared_big, own(BIG, 0.004)),
                small: f(&base_small, &shared_small, own(SMALL, 0.3)),
            }
        })
        .collect()
}

fn file(m: &Model) -> Vec<u8> {
    safetensors_file(&[
        f32_tensor("big", &m.big),
        f32_tensor("frozen", &[1.5, -2.0, 0.25]),
        f32_tensor("small", &m.small),
        i64_tensor("steps", &[3, 4]),
    ])
}

/// Codebook `geo` with the base and seqs 1..3; `nobase` with one entry and no base.
async fn codebook(c: &reqwest::Client, s: &Server, ms: &[Model]) {
    create(c, s, "geo", json!({"fingerprint_dim": 3})).await;
    for (i, m) in ms[1..].iter().enumerate() {
        let (st, body) = upload(c, s, "geo", entry_form(&FP[i], file(m))).await;
        assert_eq!(st, 201, "{body}");
    }
    let r = c
        .put(s.url("/v1/codebooks/geo/base"))
        .body(file(&ms[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    create(c, s, "nobase", json!({"fingerprint_dim": 3})).await;
    let (st, _) = upload(c, s, "nobase", entry_form(&FP[0], file(&ms[1]))).await;
    assert_eq!(st, 201);
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}
/// δ in f32, as torch takes it on F32 tensors.
fn delta(x: &[f32], b: &[f32]) -> Vec<f64> {
    x.iter().zip(b).map(|(x, b)| (x - b) as f64).collect()
}

/// mergekit's slerp(t, v0, v1).
fn slerp(t: f64, v0: &[f64], v1: &[f64]) -> Vec<f64> {
    let n = |v: &[f64]| if norm(v) > 1e-8 { norm(v) } else { 1.0 };
    let d = (dot(v0, v1) / (n(v0) * n(v1))).clamp(-1.0, 1.0);
    let (a, b) = if d.abs() > 0.9995 {
        (1.0 - t, t)
    } else {
        let th = d.acos();
        (((1.0 - t) * th).sin() / th.sin(), (t * th).sin() / th.sin())
    };
    v0.iter().zip(v1).map(|(x, y)| a * x + b * y).collect()
}

/// mergekit's model_stock with the weights' average in place of its plain mean.
fn model_stock(w: &[f64], base: &[f32], xs: &[&[f32]]) -> Vec<f64> {
    let ds: Vec<Vec<f64>> = xs.iter().map(|x| delta(x, base)).collect();
    let k = xs.len();
    let (mut sum, mut pairs) = (0.0, 0.0);
    for i in 0..k {
        for j in i + 1..k {
            let np = (norm(&ds[i]) * norm(&ds[j])).max(1e-6);
            sum += (dot(&ds[i], &ds[j]) / np).clamp(-1.0, 1.0);
            pairs += 1.0;
        }
    }
    let cos = sum / pairs;
    let t = k as f64 * cos / (1.0 + (k as f64 - 1.0) * cos);
    (0..base.len())
        .map(|e| {
            let avg: f64 = (0..k).map(|i| w[i] * xs[i][e] as f64).sum();
            t * avg + (1.0 - t) * base[e] as f64
        })
        .collect()
}

/// mergekit's karcher mean with uniform weights, iterated over the vectors.
fn karcher(xs: &[&[f32]], max_iter: usize, tol: f64) -> Vec<f64> {
    let k = xs.len() as f64;
    let xs: Vec<Vec<f64>> = xs.iter().map(|x| f64s(x)).collect();
    let norms: Vec<f64> = xs.iter().map(|x| norm(x)).collect();
    let units: Vec<Vec<f64>> = xs
        .iter()
        .zip(&norms)
        .map(|(x, n)| x.iter().map(|v| v / n).collect())
        .collect();
    let n = xs[0].len();
    let mut mean = vec![0.0; n];
    for u in &units {
        (0..n).for_each(|e| mean[e] += u[e] / k);
    }
    let mn = norm(&mean);
    mean.iter_mut().for_each(|m| *m /= mn);
    for _ in 0..max_iter {
        let mut tangent = vec![0.0; n];
        for u in &units {
            let d = dot(&mean, u).clamp(-1.0, 1.0);
            let th = d.acos();
            if th < tol {
                continue;
            }
            (0..n).for_each(|e| tangent[e] += th / th.sin() / k * (u[e] - d * mean[e]));
        }
        let tn = norm(&tangent);
        if tn < tol {
            break;
        }
        (0..n).for_each(|e| mean[e] = tn.cos() * mean[e] + tn.sin() * tangent[e] / tn);
        let un = norm(&mean);
        mean.iter_mut().for_each(|m| *m /= un);
    }
    let scale = norms.iter().sum::<f64>() / k;
    mean.iter().map(|m| scale * m).collect()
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

async fn merge(c: &reqwest::Client, s: &Server, req: Value) -> Vec<u8> {
    let bytes = merge_bytes(c, s, "geo", req.clone()).await.1;
    let meta = metadata(&bytes);
    assert_eq!(meta["codemerge.method"], req["method"].as_str().unwrap());
    // The frozen tensor is copied; the integer one too, and listed.
    assert_eq!(read_f32(&bytes, "frozen"), vec![1.5, -2.0, 0.25]);
    assert_eq!(meta["codemerge.copied"], "[\"steps\"]");
    bytes
}

#[tokio::test]
async fn geometric_merges_match_mergekits_definitions_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let ms = models();
    codebook(&c, &s, &ms).await;
    let (base, x) = (&ms[0], &ms[1..]);

    // slerp: the base and entry 2.
    let bytes = merge(
        &c,
        &s,
        json!({"method": "slerp", "t": 0.3, "strategy": "explicit", "seqs": [2]}),
    )
    .await;
    for (name, b, y) in [
        ("big", &base.big, &x[1].big),
        ("small", &base.small, &x[1].small),
    ] {
        let exact = slerp(0.3, &f64s(b), &f64s(y));
        assert_within(&read_f32(&bytes, name), &exact, &[b, y], "slerp");
    }
    assert_eq!(metadata(&bytes)["codemerge.t"], "0.3");

    // model_stock over all three, explicit weights.
    let req = json!({"method": "model_stock", "strategy": "explicit", "seqs": [1, 2, 3], "weights": [5, 3, 2]});
    let bytes = merge(&c, &s, req).await;
    for name in ["big", "small"] {
        let pick = |m: &Model| {
            if name == "big" {
                m.big.clone()
            } else {
                m.small.clone()
            }
        };
        let xs: Vec<Vec<f32>> = x.iter().map(pick).collect();
        let xr: Vec<&[f32]> = xs.iter().map(|v| v.as_slice()).collect();
        let b = pick(base);
        let exact = model_stock(&[0.5, 0.3, 0.2], &b, &xr);
        let mut inputs = xr.clone();
        inputs.push(&b);
        assert_within(&read_f32(&bytes, name), &exact, &inputs, "model_stock");
    }
    assert_eq!(metadata(&bytes)["codemerge.filter_wise"], "false");

    // karcher with uniform weights is mergekit's (which weighs equally).
    let req = json!({"method": "karcher", "strategy": "explicit", "seqs": [1, 2, 3], "max_iter": 20, "tol": 1e-9});
    let bytes = merge(&c, &s, req).await;
    let xr: Vec<&[f32]> = x.iter().map(|m| m.small.as_slice()).collect();
    assert_within(
        &read_f32(&bytes, "small"),
        &karcher(&xr, 20, 1e-9),
        &xr,
        "karcher",
    );
    let meta = metadata(&bytes);
    assert_eq!(
        (
            meta["codemerge.max_iter"].as_str(),
            meta["codemerge.tol"].as_str()
        ),
        ("20", "1e-9")
    );

    // nuslerp on deltas: base + slerp of the two deltas at t = w_2 / (w_1 + w_2).
    let req = json!({"method": "nuslerp", "use_base": true, "strategy": "explicit", "seqs": [1, 3], "weights": [0.25, 0.75]});
    let bytes = merge(&c, &s, req).await;
    let (d1, d2) = (
        delta(&x[0].small, &base.small),
        delta(&x[2].small, &base.small),
    );
    let u = |v: &[f64]| -> Vec<f64> { v.iter().map(|a| a / norm(v)).collect() };
    let cos = dot(&u(&d1), &u(&d2));
    let th = cos.acos();
    let exact: Vec<f64> = (0..SMALL)
        .map(|e| {
            base.small[e] as f64
                + ((0.25 * th).sin() * d1[e] + (0.75 * th).sin() * d2[e]) / th.sin()
        })
        .collect();
    assert_within(
        &read_f32(&bytes, "small"),
        &exact,
        &[&x[0].small, &x[2].small, &base.small],
        "nuslerp",
    );
    assert_eq!(metadata(&bytes)["codemerge.use_base"], "true");

    // multislerp of one entry is that entry, bit for bit.
    let req = json!({"method": "multislerp", "strategy": "explicit", "seqs": [2]});
    let bytes = merge(&c, &s, req).await;
    assert_eq!(read_f32(&bytes, "big"), x[1].big);

    // The same merge from query parameters gives the same bytes.
    let body = merge(
        &c,
        &s,
        json!({"method": "slerp", "t": 0.75, "strategy": "explicit", "seqs": [1]}),
    )
    .await;
    let q = "/v1/codebooks/geo/merged?method=slerp&t=0.75&strategy=explicit&seqs=1";
    assert_eq!(get_bytes(&c, &s, q).await, body);
}

#[tokio::test]
async fn bad_geometric_requests_are_422_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let ms = models();
    codebook(&c, &s, &ms).await;
    let one = json!({"strategy": "explicit", "seqs": [1]});
    let two = json!({"strategy": "explicit", "seqs": [1, 2]});
    let three = json!({"strategy": "explicit", "seqs": [1, 2, 3]});
    let with = |sel: &Value, extra: Value| {
        let mut r = sel.clone();
        r.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        r
    };
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        (
            "geo",
            with(&one, json!({"method": "slerp"})),
            "invalid_parameter",
            "needs `t`",
        ),
        (
            "geo",
            with(&one, json!({"method": "slerp", "t": 1.5})),
            "invalid_parameter",
            "[0, 1]",
        ),
        (
            "geo",
            with(&one, json!({"method": "slerp", "t": -0.1})),
            "invalid_parameter",
            "[0, 1]",
        ),
        (
            "geo",
            with(&three, json!({"method": "slerp", "t": 0.5})),
            "invalid_parameter",
            "exactly 1 entry",
        ),
        (
            "geo",
            with(&three, json!({"method": "nuslerp"})),
            "invalid_parameter",
            "exactly 2 entries",
        ),
        (
            "geo",
            with(&one, json!({"method": "model_stock"})),
            "invalid_parameter",
            "2 to 32 entries",
        ),
        (
            "geo",
            with(&three, json!({"method": "karcher", "max_iter": 0})),
            "invalid_parameter",
            "max_iter",
        ),
        (
            "geo",
            with(&three, json!({"method": "karcher", "tol": -1.0})),
            "invalid_parameter",
            "tol",
        ),
        (
            "geo",
            with(&three, json!({"method": "karcher", "filter_wise": true})),
            "invalid_parameter",
            "filter_wise",
        ),
        (
            "geo",
            with(
                &three,
                json!({"method": "karcher", "nuslerp_flatten": false}),
            ),
            "invalid_parameter",
            "nuslerp_flatten",
        ),
        (
            "geo",
            with(&two, json!({"method": "nuslerp", "nuslerp_row_wise": true})),
            "invalid_parameter",
            "only with \"nuslerp_flatten\": false",
        ),
        (
            "geo",
            with(
                &two,
                json!({"method": "nuslerp", "nuslerp_row_wise": true, "nuslerp_flatten": true}),
            ),
            "invalid_parameter",
            "only with \"nuslerp_flatten\": false",
        ),
        (
            "geo",
            with(
                &three,
                json!({"method": "karcher", "nuslerp_row_wise": false}),
            ),
            "invalid_parameter",
            "nuslerp_row_wise",
        ),
        (
            "geo",
            with(&one, json!({"method": "slerp", "t": 0.5, "density": 0.5})),
            "invalid_parameter",
            "density",
        ),
        (
            "geo",
            with(&three, json!({"method": "karcher", "t": 0.5})),
            "invalid_parameter",
            "`t`",
        ),
        (
            "geo",
            with(&three, json!({"method": "model_stock", "use_base": true})),
            "invalid_parameter",
            "use_base",
        ),
        (
            "geo",
            with(&three, json!({"method": "ties", "t": 0.5})),
            "invalid_parameter",
            "`t`",
        ),
        (
            "geo",
            with(&three, json!({"method": "linear", "max_iter": 3})),
            "invalid_parameter",
            "max_iter",
        ),
        (
            "nobase",
            with(&one, json!({"method": "slerp", "t": 0.5})),
            "base_required",
            "slerp",
        ),
        (
            "nobase",
            with(&one, json!({"method": "multislerp", "use_base": true})),
            "base_required",
            "multislerp",
        ),
    ];
    let (_, before) = get_json(&c, &s, "/v1/codebooks/geo").await;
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
        .get(s.url("/v1/codebooks/geo/merged?method=karcher&max_iter=many"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let (_, after) = get_json(&c, &s, "/v1/codebooks/geo").await;
    assert_eq!(before, after);
    // And a good merge still works after them.
    merge(&c, &s, with(&one, json!({"method": "slerp", "t": 0.5}))).await;
}

/// mergekit's nuslerp at t = 0.75 of the vectors `pick` takes from entries 1 and 3 of `ms`
/// (or, `on_base`, of their deltas against `ms[0]`, plus the base's), in float64.
fn nuslerp_of(ms: &[Vec<f32>], pick: impl Fn(&[f32]) -> Vec<f32>, on_base: bool) -> Vec<f64> {
    let b = pick(&ms[0]);
    let (y1, y2) = if on_base {
        (delta(&pick(&ms[1]), &b), delta(&pick(&ms[3]), &b))
    } else {
        (f64s(&pick(&ms[1])), f64s(&pick(&ms[3])))
    };
    let (u1, u2) = (norm(&y1).max(1e-7), norm(&y2).max(1e-7));
    let cos = (dot(&y1, &y2) / (u1 * u2)).clamp(-1.0, 1.0);
    let (a, bb) = if 1.0 - cos * cos <= 1e-16 {
        (0.25, 0.75)
    } else {
        let th = cos.acos();
        ((0.25 * th).sin() / th.sin(), (0.75 * th).sin() / th.sin())
    };
    let add = |e: usize| if on_base { b[e] as f64 } else { 0.0 };
    (0..y1.len())
        .map(|e| add(e) + a * y1[e] + bb * y2[e])
        .collect()
}

/// Rows × columns of `rows`: 4.4 MB of F32, two chunks, the first ending inside a row.
const ROWS: (usize, usize) = (1100, 1001);

#[tokio::test]
async fn per_row_model_stock_and_nuslerp_have_their_own_factors_per_row_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let (r, n) = ROWS;
    let base = noise(1, r * n, 0.02);
    let shared = noise(2, r * n, 0.004);
    let ms: Vec<Vec<f32>> = (0..4)
        .map(|i| {
            let own = noise(10 + i as u64, r * n, 0.004);
            (0..r * n)
                .map(|e| {
                    // Row 5 is left as the base's by every fine-tune: t = 0 there.
                    let moved = i > 0 && e / n != 5;
                    (base[e] + if moved { shared[e] + own[e] } else { 0.0 }) as f32
                })
                .collect()
        })
        .collect();
    // `column` has 400,000 rows of 1: more row sums than a filter-wise merge keeps; `wide`
    // has 700,000 columns (one row): more column sums than nuslerp_row_wise keeps.
    let column: Vec<f32> = noise(3, 400_000, 1.0).iter().map(|&v| v as f32).collect();
    let wide: Vec<f32> = noise(4, 700_000, 1.0).iter().map(|&v| v as f32).collect();
    let file = |m: &[f32]| {
        let t = f32_tensor("rows", m);
        let col = f32_tensor("column", &column);
        let w = f32_tensor("wide", &wide);
        safetensors_file(&[
            T {
                shape: vec![r, n],
                ..t
            },
            T {
                shape: vec![400_000, 1],
                ..col
            },
            T {
                shape: vec![1, 700_000],
                ..w
            },
        ])
    };
    create(&c, &s, "fw", json!({"fingerprint_dim": 3})).await;
    for (i, m) in ms[1..].iter().enumerate() {
        let (st, body) = upload(&c, &s, "fw", entry_form(&FP[i], file(m))).await;
        assert_eq!(st, 201, "{body}");
    }
    let put = c.put(s.url("/v1/codebooks/fw/base")).body(file(&ms[0]));
    assert_eq!(put.send().await.unwrap().status(), 201);
    let mut req = json!({"method": "model_stock", "filter_wise": true, "strategy": "explicit",
                     "seqs": [1, 2, 3], "weights": [5, 3, 2]});
    let r422 = c
        .post(s.url("/v1/codebooks/fw/merge"))
        .json(&req)
        .send()
        .await
        .unwrap();
    assert_eq!(r422.status(), 422);
    let body: Value = r422.json().await.unwrap();
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("`column`") && msg.contains("filter_wise"),
        "{msg}"
    );
    req["tensors"] = json!(["rows"]);
    let bytes = merge_bytes(&c, &s, "fw", req).await.1;
    assert_eq!(metadata(&bytes)["codemerge.filter_wise"], "true");
    let got = read_f32(&bytes, "rows");
    let mut exact = Vec::with_capacity(r * n);
    for row in 0..r {
        let span = row * n..(row + 1) * n;
        let xs: Vec<&[f32]> = ms[1..].iter().map(|m| &m[span.clone()]).collect();
        exact.extend(model_stock(&[0.5, 0.3, 0.2], &ms[0][span.clone()], &xs));
    }
    let inputs: Vec<&[f32]> = ms.iter().map(|m| m.as_slice()).collect();
    assert_within(&got, &exact, &inputs, "filter-wise model_stock");
    assert_eq!(&got[5 * n..6 * n], &ms[0][5 * n..6 * n]);
    // Per row is not per tensor: the tensor-wide t gives other values.
    let per_tensor = json!({"method": "model_stock", "strategy": "explicit", "seqs": [1, 2, 3],
                            "weights": [5, 3, 2], "tensors": ["rows"]});
    let whole = merge_bytes(&c, &s, "fw", per_tensor).await.1;
    assert_ne!(read_f32(&whole, "rows"), got);
    // The same merge from query parameters gives the same bytes.
    let q = "/v1/codebooks/fw/merged?method=model_stock&filter_wise=true&strategy=explicit\
             &seqs=1,2,3&weights=5,3,2&tensors=rows";
    assert_eq!(get_bytes(&c, &s, q).await, bytes);

    // nuslerp per row, on the entries and on their deltas, at t = 0.75.
    for use_base in [false, true] {
        let req = json!({"method": "nuslerp", "nuslerp_flatten": false, "use_base": use_base,
                         "strategy": "explicit", "seqs": [1, 3], "weights": [0.25, 0.75],
                         "tensors": ["rows"]});
        let bytes = merge_bytes(&c, &s, "fw", req).await.1;
        let meta = metadata(&bytes);
        assert_eq!(meta["codemerge.nuslerp_flatten"], "false");
        assert_eq!(meta["codemerge.use_base"], use_base.to_string());
        let mut exact = Vec::with_capacity(r * n);
        for row in 0..r {
            let span = row * n..(row + 1) * n;
            exact.extend(nuslerp_of(&ms, |m| m[span.clone()].to_vec(), use_base));
        }
        let got = read_f32(&bytes, "rows");
        assert_within(
            &got,
            &exact,
            &inputs,
            &format!("per-row nuslerp, use_base {use_base}"),
        );
        if use_base {
            // Row 5 has zero deltas: colinear, the linear branch on zeros: the base.
            assert_eq!(&got[5 * n..6 * n], &ms[0][5 * n..6 * n]);
        }
    }

    // nuslerp per column (along dim 0): n columns of r elements, each split by the chunk
    // boundary (which falls inside a row).
    let mut req = json!({"method": "nuslerp", "nuslerp_flatten": false, "nuslerp_row_wise": true,
                         "strategy": "explicit", "seqs": [1, 3], "weights": [0.25, 0.75]});
    let r422 = c.post(s.url("/v1/codebooks/fw/merge")).json(&req);
    let r422 = r422.send().await.unwrap();
    assert_eq!(r422.status(), 422);
    let body: Value = r422.json().await.unwrap();
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("`wide`") && msg.contains("700000 columns"),
        "{msg}"
    );
    for use_base in [false, true] {
        req["use_base"] = json!(use_base);
        req["tensors"] = json!(["rows", "column"]);
        let bytes = merge_bytes(&c, &s, "fw", req.clone()).await.1;
        let meta = metadata(&bytes);
        assert_eq!(meta["codemerge.nuslerp_flatten"], "false");
        assert_eq!(meta["codemerge.nuslerp_row_wise"], "true");
        let mut exact = vec![0.0; r * n];
        for col in 0..n {
            let at = |m: &[f32]| (0..r).map(|row| m[row * n + col]).collect::<Vec<f32>>();
            for (row, v) in nuslerp_of(&ms, at, use_base).into_iter().enumerate() {
                exact[row * n + col] = v;
            }
        }
        let got = read_f32(&bytes, "rows");
        let what = format!("per-column nuslerp, use_base {use_base}");
        assert_within(&got, &exact, &inputs, &what);
        // `column` ([400000, 1], one column) is the same chunks in every entry and the base:
        // copied.
        assert_eq!(read_f32(&bytes, "column"), column, "{what}");
        // Per column is not per row.
        let mut rows_req = req.clone();
        rows_req.as_object_mut().unwrap().remove("nuslerp_row_wise");
        let per_row = merge_bytes(&c, &s, "fw", rows_req).await.1;
        assert_ne!(read_f32(&per_row, "rows"), got, "{what}");
    }
}
