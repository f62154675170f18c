//! `/healthz` and `/metrics`.

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::AppState;

pub async fn healthz() -> &'static str {
    "ok\n"
}

pub async fn metrics(State(app): State<AppState>) -> Response {
    let svc = app.svc.clone();
    let text = super::blocking(move || {
        let server = super::metrics::ServerCounters {
            merge_cache: svc.merge_cache_stats(),
            trim_cuts: svc.trim_cut_stats(),
            chunk_checks: svc.chunk_check_stats(),
        };
        app.metrics
            .render(&svc.known_codebooks(), &svc.memory(), &server)
    })
    .await
    .unwrap_or_default();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}
