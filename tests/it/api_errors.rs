//! The one error shape (api/README.md, "One error shape") also on the answers axum writes by itself: a method a
//! path does not have, a JSON body over the limit, an entry upload that is not multipart, a
//! path that does not decode. Each must be `{"error": {"code", "message"}}` with its status.

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use codemerge::http::auth::Auth;
use codemerge::http::HttpLimits;
use serde_json::Value;
use tower::ServiceExt;

const JSON_LIMIT_BYTES: usize = 1024;

fn app(dir: &std::path::Path) -> axum::Router {
    let limits = HttpLimits {
        max_json_bytes: JSON_LIMIT_BYTES,
        ..HttpLimits::default()
    };
    codemerge::open_app(
        &codemerge::store::Storage::embedded(dir),
        Default::default(),
        limits,
        Auth::default(),
    )
    .expect("the app opens")
    .0
}

struct Answer {
    status: StatusCode,
    allow: Option<String>,
    content_type: Option<String>,
    body: Value,
}

async fn send(
    app: &axum::Router,
    method: &str,
    uri: &str,
    ctype: Option<&str>,
    body: Vec<u8>,
) -> Answer {
    let mut r = Request::builder().method(method).uri(uri);
    if let Some(t) = ctype {
        r = r.header(header::CONTENT_TYPE, t);
    }
    let resp = app
        .clone()
        .oneshot(r.body(Body::from(body)).unwrap())
        .await
        .unwrap();
    let header_str = |h| {
        resp.headers()
            .get(h)
            .map(|v: &axum::http::HeaderValue| v.to_str().unwrap().to_string())
    };
    let (allow, content_type) = (header_str(header::ALLOW), header_str(header::CONTENT_TYPE));
    let status = resp.status();
    let bytes = axum::body::to_bytes(resp.into_body(), usize::MAX)
        .await
        .unwrap();
    let body = serde_json::from_slice(&bytes).unwrap_or_else(|_| {
        Value::String(format!("not JSON: {:?}", String::from_utf8_lossy(&bytes)))
    });
    Answer {
        status,
        allow,
        content_type,
        body,
    }
}

/// Asserts the one error shape with this status and code; returns the message.
fn assert_error(a: &Answer, status: StatusCode, code: &str) -> String {
    assert_eq!(a.status, status, "body: {}", a.body);
    assert_eq!(
        a.content_type.as_deref(),
        Some("application/json"),
        "{}",
        a.body
    );
    assert_eq!(a.body["error"]["code"], code, "{}", a.body);
    let message = a.body["error"]["message"].as_str().unwrap_or("");
    assert!(
        message.len() > 10,
        "a message a person can act on: {}",
        a.body
    );
    let keys: Vec<&String> = a.body["error"].as_object().unwrap().keys().collect();
    assert_eq!(
        keys,
        ["code", "message"],
        "nothing else in the error: {}",
        a.body
    );
    message.to_string()
}

fn allowed(a: &Answer) -> Vec<String> {
    let mut v: Vec<String> = a
        .allow
        .as_deref()
        .unwrap_or("")
        .split(',')
        .map(|m| m.trim().to_string())
        .filter(|m| !m.is_empty())
        .collect();
    v.sort();
    v
}

async fn create_codebook(app: &axum::Router, name: &str) {
    let a = send(
        app,
        "PUT",
        &format!("/v1/codebooks/{name}"),
        Some("application/json"),
        br#"{"fingerprint_dim": 3}"#.to_vec(),
    )
    .await;
    assert_eq!(a.status, StatusCode::CREATED, "{}", a.body);
}

#[tokio::test]
async fn a_method_a_path_lacks_is_405_method_not_allowed_with_allow() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    create_codebook(&app, "c").await;
    let cases: &[(&str, &str, &[&str])] = &[
        (
            "PATCH",
            "/v1/codebooks/c",
            &["DELETE", "GET", "HEAD", "PUT"],
        ),
        ("POST", "/v1/codebooks/c", &["DELETE", "GET", "HEAD", "PUT"]),
        ("DELETE", "/v1/codebooks", &["GET", "HEAD"]),
        ("GET", "/v1/codebooks/c/select", &["POST"]),
        ("PUT", "/v1/codebooks/c/entries", &["GET", "HEAD", "POST"]),
        ("POST", "/healthz", &["GET", "HEAD"]),
    ];
    for (method, uri, allow) in cases {
        let a = send(&app, method, uri, None, Vec::new()).await;
        let message = assert_error(&a, StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed");
        assert!(message.contains(method), "{method} {uri}: {message}");
        assert_eq!(allowed(&a), *allow, "{method} {uri}: the Allow header");
    }
}

#[tokio::test]
async fn a_json_body_over_the_limit_is_413_payload_too_large() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    create_codebook(&app, "c").await;
    // Valid JSON (spaces inside an object), so only its size is wrong.
    let mut big = b"{".to_vec();
    big.resize(JSON_LIMIT_BYTES + 1, b' ');
    big.push(b'}');
    for (method, uri) in [
        ("PUT", "/v1/codebooks/other"),
        ("POST", "/v1/codebooks/c/select"),
        ("POST", "/v1/codebooks/c/merge"),
    ] {
        let a = send(&app, method, uri, Some("application/json"), big.clone()).await;
        assert_error(&a, StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large");
    }
    // The same body one byte under the limit is read (and refused for what it says, or taken).
    let mut small = b"{".to_vec();
    small.resize(JSON_LIMIT_BYTES - 1, b' ');
    small.push(b'}');
    let a = send(
        &app,
        "PUT",
        "/v1/codebooks/other",
        Some("application/json"),
        small,
    )
    .await;
    assert_eq!(a.status, StatusCode::CREATED, "{}", a.body);
    let a = send(&app, "GET", "/v1/codebooks/other", None, Vec::new()).await;
    assert_eq!(
        a.status,
        StatusCode::OK,
        "the 413 stored nothing, the later PUT did"
    );
}

#[tokio::test]
async fn an_entry_upload_that_is_not_multipart_is_refused_with_the_error_body() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    create_codebook(&app, "c").await;
    let uri = "/v1/codebooks/c/entries";
    let json = br#"{"fingerprint": [1, 2, 3]}"#.to_vec();
    let a = send(&app, "POST", uri, Some("application/json"), json.clone()).await;
    let message = assert_error(
        &a,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
    );
    assert!(message.contains("multipart/form-data"), "{message}");
    let a = send(&app, "POST", uri, None, json).await;
    assert_error(
        &a,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
    );
    // Multipart, but without a boundary to split it at.
    let a = send(
        &app,
        "POST",
        uri,
        Some("multipart/form-data"),
        b"--x--\r\n".to_vec(),
    )
    .await;
    assert_error(&a, StatusCode::BAD_REQUEST, "invalid_request");
    let a = send(&app, "GET", uri, None, Vec::new()).await;
    assert_eq!(a.status, StatusCode::OK);
    assert_eq!(
        a.body["entries"],
        serde_json::json!([]),
        "nothing was stored"
    );
}

#[tokio::test]
async fn malformed_json_bodies_keep_their_codes() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    create_codebook(&app, "c").await;
    let cases = [
        ("PUT", "/v1/codebooks/d", "invalid_config"),
        ("POST", "/v1/codebooks/c/select", "invalid_parameter"),
        ("POST", "/v1/codebooks/c/merge", "invalid_parameter"),
    ];
    for (method, uri, code) in cases {
        for body in [&b"{"[..], b"[1, 2]", b"\xff\xfe"] {
            let a = send(&app, method, uri, Some("application/json"), body.to_vec()).await;
            assert_error(&a, StatusCode::UNPROCESSABLE_ENTITY, code);
        }
    }
}

#[tokio::test]
async fn a_path_that_does_not_decode_is_400_invalid_request() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    // %FF is not UTF-8: axum's Path extractor refuses it before the handler runs.
    for uri in ["/v1/codebooks/%FF", "/v1/codebooks/c/entries/%FF"] {
        let a = send(&app, "GET", uri, None, Vec::new()).await;
        assert_error(&a, StatusCode::BAD_REQUEST, "invalid_request");
    }
}

#[tokio::test]
async fn successful_text_answers_are_left_alone() {
    let dir = tempfile::tempdir().unwrap();
    let app = app(dir.path());
    let a = send(&app, "GET", "/healthz", None, Vec::new()).await;
    assert_eq!(a.status, StatusCode::OK);
    assert_eq!(a.body, Value::String("not JSON: \"ok\\n\"".into()));
}
