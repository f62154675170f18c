//! Every bad input gets a 4xx with the one error body and a message, and changes nothing stored
//! (README.md's promise; the codes and statuses are api/openapi.yaml's `ErrorCode`): the
//! codebook, its entries and the chunk files are the same before and after.

use crate::common::*;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

/// Everything a client or the disk can see of the store.
async fn snapshot(c: &reqwest::Client, s: &Server) -> (Value, Vec<Value>, Vec<std::path::PathBuf>) {
    let (_, list) = get_json(c, s, "/v1/codebooks").await;
    let mut entries = Vec::new();
    for cb in list["codebooks"].as_array().unwrap() {
        let name = cb["name"].as_str().unwrap();
        entries.push(
            get_json(c, s, &format!("/v1/codebooks/{name}/entries"))
                .await
                .1,
        );
    }
    (list, entries, chunk_files(&s.data_dir))
}

async fn expect_error(resp: reqwest::Response, status: u16, code: &str) -> String {
    let got = resp.status().as_u16();
    let body: Value = resp.json().await.unwrap_or(Value::Null);
    assert_eq!(got, status, "wanted {status} {code}, got {got}: {body}");
    assert_eq!(body["error"]["code"], code, "{body}");
    let msg = body["error"]["message"].as_str().unwrap_or("").to_string();
    assert!(msg.len() > 10, "a message a person can act on: {body}");
    msg
}

struct Fixture {
    s: Server,
    c: reqwest::Client,
    _dir: tempfile::TempDir,
}

/// A codebook `cb` (d' = 3) with two entries and a codebook `nobase` with one.
async fn fixture(extra: &[&str]) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), extra);
    let c = client();
    create(&c, &s, "cb", json!({"fingerprint_dim": 3})).await;
    for (i, fp) in FP.iter().take(2).enumerate() {
        let (st, _) = upload(&c, &s, "cb", entry_form(fp, example_checkpoint(i))).await;
        assert_eq!(st, 201);
    }
    create(&c, &s, "empty", json!({"fingerprint_dim": 3})).await;
    Fixture { s, c, _dir: dir }
}

async fn post_entry(f: &Fixture, name: &str, form: Form) -> reqwest::Response {
    f.c.post(f.s.url(&format!("/v1/codebooks/{name}/entries")))
        .multipart(form)
        .send()
        .await
        .unwrap()
}

fn with_header_len(file: &[u8], n: u64) -> Vec<u8> {
    let mut v = file.to_vec();
    v[..8].copy_from_slice(&n.to_le_bytes());
    v
}

#[tokio::test]
async fn bad_checkpoints_are_rejected_and_store_nothing() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    let good = example_checkpoint(0);
    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let mut trailing = good.clone();
    trailing.extend_from_slice(b"junk");
    let mut nan = example_checkpoint(0);
    // Make the first value of `w` a NaN: its bytes start at its begin offset in the data section.
    let (_, meta) = safetensors::SafeTensors::read_metadata(&good).unwrap();
    let w_at = 8 + header_len + meta.info("w").unwrap().data_offsets.0;
    nan[w_at..w_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let mut gapped = String::from_utf8(good[8..8 + header_len].to_vec()).unwrap();
    gapped = gapped.replacen("[0,24]", "[8,32]", 1);
    let gapped_file = {
        let mut v = (gapped.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(gapped.as_bytes());
        v.extend_from_slice(&good[8 + header_len..]);
        v
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "garbage",
            b"this is not a safetensors file".to_vec(),
            "invalid_safetensors",
        ),
        (
            "truncated",
            good[..good.len() - 3].to_vec(),
            "invalid_safetensors",
        ),
        ("trailing bytes", trailing, "invalid_safetensors"),
        (
            "huge header length",
            with_header_len(&good, 1 << 40),
            "invalid_safetensors",
        ),
        (
            "header length beyond the file",
            with_header_len(&good, good.len() as u64),
            "invalid_safetensors",
        ),
        ("NaN in a float tensor", nan, "non_finite_value"),
        (
            "schema differs",
            safetensors_file(&[f32_tensor("w", &[1.0; 5]), i64_tensor("steps", &[0, 0])]),
            "schema_mismatch",
        ),
        (
            "missing tensor",
            safetensors_file(&[f32_tensor("w", &[1.0; 6])]),
            "schema_mismatch",
        ),
        (
            "extra tensor",
            safetensors_file(&[
                f32_tensor("w", &[1.0; 6]),
                i64_tensor("steps", &[0, 0]),
                f32_tensor("x", &[1.0]),
            ]),
            "schema_mismatch",
        ),
    ];
    if gapped_file != good {
        let r = post_entry(&f, "cb", entry_form(&[1.0, 2.0, 3.0], gapped_file)).await;
        expect_error(r, 422, "invalid_safetensors").await;
    }
    for (what, file, code) in cases {
        let r = post_entry(&f, "cb", entry_form(&[1.0, 2.0, 3.0], file)).await;
        let msg = expect_error(r, 422, code).await;
        if code == "schema_mismatch" {
            assert!(
                msg.contains('`'),
                "{what}: the message names the tensor: {msg}"
            );
        }
        assert_eq!(
            snapshot(&f.c, &f.s).await,
            before,
            "{what} changed the store"
        );
    }
}

#[tokio::test]
async fn bad_fingerprints_features_and_parts_are_rejected_and_store_nothing() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    let ck = || Part::bytes(example_checkpoint(0));
    let nan_bytes: Vec<u8> = [1.0f32, f32::NAN, 2.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let inf_bytes: Vec<u8> = [1.0f32, f32::INFINITY, 2.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let cases: Vec<(&str, Form, &str)> = vec![
        (
            "wrong length",
            entry_form(&[1.0, 2.0], example_checkpoint(0)),
            "invalid_fingerprint",
        ),
        (
            "not JSON",
            Form::new()
                .text("fingerprint", "[1, 2,")
                .part("checkpoint", ck()),
            "invalid_fingerprint",
        ),
        (
            "NaN bytes",
            Form::new()
                .part(
                    "fingerprint",
                    Part::bytes(nan_bytes)
                        .mime_str("application/octet-stream")
                        .unwrap(),
                )
                .part("checkpoint", ck()),
            "non_finite_value",
        ),
        (
            "inf bytes",
            Form::new()
                .part(
                    "fingerprint",
                    Part::bytes(inf_bytes)
                        .mime_str("application/octet-stream")
                        .unwrap(),
                )
                .part("checkpoint", ck()),
            "non_finite_value",
        ),
        (
            "ragged bytes",
            Form::new()
                .part(
                    "fingerprint",
                    Part::bytes(vec![0u8; 7])
                        .mime_str("application/octet-stream")
                        .unwrap(),
                )
                .part("checkpoint", ck()),
            "invalid_fingerprint",
        ),
        (
            "overflowing f32",
            Form::new()
                .text("fingerprint", "[1e39, 0, 0]")
                .part("checkpoint", ck()),
            "non_finite_value",
        ),
        (
            "features without feature_dim",
            Form::new()
                .text("features", "[1, 2, 3]")
                .part("checkpoint", ck()),
            "invalid_upload",
        ),
        (
            "no fingerprint",
            Form::new().part("checkpoint", ck()),
            "invalid_upload",
        ),
        (
            "no checkpoint",
            Form::new().text("fingerprint", "[1,2,3]"),
            "invalid_upload",
        ),
        (
            "unknown parent",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).text("parent", "99"),
            "invalid_upload",
        ),
        (
            "parent base without a base",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).text("parent", "base"),
            "base_not_found",
        ),
        (
            "metadata not an object",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).text("metadata", "[1]"),
            "invalid_upload",
        ),
        (
            "metadata too big",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0))
                .text("metadata", format!("{{\"a\":\"{}\"}}", "x".repeat(70_000))),
            "payload_too_large",
        ),
        (
            "unknown part",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).text("colour", "red"),
            "invalid_upload",
        ),
        (
            "two checkpoints",
            entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)).part("checkpoint", ck()),
            "invalid_upload",
        ),
    ];
    for (what, form, code) in cases {
        let r = post_entry(&f, "cb", form).await;
        let status = if code == "payload_too_large" {
            413
        } else if code == "base_not_found" {
            404
        } else {
            422
        };
        expect_error(r, status, code).await;
        assert_eq!(
            snapshot(&f.c, &f.s).await,
            before,
            "{what} changed the store"
        );
    }
}

#[tokio::test]
async fn unknown_codebooks_entries_and_bad_names_are_404_and_400() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    let get = |p: &str| f.c.get(f.s.url(p)).send();
    expect_error(
        get("/v1/codebooks/nope").await.unwrap(),
        404,
        "codebook_not_found",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/entries/99").await.unwrap(),
        404,
        "entry_not_found",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/entries/99/checkpoint").await.unwrap(),
        404,
        "entry_not_found",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/entries/99/fingerprint")
            .await
            .unwrap(),
        404,
        "entry_not_found",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/entries/abc").await.unwrap(),
        400,
        "invalid_request",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/base").await.unwrap(),
        404,
        "base_not_found",
    )
    .await;
    expect_error(
        get("/v1/codebooks/.hidden").await.unwrap(),
        400,
        "invalid_name",
    )
    .await;
    expect_error(get("/v1/nothing-here").await.unwrap(), 404, "not_found").await;
    let r = post_entry(
        &f,
        "nope",
        entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)),
    )
    .await;
    expect_error(r, 404, "codebook_not_found").await;
    expect_error(
        f.c.delete(f.s.url("/v1/codebooks/cb/entries/99"))
            .send()
            .await
            .unwrap(),
        404,
        "entry_not_found",
    )
    .await;
    expect_error(
        f.c.delete(f.s.url("/v1/codebooks/nope"))
            .send()
            .await
            .unwrap(),
        404,
        "codebook_not_found",
    )
    .await;
    let long = "a".repeat(129);
    expect_error(
        f.c.put(f.s.url(&format!("/v1/codebooks/{long}")))
            .json(&json!({}))
            .send()
            .await
            .unwrap(),
        400,
        "invalid_name",
    )
    .await;
    assert_eq!(snapshot(&f.c, &f.s).await, before);
}

#[tokio::test]
async fn bad_configs_are_rejected_and_create_nothing() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    for cfg in [
        json!({"lambda": 0}),
        json!({"lambda": -1}),
        json!({"density": 0}),
        json!({"density": 1.5}),
        json!({"top_k": 0}),
        json!({"fingerprint_dim": 0}),
        json!({"capacity": 0}),
        json!({"method": "average"}),
        json!({"lamda": 0.1}),
        json!({"preset": "fancy"}),
        json!({"feature_dim": 1000000, "fingerprint_dim": 1024, "projection": "gaussian"}),
    ] {
        let r =
            f.c.put(f.s.url("/v1/codebooks/newone"))
                .json(&cfg)
                .send()
                .await
                .unwrap();
        let msg = expect_error(r, 422, "invalid_config").await;
        if cfg.get("projection").is_some() {
            assert!(
                msg.contains("srht"),
                "a too-large gaussian suggests srht: {msg}"
            );
        }
    }
    let r =
        f.c.put(f.s.url("/v1/codebooks/newone"))
            .body("{not json")
            .send()
            .await
            .unwrap();
    expect_error(r, 422, "invalid_config").await;
    assert_eq!(snapshot(&f.c, &f.s).await, before);
}

#[tokio::test]
async fn bad_selections_and_merges_are_rejected() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    let merge = |name: &str, req: Value| {
        f.c.post(f.s.url(&format!("/v1/codebooks/{name}/merge")))
            .json(&req)
            .send()
    };
    let select = |req: Value| {
        f.c.post(f.s.url("/v1/codebooks/cb/select"))
            .json(&req)
            .send()
    };
    expect_error(
        select(json!({"strategy": "best"})).await.unwrap(),
        422,
        "unsupported_strategy",
    )
    .await;
    expect_error(
        select(json!({"k": 0})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"lambda": 0})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"lambda": -0.5})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"strategy": "explicit"})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"strategy": "explicit", "seqs": [1, 1]}))
            .await
            .unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"strategy": "explicit", "seqs": [1, 2], "weights": [1]}))
            .await
            .unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"strategy": "explicit", "seqs": [1, 2], "weights": [1, -1]}))
            .await
            .unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"strategy": "explicit", "seqs": [1, 7]}))
            .await
            .unwrap(),
        404,
        "entry_not_found",
    )
    .await;
    expect_error(
        select(json!({"strategy": "recent", "seqs": [1]}))
            .await
            .unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        select(json!({"colour": 1})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        merge("cb", json!({"method": "average"})).await.unwrap(),
        422,
        "unsupported_method",
    )
    .await;
    expect_error(
        merge("cb", json!({"method": "ties"})).await.unwrap(),
        422,
        "base_required",
    )
    .await;
    expect_error(
        merge("cb", json!({"density": 0})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        merge("cb", json!({"density": 1.01})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        merge("cb", json!({"tensors": ["nothing*"]})).await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        merge("empty", json!({})).await.unwrap(),
        409,
        "codebook_empty",
    )
    .await;
    let r =
        f.c.post(f.s.url("/v1/codebooks/empty/select"))
            .json(&json!({}))
            .send()
            .await
            .unwrap();
    expect_error(r, 409, "codebook_empty").await;
    let get = |p: &str| f.c.get(f.s.url(p)).send();
    expect_error(
        get("/v1/codebooks/cb/leverage?k=0").await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/leverage?lambda=abc").await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/leverage?normalization=cols")
            .await
            .unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/merged?strategy=best").await.unwrap(),
        422,
        "unsupported_strategy",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/merged?bogus=1").await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    expect_error(
        get("/v1/codebooks/cb/entries?limit=0").await.unwrap(),
        422,
        "invalid_parameter",
    )
    .await;
    assert_eq!(snapshot(&f.c, &f.s).await, before);
}

#[tokio::test]
async fn bodies_over_the_limit_get_413_and_store_nothing() {
    let f = fixture(&["--max-upload-bytes", "20000"]).await;
    let before = snapshot(&f.c, &f.s).await;
    let big = safetensors_file(&[f32_tensor("w", &vec![0.5; 10_000])]);
    // `empty` has no schema yet, so only the size can stop these.
    let r = post_entry(&f, "empty", entry_form(&[1.0, 2.0, 3.0], big.clone())).await;
    expect_error(r, 413, "payload_too_large").await;
    let r =
        f.c.put(f.s.url("/v1/codebooks/empty/base"))
            .body(big)
            .send()
            .await
            .unwrap();
    expect_error(r, 413, "payload_too_large").await;
    assert_eq!(snapshot(&f.c, &f.s).await, before);
}

#[tokio::test]
async fn a_base_with_another_schema_is_rejected() {
    let f = fixture(&[]).await;
    let before = snapshot(&f.c, &f.s).await;
    let base = safetensors_file(&[f32_tensor("w", &[0.0; 6])]);
    let r =
        f.c.put(f.s.url("/v1/codebooks/cb/base"))
            .body(base)
            .send()
            .await
            .unwrap();
    let msg = expect_error(r, 422, "schema_mismatch").await;
    assert!(msg.contains("steps"), "{msg}");
    assert_eq!(snapshot(&f.c, &f.s).await, before);
}
