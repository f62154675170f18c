//! Bearer tokens. Each operation's least role is its `x-codemerge-role` in api/openapi.yaml
//! (the openapi test checks this table against it). With no tokens configured every request
//! passes (the server then listens on loopback only, which `main` enforces). With tokens: a
//! missing or unknown token is 401, a known token outside its role or codebook patterns is 403.
//! `/healthz` and the dashboard's assets (`/ui`, which then asks for a token) are open.
//! Tokens are compared in constant time and never logged.

use axum::extract::{Request, State};
use axum::http::{header, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;

use super::{ApiError, AppState};
use crate::codebook::glob::glob_match;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Reader,
    Writer,
    Admin,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Token {
    pub token: String,
    pub role: Role,
    #[serde(default = "all_codebooks")]
    pub codebooks: Vec<String>,
}

fn all_codebooks() -> Vec<String> {
    vec!["*".to_string()]
}

/// The codebook patterns of the request's token; the list route filters by it.
#[derive(Clone, Debug)]
pub struct Scope(pub Vec<String>);

impl Scope {
    pub fn allows(&self, name: &str) -> bool {
        self.0.iter().any(|p| glob_match(p, name))
    }
}

#[derive(Default)]
pub struct Auth {
    tokens: Vec<Token>,
}

impl Auth {
    pub fn new(tokens: Vec<Token>) -> Auth {
        Auth { tokens }
    }

    /// Reads a tokens file: a JSON list of `{"token", "role", "codebooks"}`.
    pub fn from_file(path: &std::path::Path) -> Result<Auth, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read tokens file {}: {e}", path.display()))?;
        let tokens: Vec<Token> = serde_json::from_str(&text).map_err(|e| {
            format!(
                "tokens file {} is not a JSON list of tokens: {e}",
                path.display()
            )
        })?;
        if tokens.iter().any(|t| t.token.is_empty()) {
            return Err(format!("tokens file {} has an empty token", path.display()));
        }
        Ok(Auth { tokens })
    }

    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    fn find(&self, presented: &[u8]) -> Option<&Token> {
        // Look at every token, whatever matches, so timing says nothing about which one did.
        let mut found = None;
        for t in &self.tokens {
            if constant_time_eq(t.token.as_bytes(), presented) {
                found = Some(t);
            }
        }
        found
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u64;
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= u64::from(x ^ y);
    }
    diff == 0
}

/// The role a request needs, and the codebook it touches (None for the list and /metrics).
fn requirement(method: &Method, path: &str) -> (Role, Option<String>) {
    let rest = path.strip_prefix("/v1/codebooks/");
    let name = rest
        .map(|r| r.split('/').next().unwrap_or("").to_string())
        .filter(|n| !n.is_empty());
    let sub = rest
        .and_then(|r| r.split_once('/'))
        .map(|(_, s)| s)
        .unwrap_or("");
    let role = match (method, sub) {
        (&Method::GET, _) | (&Method::HEAD, _) => Role::Reader,
        (&Method::POST, "select") | (&Method::POST, "merge") => Role::Reader,
        // Creating a codebook (from a config or from an archive) and deleting one.
        (&Method::PUT, "") | (&Method::DELETE, "") | (&Method::PUT, "archive") => Role::Admin,
        _ => Role::Writer,
    };
    (role, name)
}

pub async fn require_token(State(app): State<AppState>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path();
    if !app.auth.enabled() || path == "/healthz" || super::ui::is_asset(path) {
        return next.run(req).await;
    }
    let presented = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(|v| v.trim().as_bytes().to_vec());
    let Some(token) = presented.as_deref().and_then(|p| app.auth.find(p)).cloned() else {
        return ApiError::new(
            axum::http::StatusCode::UNAUTHORIZED,
            "unauthorized",
            "send a valid token as `Authorization: Bearer <token>`",
        )
        .into_response();
    };
    let (needed, name) = requirement(req.method(), req.uri().path());
    let scope = Scope(token.codebooks.clone());
    if token.role < needed {
        return ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "forbidden",
            format!("this token's role cannot do that; it needs the {needed:?} role")
                .to_lowercase(),
        )
        .into_response();
    }
    if let Some(name) = name {
        if !scope.allows(&name) {
            return ApiError::new(
                axum::http::StatusCode::FORBIDDEN,
                "forbidden",
                format!("this token may not touch codebook `{name}`"),
            )
            .into_response();
        }
    }
    req.extensions_mut().insert(scope);
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_follow_the_documented_table() {
        assert_eq!(
            requirement(&Method::PUT, "/v1/codebooks/a"),
            (Role::Admin, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::DELETE, "/v1/codebooks/a"),
            (Role::Admin, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::POST, "/v1/codebooks/a/entries"),
            (Role::Writer, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::PUT, "/v1/codebooks/a/base"),
            (Role::Writer, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::DELETE, "/v1/codebooks/a/entries/3"),
            (Role::Writer, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::PATCH, "/v1/codebooks/a/entries/3"),
            (Role::Writer, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::POST, "/v1/codebooks/a/merge"),
            (Role::Reader, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::PUT, "/v1/codebooks/a/archive"),
            (Role::Admin, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::GET, "/v1/codebooks/a/archive"),
            (Role::Reader, Some("a".into()))
        );
        assert_eq!(
            requirement(&Method::GET, "/v1/codebooks"),
            (Role::Reader, None)
        );
    }

    #[test]
    fn token_comparison_needs_the_whole_token() {
        assert!(constant_time_eq(b"s3cret", b"s3cret"));
        assert!(!constant_time_eq(b"s3cret", b"s3cre"));
        assert!(!constant_time_eq(b"s3cret", b"s3cret!"));
        assert!(!constant_time_eq(b"", b"x"));
    }
}
