//! Limits answered with a clear status: concurrent uploads beyond `--max-concurrent-uploads`
//! get 429 `too_many_uploads` with `Retry-After`, and a freed slot takes the next upload.

use std::time::Duration;

use crate::common::*;
use serde_json::json;

#[tokio::test]
async fn an_upload_beyond_the_concurrent_limit_is_answered_429_and_a_freed_slot_is_reused() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), &["--max-concurrent-uploads", "2"]);
    let c = client();
    create(&c, &s, "l", json!({"fingerprint_dim": 3})).await;
    // Two uploads in progress: header sent, tensor bytes cut off, sockets held open.
    let ck = safetensors_file(&[f32_tensor("w", &vec![1.0; 4096])]);
    let first = partial_upload(&s, "l", "[1,0,0]", &ck, 600);
    let _second = partial_upload(&s, "l", "[0,1,0]", &ck, 600);
    // Each has staged its safetensors header: both hold their upload slot.
    assert!(
        eventually(Duration::from_secs(30), || staged_files(dir.path()) >= 2).await,
        "the two partial uploads reached the server"
    );

    let r = c
        .post(s.url("/v1/codebooks/l/entries"))
        .multipart(entry_form(&[0.0, 0.0, 1.0], ck.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 429);
    assert_eq!(
        r.headers().get("retry-after").and_then(|v| v.to_str().ok()),
        Some("1")
    );
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "too_many_uploads");
    let r = c
        .put(s.url("/v1/codebooks/l/base"))
        .body(ck.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 429, "the base upload counts too");
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/l").await;
    assert_eq!(cb["stats"]["entries"], 0, "a refused upload stores nothing");

    // Hang up one: its slot frees once the server sees the closed socket.
    drop(first);
    assert!(
        eventually(Duration::from_secs(30), || staged_files(dir.path()) == 1).await,
        "the server dropped the abandoned upload"
    );
    // The slot is given back when the abandoned request's handler returns, a moment after
    // its staged chunk goes: retry on 429 (as a client told `Retry-After` would) until then.
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let (st, e) = loop {
        let (st, e) = upload(&c, &s, "l", entry_form(&[0.0, 0.0, 1.0], ck.clone())).await;
        if st != 429 || std::time::Instant::now() > deadline {
            break (st, e);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(st, 201, "{e}");
    assert_eq!(e["seq"], 1);
}

#[tokio::test]
async fn a_concurrent_upload_limit_of_zero_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .args(["--max-concurrent-uploads", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max-concurrent-uploads"), "{err}");
}
