//! Requests to the real app (`codemerge::open_app` on a temporary directory, driven with
//! `tower::ServiceExt::oneshot`): a request that should succeed for each route, on a codebook
//! with a base and entry 1, and the answer read back whole.

use std::path::Path;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use codemerge::http::auth::Auth;
use serde_json::Value;
use tower::ServiceExt;

use super::doc::fill;
use crate::common::{f32_tensor, safetensors_file};

/// A small valid safetensors file: one F32 tensor `w` of 3 values.
fn checkpoint() -> Vec<u8> {
    safetensors_file(&[f32_tensor("w", &[0.5, -1.0, 2.0])])
}

const BOUNDARY: &str = "openapi-check-boundary";

fn entry_form() -> Vec<u8> {
    let mut b = Vec::new();
    let mut part = |name: &str, ctype: &str, data: &[u8]| {
        b.extend_from_slice(format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"\r\nContent-Type: {ctype}\r\n\r\n").as_bytes());
        b.extend_from_slice(data);
        b.extend_from_slice(b"\r\n");
    };
    part("fingerprint", "application/json", b"[1, 0, 2]");
    part("metadata", "application/json", br#"{"step": 1}"#);
    part("checkpoint", "application/octet-stream", &checkpoint());
    b.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    b
}

/// Makes codebook `{name}` with a base and entry 1, so that every route has something to answer
/// about.
pub async fn setup(app: &axum::Router) {
    for (m, p) in [
        ("put", "/v1/codebooks/{name}"),
        ("put", "/v1/codebooks/{name}/base"),
        ("post", "/v1/codebooks/{name}/entries"),
    ] {
        let a = send(app, request(m, p, None)).await;
        assert_eq!(
            a.status,
            StatusCode::CREATED,
            "setup {m} {p}: {}",
            String::from_utf8_lossy(&a.body)
        );
    }
}

/// A request that should succeed on a codebook made by [`setup`]; routes without a body of
/// their own get an empty one.
pub fn request(method: &str, path: &str, token: Option<&str>) -> Request<Body> {
    let (ctype, body): (Option<String>, Vec<u8>) = match (method, path) {
        ("put", "/v1/codebooks/{name}") => (
            Some("application/json".into()),
            br#"{"fingerprint_dim": 3}"#.to_vec(),
        ),
        ("put", "/v1/codebooks/{name}/base") => {
            (Some("application/octet-stream".into()), checkpoint())
        }
        ("post", "/v1/codebooks/{name}/entries") => (
            Some(format!("multipart/form-data; boundary={BOUNDARY}")),
            entry_form(),
        ),
        ("post", _) => (Some("application/json".into()), b"{}".to_vec()),
        _ => (None, Vec::new()),
    };
    let mut r = Request::builder()
        .method(method.to_uppercase().as_str())
        .uri(fill(path));
    if let Some(t) = ctype {
        r = r.header("content-type", t);
    }
    if let Some(t) = token {
        r = r.header("authorization", format!("Bearer {t}"));
    }
    r.body(Body::from(body)).expect("a valid request")
}

pub struct Answer {
    pub status: StatusCode,
    pub headers: axum::http::HeaderMap,
    pub body: Vec<u8>,
}

pub async fn send(app: &axum::Router, req: Request<Body>) -> Answer {
    let resp = app
        .clone()
        .oneshot(req)
        .await
        .expect("the router is infallible");
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = axum::body::to_bytes(resp.into_body(), usize::MAX)
        .await
        .expect("the body streams to the end")
        .to_vec();
    Answer {
        status,
        headers,
        body,
    }
}

pub fn error_code(a: &Answer) -> Option<String> {
    let v: Value = serde_json::from_slice(&a.body).ok()?;
    v.get("error")?.get("code")?.as_str().map(str::to_string)
}

/// What a request to a path or method the router does not have gets: 405 `method_not_allowed`
/// for a known path, our fallback's 404 `not_found` otherwise.
pub fn unrouted(a: &Answer) -> bool {
    a.status == StatusCode::METHOD_NOT_ALLOWED
        || (a.status == StatusCode::NOT_FOUND && error_code(a).as_deref() == Some("not_found"))
}

/// Runs non-deleting routes first, then deletes, deepest path first (the entry before its
/// codebook), so that each request finds what it needs.
pub fn in_run_order() -> Vec<(&'static str, &'static str)> {
    let mut routes = codemerge::http::ROUTES.to_vec();
    routes.sort_by_key(|(m, p)| {
        (
            *m == "delete",
            std::cmp::Reverse(if *m == "delete" { p.len() } else { 0 }),
        )
    });
    routes
}

pub fn app_in(dir: &Path, auth: Auth) -> axum::Router {
    let (app, _svc) = codemerge::open_app(
        &codemerge::store::Storage::embedded(dir),
        Default::default(),
        Default::default(),
        auth,
    )
    .expect("the app opens");
    app
}
