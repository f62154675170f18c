//! Every route against the real app: it exists, answers a status its operation documents,
//! with the documented headers and a body that fits the documented schema; and a set of bad
//! requests answers the documented error code, shape and status.

use std::collections::BTreeSet;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use codemerge::http::auth::Auth;

use super::app::{app_in, error_code, in_run_order, request, send, setup, unrouted};
use super::doc::{api, error_statuses, fill, operation, operations};
use super::schema::check_answer;

#[tokio::test]
async fn every_route_exists_in_the_real_app_and_answers_as_documented() {
    let doc = api();
    let statuses = error_statuses(&doc);
    let dir = tempfile::tempdir().unwrap();
    let app = app_in(dir.path(), Auth::default());

    // The detector itself: a path the router lacks and a method it lacks are both caught.
    let nowhere = send(
        &app,
        Request::builder()
            .uri("/v1/nowhere")
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert!(
        unrouted(&nowhere),
        "an unknown path answered {} {:?}",
        nowhere.status,
        String::from_utf8_lossy(&nowhere.body)
    );
    let wrong = send(
        &app,
        Request::builder()
            .method("PATCH")
            .uri(fill("/v1/codebooks/{name}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert!(
        unrouted(&wrong),
        "an unknown method answered {}",
        wrong.status
    );

    setup(&app).await;

    let ops = operations(&doc);
    let mut failures = Vec::new();
    for (m, p) in in_run_order() {
        let a = send(&app, request(m, p, None)).await;
        let where_ = format!("{} {}", m.to_uppercase(), fill(p));
        if unrouted(&a) {
            failures.push(format!(
                "{where_}: the app has no such route (answered {})",
                a.status
            ));
            continue;
        }
        // A route missing from the file is reported by routes::the_file_lists_exactly_the_routers_routes.
        let Some(op) = ops.iter().find(|o| o.method == m && o.path == p) else {
            continue;
        };
        for e in check_answer(&doc, op, &a, &statuses) {
            failures.push(format!("{where_}: {e}"));
        }
    }

    // The other way round: a method the router answers on a known path must be in ROUTES (and
    // so in the file). HEAD is left out: axum answers it on every GET route by itself.
    let paths: BTreeSet<&str> = codemerge::http::ROUTES.iter().map(|(_, p)| *p).collect();
    for p in paths {
        for m in ["get", "put", "post", "delete", "patch", "options"] {
            if codemerge::http::ROUTES.contains(&(m, p)) {
                continue;
            }
            let a = send(&app, request(m, p, None)).await;
            if !unrouted(&a) {
                failures.push(format!(
                    "{} {p} answers {} but is not in ROUTES",
                    m.to_uppercase(),
                    a.status
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "the app and api/openapi.yaml disagree:\n  {}",
        failures.join("\n  ")
    );
}

/// A request that must fail with `code`, on a codebook `c` with no entries and no base.
struct BadRequest {
    method: &'static str,
    /// The operation's path template.
    template: &'static str,
    uri: &'static str,
    body: Option<&'static str>,
    code: &'static str,
}

const BAD_REQUESTS: &[BadRequest] = &[
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}",
        uri: "/v1/codebooks/missing",
        body: None,
        code: "codebook_not_found",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}",
        uri: "/v1/codebooks/-bad",
        body: None,
        code: "invalid_name",
    },
    BadRequest {
        method: "put",
        template: "/v1/codebooks/{name}",
        uri: "/v1/codebooks/c",
        body: Some(r#"{"lamda": 1}"#),
        code: "invalid_config",
    },
    BadRequest {
        method: "put",
        template: "/v1/codebooks/{name}",
        uri: "/v1/codebooks/c",
        body: Some(r#"{"fingerprint_dim": 4}"#),
        code: "config_conflict",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/base",
        uri: "/v1/codebooks/c/base",
        body: None,
        code: "base_not_found",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/entries",
        uri: "/v1/codebooks/c/entries?limit=0",
        body: None,
        code: "invalid_parameter",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/entries/{seq}",
        uri: "/v1/codebooks/c/entries/x",
        body: None,
        code: "invalid_request",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/entries/{seq}",
        uri: "/v1/codebooks/c/entries/9",
        body: None,
        code: "entry_not_found",
    },
    BadRequest {
        method: "post",
        template: "/v1/codebooks/{name}/select",
        uri: "/v1/codebooks/c/select",
        body: Some("{}"),
        code: "codebook_empty",
    },
    BadRequest {
        method: "post",
        template: "/v1/codebooks/{name}/select",
        uri: "/v1/codebooks/c/select",
        body: Some(r#"{"strategy": "best"}"#),
        code: "unsupported_strategy",
    },
    BadRequest {
        method: "post",
        template: "/v1/codebooks/{name}/merge",
        uri: "/v1/codebooks/c/merge",
        body: Some(r#"{"method": "ties"}"#),
        code: "base_required",
    },
    BadRequest {
        method: "post",
        template: "/v1/codebooks/{name}/merge",
        uri: "/v1/codebooks/c/merge",
        body: Some(r#"{"method": "no_such_method"}"#),
        code: "unsupported_method",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/merged",
        uri: "/v1/codebooks/c/merged?bogus=1",
        body: None,
        code: "invalid_parameter",
    },
    BadRequest {
        method: "get",
        template: "/v1/codebooks/{name}/leverage",
        uri: "/v1/codebooks/c/leverage?k=0",
        body: None,
        code: "invalid_parameter",
    },
];

#[tokio::test]
async fn documented_errors_come_with_the_error_shape_and_their_status() {
    // Each of BAD_REQUESTS, checked against its operation's documented responses.
    let doc = api();
    let statuses = error_statuses(&doc);
    let dir = tempfile::tempdir().unwrap();
    let app = app_in(dir.path(), Auth::default());
    let ops = operations(&doc);
    let create = send(
        &app,
        Request::builder()
            .method("PUT")
            .uri("/v1/codebooks/c")
            .body(Body::from(r#"{"fingerprint_dim": 3}"#))
            .unwrap(),
    )
    .await;
    assert_eq!(create.status, StatusCode::CREATED);
    let mut failures = Vec::new();
    for case in BAD_REQUESTS {
        let (m, uri, want) = (case.method, case.uri, case.code);
        let mut r = Request::builder()
            .method(m.to_uppercase().as_str())
            .uri(uri);
        if case.body.is_some() {
            r = r.header("content-type", "application/json");
        }
        let a = send(&app, r.body(Body::from(case.body.unwrap_or(""))).unwrap()).await;
        let got = error_code(&a);
        if got.as_deref() != Some(want) {
            failures.push(format!(
                "{m} {uri}: wanted `{want}`, got {} {:?}",
                a.status,
                String::from_utf8_lossy(&a.body)
            ));
            continue;
        }
        for e in check_answer(&doc, operation(&ops, m, case.template), &a, &statuses) {
            failures.push(format!("{m} {uri}: {e}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
