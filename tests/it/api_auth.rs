//! Authentication over HTTP: bearer tokens with roles and codebook patterns (`--tokens` in
//! README.md, the roles in api/README.md), and the refusal to listen beyond loopback without
//! tokens.

use crate::common::*;
use serde_json::json;

const TOKENS: &str = r#"[
  {"token": "admin-secret-1", "role": "admin"},
  {"token": "writer-secret-2", "role": "writer", "codebooks": ["fleet-a-*"]},
  {"token": "reader-secret-3", "role": "reader", "codebooks": ["fleet-a-*"]}
]"#;

#[tokio::test]
async fn tokens_grant_what_their_role_and_patterns_allow_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.json");
    std::fs::write(&tokens, TOKENS).unwrap();
    let data = dir.path().join("data");
    let s = Server::start_with(&data, &["--tokens", tokens.to_str().unwrap()]);
    let c = client();
    let send = |method: reqwest::Method, path: &str, token: Option<&str>| {
        let mut r = c.request(method, s.url(path));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r
    };
    use reqwest::Method as M;
    let status = |r: reqwest::Response| r.status().as_u16();

    assert_eq!(
        status(send(M::GET, "/healthz", None).send().await.unwrap()),
        200
    );
    assert_eq!(
        status(send(M::GET, "/v1/codebooks", None).send().await.unwrap()),
        401
    );
    assert_eq!(
        status(
            send(M::GET, "/v1/codebooks", Some("nope"))
                .send()
                .await
                .unwrap()
        ),
        401
    );
    let cfg = json!({"fingerprint_dim": 3});
    for name in ["fleet-a-1", "fleet-b-1"] {
        let path = format!("/v1/codebooks/{name}");
        let r = send(M::PUT, &path, Some("writer-secret-2"))
            .json(&cfg)
            .send()
            .await
            .unwrap();
        assert_eq!(status(r), 403, "only admins create codebooks");
        let r = send(M::PUT, &path, Some("admin-secret-1"))
            .json(&cfg)
            .send()
            .await
            .unwrap();
        assert_eq!(status(r), 201);
    }
    let upload_as = |name: &str, token: &str| {
        send(
            M::POST,
            &format!("/v1/codebooks/{name}/entries"),
            Some(token),
        )
        .multipart(entry_form(&[1.0, 2.0, 3.0], example_checkpoint(0)))
        .send()
    };
    assert_eq!(
        status(upload_as("fleet-a-1", "writer-secret-2").await.unwrap()),
        201
    );
    assert_eq!(
        status(upload_as("fleet-b-1", "writer-secret-2").await.unwrap()),
        403,
        "outside the writer's patterns"
    );
    assert_eq!(
        status(upload_as("fleet-a-1", "reader-secret-3").await.unwrap()),
        403,
        "readers do not write"
    );
    let merge = |name: &str, token: &str| {
        send(M::POST, &format!("/v1/codebooks/{name}/merge"), Some(token))
            .json(&json!({}))
            .send()
    };
    assert_eq!(
        status(merge("fleet-a-1", "reader-secret-3").await.unwrap()),
        200,
        "a merge changes nothing: readers may"
    );
    assert_eq!(
        status(merge("fleet-b-1", "reader-secret-3").await.unwrap()),
        403
    );
    let r = send(M::GET, "/v1/codebooks", Some("reader-secret-3"))
        .send()
        .await
        .unwrap();
    let list: serde_json::Value = r.json().await.unwrap();
    let names: Vec<&str> = list["codebooks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        vec!["fleet-a-1"],
        "a token lists only the codebooks it may touch"
    );
    let r = send(
        M::DELETE,
        "/v1/codebooks/fleet-a-1/entries/1",
        Some("reader-secret-3"),
    )
    .send()
    .await
    .unwrap();
    assert_eq!(status(r), 403);
    let r = send(
        M::DELETE,
        "/v1/codebooks/fleet-a-1/entries/1",
        Some("writer-secret-2"),
    )
    .send()
    .await
    .unwrap();
    assert_eq!(status(r), 204);
    let r = send(M::DELETE, "/v1/codebooks/fleet-b-1", Some("admin-secret-1"))
        .send()
        .await
        .unwrap();
    assert_eq!(status(r), 204);
    let log = s.log.lock().unwrap().join("\n");
    for secret in ["admin-secret-1", "writer-secret-2", "reader-secret-3"] {
        assert!(!log.contains(secret), "a token appeared in the log");
    }
}

#[test]
fn a_non_loopback_listen_without_tokens_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["serve", "--listen", "0.0.0.0:0", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--tokens") && err.contains("--insecure"),
        "{err}"
    );
}
