//! `x-codemerge-role` is what the app enforces: each operation refuses a token below its role
//! (401 without one, 403 with a weaker one), lets its role and above through, and refuses a
//! token whose codebook patterns do not match the name (403).

use axum::http::StatusCode;
use codemerge::http::auth::{Auth, Role, Token};
use serde_json::Value;

use super::app::{app_in, in_run_order, request, send};
use super::doc::{api, operations};

fn token(token: &str, role: Role, codebooks: &[&str]) -> Token {
    Token {
        token: token.into(),
        role,
        codebooks: codebooks.iter().map(|s| s.to_string()).collect(),
    }
}

#[tokio::test]
async fn every_operations_documented_role_is_the_one_the_app_enforces() {
    let doc = api();
    let dir = tempfile::tempdir().unwrap();
    let auth = Auth::new(vec![
        token("t-reader", Role::Reader, &["*"]),
        token("t-writer", Role::Writer, &["*"]),
        token("t-admin", Role::Admin, &["*"]),
        token("t-elsewhere", Role::Admin, &["other-*"]),
    ]);
    let app = app_in(dir.path(), auth);
    let rank = |r: &str| match r {
        "none" => 0,
        "reader" => 1,
        "writer" => 2,
        "admin" => 3,
        other => panic!("unknown x-codemerge-role `{other}`; use none, reader, writer or admin"),
    };
    let ops = operations(&doc);
    let mut failures = Vec::new();
    for (m, p) in in_run_order() {
        let Some(op) = ops.iter().find(|o| o.method == m && o.path == p) else {
            continue;
        };
        let where_ = op.name();
        let role = op
            .node
            .get("x-codemerge-role")
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("{where_} has no x-codemerge-role"));
        let needed = rank(role);
        let open = op
            .node
            .get("security")
            .is_some_and(|s| s.as_array().is_some_and(Vec::is_empty));
        if (needed == 0) != open {
            failures.push(format!(
                "{where_}: x-codemerge-role `{role}` but `security: []` is {}",
                if open { "set" } else { "not set" }
            ));
        }
        for (tok, have) in [
            (None, 0),
            (Some("t-reader"), 1),
            (Some("t-writer"), 2),
            (Some("t-admin"), 3),
        ] {
            let s = send(&app, request(m, p, tok)).await.status;
            let want_refusal = match (tok, needed) {
                (_, 0) => None,
                (None, _) => Some(StatusCode::UNAUTHORIZED),
                (Some(_), n) if have < n => Some(StatusCode::FORBIDDEN),
                _ => None,
            };
            let refused = s == StatusCode::UNAUTHORIZED || s == StatusCode::FORBIDDEN;
            match want_refusal {
                Some(w) if s != w => {
                    failures.push(format!("{where_} with {tok:?}: wanted {w}, got {s}"))
                }
                None if refused => failures.push(format!(
                    "{where_} with {tok:?}: refused with {s}, but the role is `{role}`"
                )),
                _ => {}
            }
        }
        if p.contains("{name}") {
            let s = send(&app, request(m, p, Some("t-elsewhere"))).await.status;
            if s != StatusCode::FORBIDDEN {
                failures.push(format!(
                    "{where_} with a token for other codebooks: wanted 403, got {s}"
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "roles in api/openapi.yaml vs the app:\n  {}",
        failures.join("\n  ")
    );
}
