//! An upload cut off before its answer leaves nothing a reader sees, and nothing the collector
//! keeps: neither when the client vanishes nor when the server is killed mid-upload.

use std::io::Write;
use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::json;

fn big_checkpoint_of(x: f32) -> Vec<u8> {
    // 3 tensors of 4 MiB + a bit: several chunks are written before the cut.
    let t = |name: &str, x: f32| f32_tensor(name, &vec![x; (4 << 20) / 4 + 100]);
    safetensors_file(&[t("a", x), t("b", x + 1.0), t("c", x + 2.0)])
}

fn big_checkpoint() -> Vec<u8> {
    big_checkpoint_of(1.0)
}

#[tokio::test]
async fn a_client_that_vanishes_mid_upload_leaves_no_entry_and_no_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "i", json!({"fingerprint_dim": 3})).await;
    let before = chunk_files(dir.path());
    let ck = big_checkpoint();
    let sock = partial_upload(&s, "i", "[1,2,3]", &ck, ck.len() * 3 / 4);
    // Wait until the server has written chunks of it, then hang up.
    let deadline = Instant::now() + Duration::from_secs(30);
    while staged_files(dir.path()) < 2 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        staged_files(dir.path()) >= 2,
        "the upload got far enough to write chunks"
    );
    drop(sock);
    // The server notices the closed connection and drops the upload's pins, deleting its chunks.
    let deadline = Instant::now() + Duration::from_secs(30);
    while (chunk_files(dir.path()) != before || staged_files(dir.path()) > 0)
        && Instant::now() < deadline
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        staged_files(dir.path()),
        0,
        "the cut-off upload left staged chunks behind"
    );
    assert_eq!(
        chunk_files(dir.path()),
        before,
        "the cut-off upload left chunks behind"
    );
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/i").await;
    assert_eq!(cb["stats"]["entries"], 0);
    assert_eq!(cb["stats"]["stored_bytes"], 0);
}

#[tokio::test]
async fn a_server_killed_mid_upload_restarts_without_the_entry_or_its_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let c = client();
    let s = Server::start(dir.path());
    create(&c, &s, "i", json!({"fingerprint_dim": 3})).await;
    let (st, _) = upload(
        &c,
        &s,
        "i",
        entry_form(&[1.0, 0.0, 0.0], big_checkpoint_of(10.0)),
    )
    .await;
    assert_eq!(st, 201);
    let before = chunk_files(dir.path());
    let ck = big_checkpoint();
    let _sock = partial_upload(&s, "i", "[1,2,3]", &ck, ck.len() / 2);
    let deadline = Instant::now() + Duration::from_secs(30);
    while staged_files(dir.path()) == 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        staged_files(dir.path()) > 0,
        "the upload got far enough to write chunks"
    );
    s.kill9();
    let s = Server::start(dir.path());
    assert_eq!(
        chunk_files(dir.path()),
        before,
        "the sweep at open removes what the cut-off upload wrote"
    );
    assert_eq!(staged_files(dir.path()), 0, "and its staged chunks");
    let (_, p) = get_json(&c, &s, "/v1/codebooks/i/entries").await;
    assert_eq!(p["entries"].as_array().unwrap().len(), 1);
    let got = get_bytes(&c, &s, "/v1/codebooks/i/entries/1/checkpoint").await;
    assert_eq!(got.to_vec(), big_checkpoint_of(10.0));
}

#[tokio::test]
async fn a_stalled_upload_is_ended_and_a_stalled_download_lets_go_of_its_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), &["--stall-timeout-s", "1"]);
    let c = client();
    create(&c, &s, "i", json!({"fingerprint_dim": 3})).await;
    let (st, _) = upload(
        &c,
        &s,
        "i",
        entry_form(&[1.0, 0.0, 0.0], big_checkpoint_of(10.0)),
    )
    .await;
    assert_eq!(st, 201);
    let before = chunk_files(dir.path());

    // An upload that stops sending: answered 408 after the stall timeout, nothing kept.
    let ck = big_checkpoint();
    let mut sock = partial_upload(&s, "i", "[1,2,3]", &ck, ck.len() / 2);
    sock.set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut answer = String::new();
    let _ = std::io::Read::read_to_string(&mut sock, &mut answer);
    assert!(
        answer.starts_with("HTTP/1.1 408"),
        "{}",
        answer.lines().next().unwrap_or("")
    );
    assert!(answer.contains("request_timeout"));
    assert_eq!(staged_files(dir.path()), 0);
    assert_eq!(chunk_files(dir.path()), before);

    // A download whose reader takes nothing: the server stops producing and unpins, so deleting
    // the entry frees its chunks even though the client never hung up.
    let addr = s.base.trim_start_matches("http://").to_string();
    let mut reader = std::net::TcpStream::connect(&addr).unwrap();
    write!(
        reader,
        "GET /v1/codebooks/i/entries/1/checkpoint HTTP/1.1\r\nHost: {addr}\r\n\r\n"
    )
    .unwrap();
    let r = c
        .delete(s.url("/v1/codebooks/i/entries/1"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let deadline = Instant::now() + Duration::from_secs(30);
    while chunk_files(dir.path()).len() > 1 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Only the codebook's schema chunk is left.
    assert_eq!(
        chunk_files(dir.path()).len(),
        1,
        "the stalled download still holds chunks"
    );
    drop(reader);
}
