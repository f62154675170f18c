//! The HTTP calls the tests make again and again: create a codebook, upload an entry, GET
//! JSON or bytes, DELETE, merge, scrape `/metrics`.

use reqwest::multipart::{Form, Part};

use super::Server;

pub fn entry_form(fingerprint: &[f32], checkpoint: Vec<u8>) -> Form {
    Form::new()
        .text("fingerprint", serde_json::to_string(fingerprint).unwrap())
        .part(
            "checkpoint",
            Part::bytes(checkpoint)
                .file_name("ckpt.safetensors")
                .mime_str("application/octet-stream")
                .unwrap(),
        )
}

pub async fn create(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    config: serde_json::Value,
) -> serde_json::Value {
    let r = c
        .put(s.url(&format!("/v1/codebooks/{name}")))
        .json(&config)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "create {name}: {}", r.status());
    r.json().await.unwrap()
}

pub async fn upload(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    form: Form,
) -> (u16, serde_json::Value) {
    let r = c
        .post(s.url(&format!("/v1/codebooks/{name}/entries")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(serde_json::Value::Null))
}

pub async fn get_json(c: &reqwest::Client, s: &Server, path: &str) -> (u16, serde_json::Value) {
    let r = c.get(s.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(serde_json::Value::Null))
}

/// DELETEs `path` and returns the status.
pub async fn delete(c: &reqwest::Client, s: &Server, path: &str) -> u16 {
    let r = c.delete(s.url(path)).send().await.unwrap();
    r.status().as_u16()
}

/// POSTs a merge request and returns the answer's headers and body; the merge must succeed.
pub async fn merge_bytes(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    req: serde_json::Value,
) -> (reqwest::header::HeaderMap, Vec<u8>) {
    let r = c
        .post(s.url(&format!("/v1/codebooks/{name}/merge")))
        .json(&req)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "merge {req}");
    let headers = r.headers().clone();
    (headers, r.bytes().await.unwrap().to_vec())
}

/// GETs `path`, which must answer 200, and returns the body.
pub async fn get_bytes(c: &reqwest::Client, s: &Server, path: &str) -> Vec<u8> {
    let r = c.get(s.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "GET {path}");
    r.bytes().await.unwrap().to_vec()
}

/// The `/metrics` text.
pub async fn scrape(c: &reqwest::Client, s: &Server) -> String {
    let r = c.get(s.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    r.text().await.unwrap()
}

/// The value of one series (`name{labels}` exactly as rendered), or None.
pub fn series(text: &str, key: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse().ok())
}

/// One series' value, scraped now; panics if it is not there.
pub async fn metric(c: &reqwest::Client, s: &Server, key: &str) -> f64 {
    let text = scrape(c, s).await;
    series(&text, key).unwrap_or_else(|| panic!("no series `{key}` in:\n{text}"))
}

/// The chunks checked on read so far, (by BLAKE3, by CRC32C), from `/metrics`.
pub async fn chunk_checks(c: &reqwest::Client, s: &Server) -> (f64, f64) {
    let way = |w: &str| format!("codemerge_chunk_checks_total{{way=\"{w}\"}}");
    (
        metric(c, s, &way("blake3")).await,
        metric(c, s, &way("crc32c")).await,
    )
}

/// The seqs of a JSON list of entries (`entries` of a listing, `selected` of a selection).
pub fn seqs_of(list: &serde_json::Value) -> Vec<u64> {
    let items = list.as_array().expect("a JSON list");
    items.iter().map(|e| e["seq"].as_u64().unwrap()).collect()
}
