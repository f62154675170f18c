//! `/metrics` and the request log against the real binary: the counters move by exactly what
//! the requests did, histograms count every request, and request ids are echoed and logged.

use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::json;

fn value(text: &str, key: &str) -> f64 {
    series(text, key).unwrap_or_else(|| panic!("no series `{key}` in:\n{text}"))
}

const ENTRIES: &str = "method=\"POST\",route=\"/v1/codebooks/{name}/entries\"";

#[tokio::test]
async fn metrics_count_uploaded_stored_and_deduplicated_bytes_merges_and_latency() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "m", json!({"fingerprint_dim": 3, "lambda": 0.5})).await;
    let ckpt = example_checkpoint(0);

    let before = scrape(&c, &s).await;
    assert_eq!(value(&before, "codemerge_uploaded_bytes_total"), 0.0);
    assert_eq!(value(&before, "codemerge_merges_total"), 0.0);
    assert_eq!(value(&before, "codemerge_merge_cache_hits_total"), 0.0);

    upload_one_checkpoint_twice(&c, &s, &ckpt).await;

    // A rejected upload still counts as received, and in the histogram under its own status.
    // The checkpoint part comes first so that all of it is read before the fingerprint fails.
    let bad = reqwest::multipart::Form::new()
        .part(
            "checkpoint",
            reqwest::multipart::Part::bytes(ckpt.clone()).file_name("c.safetensors"),
        )
        .text("fingerprint", "[1, 2]");
    let (st, body) = upload(&c, &s, "m", bad).await;
    assert_eq!(st, 422, "{body}");

    let r = c
        .get(s.url("/v1/codebooks/m/merged?strategy=explicit&seqs=1,2&weights=0.5,0.5"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let merged = r.bytes().await.unwrap();

    let text = scrape_once_the_merge_is_counted(&c, &s).await;
    assert_eq!(value(&text, "codemerge_merges_total"), 1.0);
    assert_eq!(
        value(&text, "codemerge_merged_bytes_total"),
        merged.len() as f64
    );
    assert!(value(&text, "codemerge_merge_seconds_total") > 0.0);
    assert_eq!(
        value(&text, "codemerge_uploaded_bytes_total"),
        3.0 * ckpt.len() as f64
    );

    check_the_upload_histogram(&text);
    check_the_codebook_gauges(&text);
}

/// Two uploads of one checkpoint: the first stores it, the second stores nothing and all of it
/// is saved by deduplication; the byte counters move by exactly that.
async fn upload_one_checkpoint_twice(c: &reqwest::Client, s: &Server, ckpt: &[u8]) {
    let (st, first) = upload(c, s, "m", entry_form(&FP[0], ckpt.to_vec())).await;
    assert_eq!(st, 201, "{first}");
    let after_first = scrape(c, s).await;
    assert_eq!(
        value(&after_first, "codemerge_uploaded_bytes_total"),
        ckpt.len() as f64,
        "the uploaded counter moves by the checkpoint's bytes"
    );
    assert_eq!(
        value(&after_first, "codemerge_stored_bytes_total"),
        first["stored_bytes"].as_f64().unwrap()
    );

    // The same checkpoint again.
    let (st, second) = upload(c, s, "m", entry_form(&FP[1], ckpt.to_vec())).await;
    assert_eq!(st, 201, "{second}");
    assert_eq!(second["stored_bytes"], json!(0));
    let after_second = scrape(c, s).await;
    assert_eq!(
        value(&after_second, "codemerge_uploaded_bytes_total"),
        2.0 * ckpt.len() as f64
    );
    assert_eq!(
        value(&after_second, "codemerge_stored_bytes_total"),
        value(&after_first, "codemerge_stored_bytes_total")
    );
    assert_eq!(
        value(&after_second, "codemerge_dedup_saved_bytes_total")
            - value(&after_first, "codemerge_dedup_saved_bytes_total"),
        second["logical_bytes"].as_f64().unwrap()
    );
    // One codebook, nothing deleted: what was stored is what the codebook holds.
    let (_, cb) = get_json(c, s, "/v1/codebooks/m").await;
    assert_eq!(
        value(&after_second, "codemerge_stored_bytes_total"),
        cb["stats"]["stored_bytes"].as_f64().unwrap()
    );
}

/// The metrics once the merge is counted: its producer records after its last piece, and the
/// client can see the body first.
async fn scrape_once_the_merge_is_counted(c: &reqwest::Client, s: &Server) -> String {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let text = scrape(c, s).await;
        if value(&text, "codemerge_merges_total") == 1.0 || Instant::now() > deadline {
            return text;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Three uploads: 201, 201, 422; the histogram counts all three.
fn check_the_upload_histogram(text: &str) {
    let counted = |status: u16| {
        value(
            text,
            &format!("codemerge_http_requests_total{{{ENTRIES},status=\"{status}\"}}"),
        )
    };
    assert_eq!((counted(201), counted(422)), (2.0, 1.0));
    assert_eq!(
        value(
            text,
            &format!("codemerge_http_request_duration_seconds_count{{{ENTRIES}}}")
        ),
        3.0
    );
    assert_eq!(
        value(
            text,
            &format!("codemerge_http_request_duration_seconds_bucket{{{ENTRIES},le=\"+Inf\"}}")
        ),
        3.0
    );
    assert!(
        value(
            text,
            &format!("codemerge_http_request_duration_seconds_sum{{{ENTRIES}}}")
        ) > 0.0
    );
    // Buckets never decrease.
    let buckets: Vec<f64> = text
        .lines()
        .filter(|l| {
            l.starts_with(&format!(
                "codemerge_http_request_duration_seconds_bucket{{{ENTRIES},"
            ))
        })
        .map(|l| l.rsplit(' ').next().unwrap().parse().unwrap())
        .collect();
    assert!(buckets.len() > 5);
    assert!(buckets.windows(2).all(|w| w[0] <= w[1]), "{buckets:?}");
    // The three /metrics scrapes before this one (at least) are counted too.
    assert!(
        value(
            text,
            "codemerge_http_request_duration_seconds_count{method=\"GET\",route=\"/metrics\"}"
        ) >= 3.0
    );
}

/// The codebook's gauges: its entries and the memory its fingerprints take.
fn check_the_codebook_gauges(text: &str) {
    assert_eq!(
        value(text, "codemerge_codebook_entries{codebook=\"m\"}"),
        2.0
    );
    assert!(
        value(
            text,
            "codemerge_codebook_memory_bytes{codebook=\"m\",part=\"fingerprints\"}"
        ) >= (2 * 3 * 4) as f64,
        "two 3-dimensional f32 fingerprints at least"
    );
    assert_eq!(
        value(
            text,
            "codemerge_codebook_memory_bytes{codebook=\"m\",part=\"engine\"}"
        ),
        0.0,
        "two entries keep no leverage engine"
    );
}

#[tokio::test]
async fn request_ids_are_echoed_logged_with_the_request_line_and_tokens_never_logged() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.json");
    std::fs::write(
        &tokens,
        r#"[{"token": "s3cret-token-xyz", "role": "admin"}]"#,
    )
    .unwrap();
    let s = Server::start_with(
        &dir.path().join("data"),
        &["--tokens", tokens.to_str().unwrap()],
    );
    let c = client();

    let r = c
        .get(s.url("/v1/codebooks/nope"))
        .bearer_auth("s3cret-token-xyz")
        .header("X-Request-Id", "job-7.step-12")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["x-request-id"], "job-7.step-12");

    // Without one (or with one that is not a plain token) the server makes one up.
    let r = c.get(s.url("/healthz")).send().await.unwrap();
    let made = r.headers()["x-request-id"].to_str().unwrap().to_string();
    assert_eq!(made.len(), 32, "{made}");
    let r = c
        .get(s.url("/healthz"))
        .header("X-Request-Id", "two words")
        .send()
        .await
        .unwrap();
    let other = r.headers()["x-request-id"].to_str().unwrap().to_string();
    assert!(other != "two words" && other != made && other.len() == 32);

    // Refused requests get ids too.
    let r = c.get(s.url("/v1/codebooks")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert!(r.headers().contains_key("x-request-id"));

    // The log line is written before the response leaves, but read from a pipe by a thread.
    let deadline = Instant::now() + Duration::from_secs(10);
    let line = loop {
        let found = s
            .log
            .lock()
            .unwrap()
            .iter()
            .find(|l| l.contains("job-7.step-12") && l.contains("duration_ms"))
            .cloned();
        if found.is_some() || Instant::now() > deadline {
            break found;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let line = line.unwrap_or_else(|| panic!("no request line; log: {:?}", s.log.lock().unwrap()));
    for want in [
        "INFO",
        "request_id=job-7.step-12",
        "http.method=GET",
        "http.route=/v1/codebooks/{name}",
        "http.status=404",
    ] {
        assert!(line.contains(want), "`{want}` missing from {line}");
    }
    let log = s.log.lock().unwrap().join("\n");
    assert!(
        !log.contains("s3cret-token-xyz"),
        "a token was logged:\n{log}"
    );
}
