//! The task-vector merges over HTTP (`task_arithmetic`, `dare_linear`, `dare_ties`): their
//! request parameters (mergekit's names, the seed, weights as sent without `normalize`) against
//! values computed here from the definitions, the metadata they record, reproducible and
//! seed-dependent bytes through the merge cache, and the 422s for bad parameters.

use crate::common::*;
use codemerge::math::rng::Rng;
use serde_json::{json, Value};

/// Elements of the second, larger tensor: enough for masks with different seeds to differ.
const BIG: usize = 20_000;

fn big(seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..BIG).map(|_| (r.normal() * 0.02) as f32).collect()
}

/// The worked example's checkpoints with a `big` tensor, and a base; a codebook `nobase` too.
async fn codebook(c: &reqwest::Client, s: &Server) {
    create(c, s, "tv", json!({"fingerprint_dim": 3})).await;
    for i in 0..3 {
        let file = safetensors_file(&[f32_tensor("w", &W[i]), f32_tensor("big", &big(i as u64))]);
        let (st, body) = upload(c, s, "tv", entry_form(&FP[i], file)).await;
        assert_eq!(st, 201, "{body}");
    }
    let base = safetensors_file(&[f32_tensor("w", &BASE), f32_tensor("big", &big(9))]);
    let r = c
        .put(s.url("/v1/codebooks/tv/base"))
        .body(base)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    create(c, s, "nobase", json!({"fingerprint_dim": 3})).await;
    let (st, _) = upload(c, s, "nobase", entry_form(&FP[0], example_checkpoint(0))).await;
    assert_eq!(st, 201);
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

/// base + scale · Σ w_i (x_i − base) / (Σ w_i with normalize), on the worked example's `w`.
fn task_arithmetic(w: &[f64], scale: f64, normalize: bool) -> Vec<f64> {
    let sum: f64 = w.iter().sum();
    (0..6)
        .map(|e| {
            let b = BASE[e] as f64;
            let mixed: f64 = (0..3).map(|i| w[i] * (W[i][e] - BASE[e]) as f64).sum();
            b + scale * if normalize { mixed / sum } else { mixed }
        })
        .collect()
}

#[tokio::test]
async fn task_arithmetic_takes_mergekits_parameters_and_records_them() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    codebook(&c, &s).await;

    // Without normalize (mergekit's default) the weights are used as sent.
    let (headers, bytes) =
        merge_bytes(&c, &s, "tv", request(json!({"method": "task_arithmetic"}))).await;
    assert_close(
        &read_f32(&bytes, "w"),
        &task_arithmetic(&[5.0, 3.0, 2.0], 1.0, false),
        1e-5,
    );
    assert_eq!(headers["x-codemerge-weights"], "5,3,2");
    assert_eq!(headers["x-codemerge-method"], "task_arithmetic");
    let meta = metadata(&bytes);
    assert_eq!(meta["codemerge.method"], "task_arithmetic");
    assert_eq!(meta["codemerge.weights"], "[5.0,3.0,2.0]");
    assert_eq!(meta["codemerge.normalize"], "false");
    assert_eq!(meta["codemerge.scale"], "1.0");
    for absent in [
        "codemerge.renormalize",
        "codemerge.seed",
        "codemerge.rescale",
    ] {
        assert!(!meta.contains_key(absent), "{absent}: {meta:?}");
    }

    // normalize divides by the weights' sum; scale is mergekit's lambda.
    let req = request(json!({"method": "task_arithmetic", "normalize": true, "scale": 0.5}));
    let (headers, bytes) = merge_bytes(&c, &s, "tv", req).await;
    assert_close(
        &read_f32(&bytes, "w"),
        &task_arithmetic(&[0.5, 0.3, 0.2], 0.5, true),
        1e-6,
    );
    assert_eq!(headers["x-codemerge-weights"], "0.5,0.3,0.2");
    assert_eq!(metadata(&bytes)["codemerge.normalize"], "true");

    // The same from query parameters.
    let q = "/v1/codebooks/tv/merged?strategy=explicit&seqs=1,2,3&weights=5,3,2\
             &method=task_arithmetic&normalize=true&scale=0.5";
    assert_eq!(get_bytes(&c, &s, q).await, bytes);

    // dare_linear at density 1 drops nothing: task_arithmetic's values.
    let req = request(json!({"method": "dare_linear", "density": 1.0, "seed": 3}));
    let (_, dl) = merge_bytes(&c, &s, "tv", req).await;
    assert_eq!(
        read_f32(&dl, "w"),
        read_f32(
            &merge_bytes(&c, &s, "tv", request(json!({"method": "task_arithmetic"})))
                .await
                .1,
            "w"
        )
    );
    let meta = metadata(&dl);
    assert_eq!(
        (
            meta["codemerge.density"].as_str(),
            meta["codemerge.rescale"].as_str()
        ),
        ("1.0", "true")
    );
    assert!(
        !meta.contains_key("codemerge.seed"),
        "nothing is drawn at density 1"
    );
}

#[tokio::test]
async fn dare_merges_are_reproducible_and_follow_the_seed() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    codebook(&c, &s).await;
    for method in ["dare_linear", "dare_ties"] {
        let req = |seed: u64| request(json!({"method": method, "density": 0.3, "seed": seed}));
        let (_, first) = merge_bytes(&c, &s, "tv", req(7)).await;
        // Again (from the merge cache, or computed again: the same bytes either way).
        assert_eq!(merge_bytes(&c, &s, "tv", req(7)).await.1, first, "{method}");
        let (_, other) = merge_bytes(&c, &s, "tv", req(8)).await;
        assert_ne!(read_f32(&other, "big"), read_f32(&first, "big"), "{method}");
        let meta = metadata(&first);
        assert_eq!(meta["codemerge.seed"], "7");
        assert_eq!(meta["codemerge.mask"], "dare-mask/1");
        assert_eq!(meta["codemerge.density"], "0.3");
        // About 30% of each δ survives: the merged δ is non-zero where any input kept its own
        // (1 − 0.7³ = 65.7% of the elements for three inputs), within 5 binomial sd.
        let (merged, base) = (read_f32(&first, "big"), big(9));
        let changed = merged.iter().zip(&base).filter(|(m, b)| m != b).count() as f64;
        let sd = (BIG as f64 * 0.657 * 0.343).sqrt();
        assert!(
            (changed - 0.657 * BIG as f64).abs() < 5.0 * sd,
            "{method}: {changed}"
        );
    }
    // dare_ties at density 1 is ties (normalize = renormalize).
    let dt = request(json!({"method": "dare_ties", "density": 1.0, "normalize": true}));
    let ties = request(json!({"method": "ties", "density": 1.0, "renormalize": true}));
    let (a, b) = (
        merge_bytes(&c, &s, "tv", dt).await.1,
        merge_bytes(&c, &s, "tv", ties).await.1,
    );
    assert_eq!(read_f32(&a, "big"), read_f32(&b, "big"));
    assert_eq!(read_f32(&a, "w"), read_f32(&b, "w"));
}

#[tokio::test]
async fn bad_task_vector_parameters_are_422() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    codebook(&c, &s).await;
    let cases: [(&str, Value, &str, &str); 10] = [
        (
            "tv",
            json!({"method": "dare_linear", "density": 0}),
            "invalid_parameter",
            "density",
        ),
        (
            "tv",
            json!({"method": "dare_ties", "density": 1.5}),
            "invalid_parameter",
            "density",
        ),
        (
            "tv",
            json!({"method": "dare_ties", "density": -0.1}),
            "invalid_parameter",
            "density",
        ),
        (
            "tv",
            json!({"method": "task_arithmetic", "renormalize": true}),
            "invalid_parameter",
            "renormalize",
        ),
        (
            "tv",
            json!({"method": "task_arithmetic", "rescale": false}),
            "invalid_parameter",
            "rescale",
        ),
        (
            "tv",
            json!({"method": "ties", "normalize": true}),
            "invalid_parameter",
            "normalize",
        ),
        (
            "tv",
            json!({"method": "linear", "rescale": true}),
            "invalid_parameter",
            "rescale",
        ),
        (
            "tv",
            json!({"method": "dare_ties", "rescale": true, "renormalize": false}),
            "invalid_parameter",
            "renormalize",
        ),
        (
            "nobase",
            json!({"method": "task_arithmetic"}),
            "base_required",
            "base",
        ),
        (
            "nobase",
            json!({"method": "dare_ties", "density": 0.5}),
            "base_required",
            "base",
        ),
    ];
    for (name, extra, code, mentions) in cases {
        let r = c
            .post(s.url(&format!("/v1/codebooks/{name}/merge")))
            .json(&extra)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, 422, "{extra}: {body}");
        assert_eq!(body["error"]["code"], code, "{extra}: {body}");
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(msg.contains(mentions), "{extra}: {msg}");
    }
    let r = c
        .get(s.url("/v1/codebooks/tv/merged?method=dare_linear&rescale=maybe"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
}
