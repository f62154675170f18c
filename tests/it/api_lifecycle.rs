//! End to end over HTTP against the real binary: the worked example (the checkpoints of
//! README.md's walk with curl, five fingerprints) against reference values, restarts,
//! deduplication, deltas, idempotency, eviction and the selection strategies.

use crate::common::*;
use serde_json::{json, Value};

async fn example_codebook(c: &reqwest::Client, s: &Server, name: &str, extra: Value) {
    let mut cfg = json!({"fingerprint_dim": 3, "lambda": 0.5});
    cfg.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    create(c, s, name, cfg).await;
    for (i, fp) in FP.iter().enumerate() {
        let (st, body) = upload(c, s, name, entry_form(fp, example_checkpoint(i))).await;
        assert_eq!(st, 201, "{body}");
        assert_eq!(body["seq"], json!(i as u64 + 1));
    }
}

#[tokio::test]
async fn worked_example_scores_and_selection_match_the_reference_values() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    example_codebook(&c, &s, "ex", json!({})).await;

    let (st, lev) = get_json(&c, &s, "/v1/codebooks/ex/leverage?k=3").await;
    assert_eq!(st, 200);
    let want = [2.285206, 1.449733, 2.032392, 1.143591, 2.840213];
    for (i, w) in want.iter().enumerate() {
        assert_eq!(lev["scores"][i]["seq"], json!(i as u64 + 1));
        let got = lev["scores"][i]["score"].as_f64().unwrap();
        assert!((got - w).abs() < 1e-6, "score {i}: {got} vs {w}");
    }
    let top: Vec<u64> = lev["top_k"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(top, vec![5, 1, 3]);
    let weights: Vec<f64> = lev["top_k"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["weight"].as_f64().unwrap())
        .collect();
    for (g, w) in weights.iter().zip([0.396799, 0.319260, 0.283940]) {
        assert!((g - w).abs() < 1e-6, "{weights:?}");
    }

    // c = K is the codebook's top_k (the example's K = 3), not the request's k.
    example_codebook(&c, &s, "ex3", json!({"top_k": 3})).await;
    let (_, lev) = get_json(&c, &s, "/v1/codebooks/ex3/leverage?normalization=top_k&k=1").await;
    assert_eq!(lev["top_k"].as_array().unwrap().len(), 1);
    for (i, w) in [1.589840, 1.049859, 1.409219, 0.788335, 1.862653]
        .iter()
        .enumerate()
    {
        assert!(
            (lev["scores"][i]["score"].as_f64().unwrap() - w).abs() < 1e-6,
            "{lev}"
        );
    }
    let (_, lev) = get_json(&c, &s, "/v1/codebooks/ex/leverage?center=true").await;
    for (i, w) in [1.396340, 1.338429, 1.303683, 0.270558, 1.848043]
        .iter()
        .enumerate()
    {
        assert!(
            (lev["scores"][i]["score"].as_f64().unwrap() - w).abs() < 1e-6,
            "{lev}"
        );
    }
    assert_eq!(lev["center"], json!(true));

    let r: Value = c
        .post(s.url("/v1/codebooks/ex/select"))
        .json(&json!({"k": 3}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let sel: Vec<u64> = r["selected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(sel, vec![5, 1, 3]);
    let r: Value = c
        .post(s.url("/v1/codebooks/ex/select"))
        .json(&json!({"k": 3, "weights": "uniform"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!((r["selected"][0]["weight"].as_f64().unwrap() - 1.0 / 3.0).abs() < 1e-12);
}

/// The `__metadata__` of a merged file (`with` adds to the request): its keys and values.
async fn merged_metadata(
    c: &reqwest::Client,
    s: &Server,
    with: Value,
) -> (Vec<u8>, std::collections::HashMap<String, String>) {
    let mut req = json!({"strategy": "explicit", "seqs": [2, 1, 3], "weights": [3, 5, 2]});
    req.as_object_mut()
        .unwrap()
        .extend(with.as_object().unwrap().clone());
    let (_, bytes) = merge_bytes(c, s, "hf", req).await;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap_or_default();
    (bytes, meta)
}

/// A merged file keeps what loaders check in its first selected input's `__metadata__`
/// (transformers refuses a file without `format: pt`), drops the `codemerge.*` keys an input
/// had, and names every parameter that decided it. The paper preset's `renormalize: false` is
/// a setting of its own method: a `ties` request gets TIES' default, true.
#[tokio::test]
async fn merged_files_keep_the_first_inputs_metadata_and_name_every_parameter() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let cfg = json!({"fingerprint_dim": 3, "lambda": 0.5, "preset": "paper"});
    create(&c, &s, "hf", cfg).await;
    for (i, fp) in FP.iter().take(3).enumerate() {
        let source = format!("checkpoint {i}");
        let meta = [
            ("format", "pt"),
            ("source", source.as_str()),
            ("codemerge.method", "linear"),
        ];
        let tensors = [f32_tensor("w", &W[i]), i64_tensor("steps", &[i as i64, 7])];
        let file = safetensors_file_with(&tensors, &meta);
        let (st, body) = upload(&c, &s, "hf", entry_form(fp, file)).await;
        assert_eq!(st, 201, "{body}");
    }
    let base = safetensors_file(&[f32_tensor("w", &BASE), i64_tensor("steps", &[0, 0])]);
    let r = c
        .put(s.url("/v1/codebooks/hf/base"))
        .body(base)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);

    let (bytes, meta) = merged_metadata(&c, &s, json!({"method": "ties"})).await;
    // Renormalised: the values of the worked example's default `ties` (seq 2 first changes
    // only the order of the sums).
    let want = [0.928571, 0.05, 1.5, 0.428571, 2.0, -1.642857];
    assert_close(&read_f32(&bytes, "w"), &want, 1e-6);
    let expect = [
        ("format", "pt"),
        ("source", "checkpoint 1"),
        ("codemerge.method", "ties"),
        ("codemerge.selected", "[2,1,3]"),
        ("codemerge.weights", "[0.3,0.5,0.2]"),
        ("codemerge.copied", "[\"steps\"]"),
        ("codemerge.renormalize", "true"),
        ("codemerge.density", "1.0"),
        ("codemerge.scale", "1.0"),
    ];
    let want_meta: std::collections::HashMap<String, String> = expect
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    assert_eq!(meta, want_meta);

    let trimmed = json!({"method": "ties", "density": 0.5, "trim": "model"});
    let (_, meta) = merged_metadata(&c, &s, trimmed).await;
    assert_eq!(meta["codemerge.trim"], "model");
    assert_eq!(meta["codemerge.density"], "0.5");
    let (_, meta) = merged_metadata(&c, &s, json!({"density": 0.5})).await;
    assert_eq!(meta["codemerge.method"], "sign_consistent");
    assert_eq!(
        meta["codemerge.renormalize"], "false",
        "the paper preset's own method"
    );
    assert!(!meta.contains_key("codemerge.density"), "{meta:?}");
    let (_, meta) = merged_metadata(&c, &s, json!({"method": "linear"})).await;
    assert_eq!(meta["codemerge.method"], "linear");
    assert!(!meta.contains_key("codemerge.renormalize"), "{meta:?}");
    assert_eq!(meta["format"], "pt");

    // A `__metadata__` over 64 KiB is not carried; the merge still names what it computed.
    let big = "x".repeat(70 << 10);
    let tensors = [f32_tensor("w", &W[0]), i64_tensor("steps", &[9, 7])];
    let file = safetensors_file_with(&tensors, &[("format", "pt"), ("big", &big)]);
    let (st, body) = upload(&c, &s, "hf", entry_form(&FP[3], file)).await;
    assert_eq!(st, 201, "{body}");
    let req = json!({"strategy": "explicit", "seqs": [4], "weights": [1]});
    let (_, bytes) = merge_bytes(&c, &s, "hf", req).await;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap_or_default();
    assert!(
        !meta.contains_key("big") && !meta.contains_key("format"),
        "{:?}",
        meta.keys()
    );
    assert_eq!(meta["codemerge.selected"], "[4]");
}

#[tokio::test]
async fn worked_example_merges_match_the_reference_values_for_every_method() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    example_codebook(&c, &s, "ex", json!({})).await;
    let base = safetensors_file(&[f32_tensor("w", &BASE), i64_tensor("steps", &[0, 0])]);
    let r = c
        .put(s.url("/v1/codebooks/ex/base"))
        .body(base.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let got = get_bytes(&c, &s, "/v1/codebooks/ex/base").await;
    assert_eq!(got.to_vec(), base, "the base comes back byte for byte");

    let sel = json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [5, 3, 2]});
    let cases: [(Value, [f64; 6]); 6] = [
        (json!({}), [0.65, -0.575, 1.05, 0.3, 2.0, -1.3]),
        (
            json!({"renormalize": true}),
            [0.928571, -0.71875, 1.05, 0.428571, 2.0, -1.3],
        ),
        (
            json!({"method": "linear"}),
            [0.65, -0.475, 1.05, 0.15, 2.0, -1.3],
        ),
        (
            json!({"method": "ties"}),
            [0.928571, 0.05, 1.5, 0.428571, 2.0, -1.642857],
        ),
        (
            json!({"method": "ties", "density": 0.5}),
            [1.0, -1.0, 1.5, 0.5, 2.0, -2.0],
        ),
        (
            json!({"method": "ties", "density": 0.5, "scale": 0.85, "renormalize": false}),
            [0.7125, -0.7125, 1.1275, 0.2125, 2.0, -1.17],
        ),
    ];
    for (extra, want) in cases {
        let mut req = sel.clone();
        req.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let (headers, bytes) = merge_bytes(&c, &s, "ex", req.clone()).await;
        assert_eq!(
            headers["content-length"].to_str().unwrap(),
            bytes.len().to_string()
        );
        assert_eq!(headers["x-codemerge-selected"], "1,2,3");
        assert_eq!(headers["x-codemerge-weights"], "0.5,0.3,0.2");
        assert_close(&read_f32(&bytes, "w"), &want, 1e-6);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        // The integer tensor is copied from the first selected entry (seq 1 = checkpoint 0).
        assert_eq!(
            st.tensor("steps").unwrap().data(),
            &[0i64, 7]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<_>>()[..]
        );
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().clone().unwrap();
        assert_eq!(meta["codemerge.selected"], "[1,2,3]");
        assert_eq!(meta["codemerge.copied"], "[\"steps\"]");
        let method = req
            .get("method")
            .and_then(Value::as_str)
            .unwrap_or("sign_consistent");
        assert_eq!(meta["codemerge.method"], method);
    }

    // The GET form gives the same bytes as the POST form. An output enters the merge cache on
    // its second request: the first (a merge not asked for above) is computed and not kept,
    // the second computed and kept, the third answered from the cache.
    let hits = || metric(&c, &s, "codemerge_merge_cache_hits_total");
    let before = hits().await;
    let (_, posted) = merge_bytes(&c, &s, "ex", json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [4, 3, 3], "method": "linear"})).await;
    assert_eq!(hits().await, before);
    let got = c
        .get(s.url(
            "/v1/codebooks/ex/merged?strategy=explicit&seqs=1,2,3&weights=4,3,3&method=linear",
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(got.status(), 200);
    assert_eq!(got.bytes().await.unwrap().to_vec(), posted);
    assert_eq!(hits().await, before, "the second request is computed too");
    let (_, again) = merge_bytes(&c, &s, "ex", json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [4, 3, 3], "method": "linear"})).await;
    assert_eq!(again, posted);
    assert_eq!(hits().await, before + 1.0);
    // Other weights are another merge.
    let (_, other) = merge_bytes(&c, &s, "ex", json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [1, 1, 1], "method": "linear"})).await;
    assert_ne!(other, posted);
    assert_eq!(hits().await, before + 1.0);

    // Restricting to some tensors.
    let (_, only) = merge_bytes(&c, &s, "ex", json!({"tensors": ["w*"]})).await;
    let st = safetensors::SafeTensors::deserialize(&only).unwrap();
    assert_eq!(st.names(), vec!["w"]);
}

#[tokio::test]
async fn a_restart_and_a_kill_keep_every_acknowledged_entry_and_answer() {
    let dir = tempfile::tempdir().unwrap();
    let c = client();
    let s = Server::start(dir.path());
    example_codebook(&c, &s, "ex", json!({"top_k": 3})).await;
    let (_, before) = get_json(&c, &s, "/v1/codebooks/ex/leverage").await;
    let (_, merged_before) = merge_bytes(&c, &s, "ex", json!({})).await;
    assert!(s.stop().success());

    let s = Server::start(dir.path());
    let (_, after) = get_json(&c, &s, "/v1/codebooks/ex/leverage").await;
    assert_eq!(before, after);
    let (_, merged_after) = merge_bytes(&c, &s, "ex", json!({})).await;
    assert_eq!(merged_before, merged_after);

    // kill -9 right after an acknowledged write: it is there after the restart.
    let (st, body) = upload(
        &c,
        &s,
        "ex",
        entry_form(&[0.5, 0.5, 0.5], example_checkpoint(1)),
    )
    .await;
    assert_eq!(st, 201);
    assert_eq!(body["seq"], 6);
    s.kill9();
    let s = Server::start(dir.path());
    let (st, e) = get_json(&c, &s, "/v1/codebooks/ex/entries/6").await;
    assert_eq!(st, 200, "{e}");
    let got = get_bytes(&c, &s, "/v1/codebooks/ex/entries/6/checkpoint").await;
    assert_eq!(got.to_vec(), example_checkpoint(1));
    let (_, fp) = get_json(&c, &s, "/v1/codebooks/ex/entries/6/fingerprint").await;
    assert_eq!(fp["fingerprint"], json!([0.5, 0.5, 0.5]));
    // Seqs are never reused, also across restarts.
    let (_, body) = upload(
        &c,
        &s,
        "ex",
        entry_form(&[0.1, 0.2, 0.3], example_checkpoint(2)),
    )
    .await;
    assert_eq!(body["seq"], 7);
}

#[tokio::test]
async fn codebooks_are_created_once_listed_and_deleted_with_their_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let put = |cfg: Value| c.put(s.url("/v1/codebooks/a")).json(&cfg).send();
    assert_eq!(
        put(json!({"fingerprint_dim": 3})).await.unwrap().status(),
        201
    );
    assert_eq!(
        put(json!({"fingerprint_dim": 3})).await.unwrap().status(),
        200
    );
    let r = put(json!({"fingerprint_dim": 4})).await.unwrap();
    assert_eq!(r.status(), 409);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "config_conflict");
    create(
        &c,
        &s,
        "b",
        json!({"preset": "released", "fingerprint_dim": 3}),
    )
    .await;
    let (_, list) = get_json(&c, &s, "/v1/codebooks").await;
    let names: Vec<&str> = list["codebooks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, vec!["a", "b"]);
    assert_eq!(list["codebooks"][1]["config"]["method"], "ties");

    // Two codebooks share a chunk; deleting one keeps it, deleting both frees everything.
    for name in ["a", "b"] {
        let (st, _) = upload(
            &c,
            &s,
            name,
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)),
        )
        .await;
        assert_eq!(st, 201);
    }
    let shared = chunk_files(dir.path());
    assert!(!shared.is_empty());
    assert_eq!(
        c.delete(s.url("/v1/codebooks/a"))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(get_json(&c, &s, "/v1/codebooks/a").await.0, 404);
    assert_eq!(
        chunk_files(dir.path()),
        shared,
        "b still references every chunk"
    );
    let r = c
        .get(s.url("/v1/codebooks/b/entries/1/checkpoint"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.bytes().await.unwrap().to_vec(), example_checkpoint(0));
    assert_eq!(
        c.delete(s.url("/v1/codebooks/b"))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert!(
        chunk_files(dir.path()).is_empty(),
        "no orphan chunks: {:?}",
        chunk_files(dir.path())
    );
}

#[tokio::test]
async fn entries_page_in_seq_order_and_deleting_one_frees_its_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    example_codebook(&c, &s, "ex", json!({})).await;
    let (_, p1) = get_json(&c, &s, "/v1/codebooks/ex/entries?limit=2").await;
    let seqs = |p: &Value| {
        p["entries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["seq"].as_u64().unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(seqs(&p1), vec![1, 2]);
    assert_eq!(p1["next"], 2);
    let (_, p2) = get_json(&c, &s, "/v1/codebooks/ex/entries?after=2&limit=2").await;
    assert_eq!(seqs(&p2), vec![3, 4]);
    let (_, p3) = get_json(&c, &s, "/v1/codebooks/ex/entries?after=4&limit=2").await;
    assert_eq!(seqs(&p3), vec![5]);
    assert_eq!(p3["next"], Value::Null);

    assert_eq!(
        c.delete(s.url("/v1/codebooks/ex/entries/3"))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(get_json(&c, &s, "/v1/codebooks/ex/entries/3").await.0, 404);
    let (_, lev) = get_json(&c, &s, "/v1/codebooks/ex/leverage").await;
    assert_eq!(lev["n"], 4);
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/ex").await;
    assert_eq!(cb["stats"]["entries"], 4);
    for seq in [1, 2, 4, 5] {
        assert_eq!(
            c.delete(s.url(&format!("/v1/codebooks/ex/entries/{seq}")))
                .send()
                .await
                .unwrap()
                .status(),
            204
        );
    }
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/ex").await;
    assert_eq!(cb["stats"]["entries"], 0);
    // Only the codebook's schema chunk is left.
    assert_eq!(chunk_files(dir.path()).len(), 1, "{cb}");
}

#[tokio::test]
async fn identical_tensors_are_stored_once_and_a_delta_upload_stores_only_what_changed() {
    let dir = tempfile::tempdir().unwrap();
    // Deduplication alone: compressed, the backbone would take less than its bytes.
    let s = Server::start_with(dir.path(), &["--compress", "none"]);
    let c = client();
    create(&c, &s, "d", json!({"fingerprint_dim": 2})).await;
    let backbone: Vec<f32> = (0..250_000).map(|i| (i as f32).sin()).collect();
    let head = |x: f32| vec![x; 1000];
    let full = |x: f32| {
        safetensors_file(&[
            f32_tensor("backbone", &backbone),
            f32_tensor("head", &head(x)),
        ])
    };
    let (st, first) = upload(&c, &s, "d", entry_form(&[1.0, 0.0], full(1.0))).await;
    assert_eq!(st, 201);
    assert!(first["stored_bytes"].as_u64().unwrap() >= 1_000_000);
    // Same backbone, new head: only the head's chunk (and a little header/manifest) is new.
    let (_, second) = upload(&c, &s, "d", entry_form(&[0.0, 1.0], full(2.0))).await;
    let new = second["stored_bytes"].as_u64().unwrap();
    assert!(new < 20_000, "stored {new} new bytes for a 4 KB change");
    // A delta: only `head`, the rest inherited from entry 1.
    let delta = safetensors_file(&[f32_tensor("head", &head(3.0))]);
    let form = entry_form(&[1.0, 1.0], delta).text("parent", "1");
    let (st, third) = upload(&c, &s, "d", form).await;
    assert_eq!(st, 201, "{third}");
    assert!(third["stored_bytes"].as_u64().unwrap() < 20_000);
    assert_eq!(third["logical_bytes"], first["logical_bytes"]);
    let got = get_bytes(&c, &s, "/v1/codebooks/d/entries/3/checkpoint").await;
    assert_eq!(read_f32(&got, "backbone"), backbone);
    assert_eq!(read_f32(&got, "head"), head(3.0));
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/d").await;
    let logical = cb["stats"]["logical_bytes"].as_u64().unwrap();
    let stored = cb["stats"]["stored_bytes"].as_u64().unwrap();
    assert!(stored * 2 < logical, "dedup: stored {stored} of {logical}");
    // The merge of the three has the shared backbone exactly.
    let (_, m) = merge_bytes(&c, &s, "d", json!({"strategy": "recent", "k": 3})).await;
    assert_eq!(read_f32(&m, "backbone"), backbone);
    assert_close(&read_f32(&m, "head"), &vec![2.0; 1000], 1e-6);
}

#[tokio::test]
async fn an_idempotency_key_returns_the_first_entry_and_refuses_other_content() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "k", json!({"fingerprint_dim": 3})).await;
    let form = || entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).text("key", "job-7-step-1");
    let (st, a) = upload(&c, &s, "k", form()).await;
    assert_eq!(st, 201);
    let (st, b) = upload(&c, &s, "k", form()).await;
    assert_eq!(st, 200);
    assert_eq!(a["seq"], b["seq"]);
    let other = entry_form(&[1.0, 2.0, 4.0], example_checkpoint(0)).text("key", "job-7-step-1");
    let (st, e) = upload(&c, &s, "k", other).await;
    assert_eq!(st, 409);
    assert_eq!(e["error"]["code"], "idempotency_conflict");
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/k").await;
    assert_eq!(cb["stats"]["entries"], 1);
}

#[tokio::test]
async fn capacity_evicts_the_oldest_or_the_lowest_leverage_entry() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    example_codebook(&c, &s, "old", json!({"capacity": 3, "eviction": "oldest"})).await;
    let (_, p) = get_json(&c, &s, "/v1/codebooks/old/entries").await;
    let seqs: Vec<u64> = p["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, vec![3, 4, 5]);

    // lowest_leverage with the worked example: after the 4th insert (scores over rows 1..4)
    // and the 5th, the evicted entries are the lowest-scored ones, computed here by hand with
    // the same formula over the rows present at each step.
    create(
        &c,
        &s,
        "lev",
        json!({"fingerprint_dim": 3, "lambda": 0.5, "capacity": 4}),
    )
    .await;
    let mut evicted = Vec::new();
    for (i, fp) in FP.iter().enumerate() {
        let (st, body) = upload(&c, &s, "lev", entry_form(fp, example_checkpoint(i))).await;
        assert_eq!(st, 201);
        evicted.extend(
            body["evicted"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap()),
        );
    }
    // At the 5th insert all five rows are scored: the worked example says seq 4 is lowest.
    assert_eq!(evicted, vec![4]);
    let (_, lev) = get_json(&c, &s, "/v1/codebooks/lev/leverage").await;
    assert_eq!(lev["n"], 4);
}

#[tokio::test]
async fn strategies_recent_random_kmeanspp_and_explicit_select_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    example_codebook(&c, &s, "ex", json!({})).await;
    let select = |req: Value| {
        let c = c.clone();
        let url = s.url("/v1/codebooks/ex/select");
        async move {
            let r = c.post(url).json(&req).send().await.unwrap();
            assert_eq!(r.status(), 200, "{req}");
            let v: Value = r.json().await.unwrap();
            v["selected"]
                .as_array()
                .unwrap()
                .iter()
                .map(|e| (e["seq"].as_u64().unwrap(), e["weight"].as_f64().unwrap()))
                .collect::<Vec<_>>()
        }
    };
    let recent = select(json!({"strategy": "recent", "k": 2})).await;
    assert_eq!(recent, vec![(5, 0.5), (4, 0.5)]);
    let r1 = select(json!({"strategy": "random", "k": 3, "seed": 11})).await;
    let r2 = select(json!({"strategy": "random", "k": 3, "seed": 11})).await;
    assert_eq!(r1, r2);
    let mut distinct: Vec<u64> = r1.iter().map(|x| x.0).collect();
    distinct.sort();
    distinct.dedup();
    assert_eq!(distinct.len(), 3);
    let k1 = select(json!({"strategy": "kmeans++", "k": 3, "seed": 5})).await;
    let k2 = select(json!({"strategy": "kmeanspp", "k": 3, "seed": 5})).await;
    assert_eq!(k1, k2);
    assert_eq!(k1.len(), 3);
    let all = select(json!({"strategy": "recent", "k": 10})).await;
    assert_eq!(all.len(), 5, "n <= k selects everything");
    let ex = select(json!({"strategy": "explicit", "seqs": [2, 4], "weights": [1, 3]})).await;
    assert_eq!(ex, vec![(2, 0.25), (4, 0.75)]);
    // `+` is a space in a query string: kmeans++ arrives as "kmeans  " and still works.
    let r = c
        .get(s.url("/v1/codebooks/ex/merged?strategy=kmeans++&k=2&seed=5"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn features_are_projected_with_the_codebooks_seed() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(
        &c,
        &s,
        "f",
        json!({"fingerprint_dim": 16, "feature_dim": 100, "projection": "gaussian", "seed": 3}),
    )
    .await;
    let features: Vec<f32> = (0..100).map(|i| (i as f32 * 0.1).cos()).collect();
    let bytes: Vec<u8> = features.iter().flat_map(|v| v.to_le_bytes()).collect();
    let form = reqwest::multipart::Form::new()
        .part(
            "features",
            reqwest::multipart::Part::bytes(bytes)
                .mime_str("application/octet-stream")
                .unwrap(),
        )
        .part(
            "checkpoint",
            reqwest::multipart::Part::bytes(example_checkpoint(0)),
        );
    let (st, body) = upload(&c, &s, "f", form).await;
    assert_eq!(st, 201, "{body}");
    let (_, fp) = get_json(&c, &s, "/v1/codebooks/f/entries/1/fingerprint").await;
    let z: Vec<f32> = fp["fingerprint"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(z.len(), 16);
    // The same projection computed in-process from the same seed.
    let p = codemerge::math::projection::Projection::new(
        codemerge::math::projection::ProjectionKind::Gaussian,
        3,
        100,
        16,
        1 << 20,
    )
    .unwrap();
    let want = p.project(&features).unwrap();
    assert_eq!(z, want);
    // E|z|^2 = |f|^2 only on average; here just check it is the right order of magnitude.
    let norm_z: f64 = z.iter().map(|v| (*v as f64).powi(2)).sum();
    let norm_f: f64 = features.iter().map(|v| (*v as f64).powi(2)).sum();
    assert!(norm_z > 0.2 * norm_f && norm_z < 5.0 * norm_f);
}

/// An upload that started before its codebook was deleted finishes with 404 and does not bring
/// the codebook back, in memory or after a restart.
#[tokio::test]
async fn an_upload_finishing_after_its_codebook_was_deleted_is_404_and_stores_nothing() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "gone", json!({"fingerprint_dim": 3})).await;
    let (fp, file) = ("[1.0, 2.0, 3.0]", example_checkpoint(0));
    let cut = 200;
    let mut sock = partial_upload(&s, "gone", fp, &file, cut);
    let st = c.delete(s.url("/v1/codebooks/gone")).send().await.unwrap();
    assert_eq!(st.status(), 204);
    sock.write_all(&entry_body(fp, &file)[cut..]).unwrap();
    // Keep-alive: read what arrives until the server goes quiet.
    sock.set_read_timeout(Some(std::time::Duration::from_secs(2)))
        .unwrap();
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    while !answer.ends_with(b"}") {
        match sock.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => answer.extend_from_slice(&buf[..n]),
        }
    }
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 404"), "{answer}");
    assert!(answer.contains("codebook_not_found"), "{answer}");
    assert_eq!(get_json(&c, &s, "/v1/codebooks/gone").await.0, 404);
    assert!(s.stop().success());
    let s = Server::start(dir.path());
    let (st, list) = get_json(&c, &s, "/v1/codebooks").await;
    assert_eq!(st, 200);
    assert_eq!(list["codebooks"], json!([]), "{list}");
    assert!(chunk_files(dir.path()).is_empty());
}
