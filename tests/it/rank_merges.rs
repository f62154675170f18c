//! The rank-based task-vector merges over HTTP (`breadcrumbs`, `breadcrumbs_ties`, `della`,
//! `della_linear`): the server's streamed merge, with its cut passes and a tensor whose rows
//! straddle a 4 MiB chunk boundary, gives the bytes of the in-memory procedure
//! (`math::merge::merge_shaped`, itself checked against float64 references in the unit
//! tests); the metadata names every parameter; the same request gives the same bytes; and bad
//! or foreign parameters are 422s that change nothing.

use crate::common::*;
use codemerge::math::dtype::FloatDtype;
use codemerge::math::merge::{merge_shaped, Method, Sparsify, TaskVector};
use codemerge::math::rng::Rng;
use serde_json::{json, Value};

/// A [ROWS, COLS] F32 tensor of 4.4 MB: two chunks, the boundary in the middle of row 1048.
const ROWS: usize = 1100;
const COLS: usize = 1000;

fn wide(seed: u64, base: Option<&[f32]>) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..ROWS * COLS)
        .map(|e| {
            let b = base.map_or(0.0, |b| b[e]);
            match (base, r.below(8)) {
                (Some(_), 0) => b, // some δ exactly 0
                _ => b + (r.normal() * 0.02) as f32,
            }
        })
        .collect()
}

fn tensor_2d(name: &str, v: &[f32]) -> T {
    let mut t = f32_tensor(name, v);
    t.shape = vec![ROWS, COLS];
    t
}

fn bytes_of(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Three checkpoints with `wide` and a 1-D `w`, and their base; returns (inputs, base) of
/// `wide`.
async fn codebook(c: &reqwest::Client, s: &Server) -> (Vec<Vec<f32>>, Vec<f32>) {
    create(c, s, "rk", json!({"fingerprint_dim": 3})).await;
    let base = wide(100, None);
    let mut inputs = Vec::new();
    for i in 0..3 {
        let x = wide(i as u64, Some(&base));
        let file = safetensors_file(&[f32_tensor("w", &W[i]), tensor_2d("wide", &x)]);
        let (st, body) = upload(c, s, "rk", entry_form(&FP[i], file)).await;
        assert_eq!(st, 201, "{body}");
        inputs.push(x);
    }
    let file = safetensors_file(&[f32_tensor("w", &BASE), tensor_2d("wide", &base)]);
    let r = c
        .put(s.url("/v1/codebooks/rk/base"))
        .body(file)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    (inputs, base)
}

fn request(extra: Value) -> Value {
    let mut req = json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [5, 3, 2]});
    req.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    req
}

fn metadata(bytes: &[u8]) -> std::collections::HashMap<String, String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    meta.metadata().clone().unwrap_or_default()
}

/// The in-memory procedure on `wide` with the weights as sent (no normalize) or summing to 1.
fn in_memory(
    sparsify: Sparsify,
    consensus: bool,
    normalize: bool,
    xs: &[Vec<f32>],
    base: &[f32],
) -> Vec<f32> {
    let m = Method::TaskVector(TaskVector {
        sparsify,
        consensus,
        scale: 1.0,
        normalize,
    });
    let w: Vec<f64> = if normalize {
        vec![0.5, 0.3, 0.2]
    } else {
        vec![5.0, 3.0, 2.0]
    };
    let xs: Vec<Vec<u8>> = xs.iter().map(|x| bytes_of(x)).collect();
    let ins: Vec<&[u8]> = xs.iter().map(|x| &x[..]).collect();
    let shape = [ROWS as u64, COLS as u64];
    let base = bytes_of(base);
    let out = merge_shaped(
        FloatDtype::F32,
        &m,
        ("wide", &shape),
        &ins,
        &w,
        Some(&base),
        1 << 16,
    )
    .unwrap();
    out.chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

#[tokio::test]
async fn breadcrumbs_over_http_cut_as_the_in_memory_procedure_and_record_their_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let (xs, base) = codebook(&c, &s).await;
    for (method, consensus) in [("breadcrumbs", false), ("breadcrumbs_ties", true)] {
        let req = request(json!({"method": method, "density": 0.3, "gamma": 0.05}));
        let (headers, bytes) = merge_bytes(&c, &s, "rk", req).await;
        assert_eq!(headers["x-codemerge-method"], method);
        let want = in_memory(
            Sparsify::Breadcrumbs {
                density: 0.3,
                gamma: 0.05,
            },
            consensus,
            false,
            &xs,
            &base,
        );
        assert!(read_f32(&bytes, "wide") == want, "{method}");
        let meta = metadata(&bytes);
        for (k, v) in [
            ("method", method),
            ("density", "0.3"),
            ("gamma", "0.05"),
            ("normalize", "false"),
            ("scale", "1.0"),
        ] {
            assert_eq!(meta[&format!("codemerge.{k}")], v, "{method} {k}");
        }
        for absent in [
            "codemerge.seed",
            "codemerge.rescale",
            "codemerge.epsilon",
            "codemerge.trim",
        ] {
            assert!(!meta.contains_key(absent), "{absent}");
        }
    }
    // The default gamma is mergekit's 0.01.
    let (_, bytes) = merge_bytes(
        &c,
        &s,
        "rk",
        request(json!({"method": "breadcrumbs", "density": 0.5})),
    )
    .await;
    assert_eq!(metadata(&bytes)["codemerge.gamma"], "0.01");
}

#[tokio::test]
async fn della_over_http_is_reproducible_and_ranks_rows_across_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let (xs, base) = codebook(&c, &s).await;
    for (method, consensus, normalize) in [("della", true, true), ("della_linear", false, false)] {
        let req = |seed: u64| {
            request(json!({"method": method, "density": 0.4, "epsilon": 0.1, "seed": seed}))
        };
        let (_, first) = merge_bytes(&c, &s, "rk", req(7)).await;
        let della = Sparsify::Della {
            density: 0.4,
            epsilon: 0.1,
            rescale: true,
            seed: 7,
        };
        let want = in_memory(della, consensus, normalize, &xs, &base);
        assert!(read_f32(&first, "wide") == want, "{method}");
        assert_eq!(merge_bytes(&c, &s, "rk", req(7)).await.1, first, "{method}");
        if consensus {
            let (_, other) = merge_bytes(&c, &s, "rk", req(8)).await;
            assert_ne!(read_f32(&other, "wide"), read_f32(&first, "wide"));
        }
        let meta = metadata(&first);
        for (k, v) in [
            ("method", method),
            ("density", "0.4"),
            ("epsilon", "0.1"),
            ("rescale", "true"),
            ("normalize", if normalize { "true" } else { "false" }),
            ("seed", "7"),
            ("mask", "della-mask/1"),
        ] {
            assert_eq!(meta[&format!("codemerge.{k}")], v, "{method} {k}");
        }
    }
}

#[tokio::test]
async fn bad_rank_merge_parameters_are_422_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "rk", json!({"fingerprint_dim": 3})).await;
    for (i, fp) in FP.iter().enumerate().take(3) {
        let (st, _) = upload(&c, &s, "rk", entry_form(fp, example_checkpoint(i))).await;
        assert_eq!(st, 201);
    }
    let r = c
        .put(s.url("/v1/codebooks/rk/base"))
        .body(example_checkpoint(0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let (_, before) = get_json(&c, &s, "/v1/codebooks/rk/entries").await;
    let cases = [
        (json!({"method": "breadcrumbs", "gamma": 1.5}), "gamma"),
        (
            json!({"method": "breadcrumbs_ties", "gamma": -0.1}),
            "gamma",
        ),
        (json!({"method": "breadcrumbs", "rescale": true}), "rescale"),
        (json!({"method": "breadcrumbs", "epsilon": 0.1}), "epsilon"),
        (json!({"method": "breadcrumbs", "trim": "model"}), "trim"),
        (json!({"method": "ties", "gamma": 0.1}), "gamma"),
        (json!({"method": "dare_ties", "epsilon": 0.1}), "epsilon"),
        (json!({"method": "della", "gamma": 0.1}), "gamma"),
        (
            json!({"method": "della", "density": 0.1, "epsilon": 0.15}),
            "epsilon",
        ),
        (
            json!({"method": "della_linear", "density": 0.9, "epsilon": 0.1}),
            "epsilon",
        ),
        (
            json!({"method": "della", "density": 0.5, "epsilon": -0.1}),
            "epsilon",
        ),
        (
            json!({"method": "della_linear", "renormalize": true}),
            "renormalize",
        ),
        (json!({"method": "della", "density": 0}), "density"),
    ];
    for (extra, mentions) in cases {
        let r = c
            .post(s.url("/v1/codebooks/rk/merge"))
            .json(&extra)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, 422, "{extra}: {body}");
        assert_eq!(
            body["error"]["code"], "invalid_parameter",
            "{extra}: {body}"
        );
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(msg.contains(mentions), "{extra}: {msg}");
    }
    for q in ["method=della&epsilon=lots", "method=breadcrumbs&gamma=2"] {
        let r = c
            .get(s.url(&format!("/v1/codebooks/rk/merged?{q}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 422, "{q}");
    }
    let (_, after) = get_json(&c, &s, "/v1/codebooks/rk/entries").await;
    assert_eq!(before, after);
    // And a good request still merges afterwards.
    merge_bytes(
        &c,
        &s,
        "rk",
        json!({"method": "della", "density": 0.5, "epsilon": 0.2}),
    )
    .await;
}

/// DELLA holds a slab (here a 1-D tensor's one row) whole to rank it: past 262,144 elements the
/// merge is refused before anything is read, and leaving the tensor out merges the rest.
#[tokio::test]
async fn della_refuses_a_slab_too_large_to_rank_and_merges_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "long", json!({"fingerprint_dim": 3})).await;
    let long = |seed: u64| -> Vec<f32> {
        let mut r = Rng::new(seed);
        (0..300_000).map(|_| (r.normal() * 0.02) as f32).collect()
    };
    for (i, fp) in FP.iter().enumerate().take(2) {
        let file = safetensors_file(&[f32_tensor("w", &W[i]), f32_tensor("long", &long(i as u64))]);
        let (st, body) = upload(&c, &s, "long", entry_form(fp, file)).await;
        assert_eq!(st, 201, "{body}");
    }
    let base = safetensors_file(&[f32_tensor("w", &BASE), f32_tensor("long", &long(9))]);
    let r = c
        .put(s.url("/v1/codebooks/long/base"))
        .body(base)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let req = json!({"method": "della", "density": 0.5});
    let r = c
        .post(s.url("/v1/codebooks/long/merge"))
        .json(&req)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(msg.contains("`long`") && msg.contains("tensors"), "{msg}");
    let req = json!({"method": "della", "density": 0.5, "tensors": ["w"]});
    let (_, bytes) = merge_bytes(&c, &s, "long", req).await;
    assert_eq!(read_f32(&bytes, "w").len(), 6);
    // Breadcrumbs' cuts need no slab: the same tensor merges.
    merge_bytes(
        &c,
        &s,
        "long",
        json!({"method": "breadcrumbs", "density": 0.5}),
    )
    .await;
}
