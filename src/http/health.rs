//! `/healthz`, `/metrics` and the JSON 404 for unknown routes.

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::{ApiError, AppState};

pub async fn healthz() -> &'static str {
    "ok\n"
}

pub async fn metrics(State(app): State<AppState>) -> Response {
    let svc = app.svc.clone();
    let (codebooks, memory) = super::blocking(move || (svc.list_codebooks(), svc.memory()))
        .await
        .unwrap_or_default();
    let mut text = app.metrics.render(&codebooks, &memory);
    let (hits, misses) = app.svc.merge_cache_stats();
    text.push_str(&format!(
        "# HELP codemerge_merge_cache_hits_total Merges answered from the cache of recent outputs.\n# TYPE codemerge_merge_cache_hits_total counter\ncodemerge_merge_cache_hits_total {hits}\n# HELP codemerge_merge_cache_misses_total Merges computed.\n# TYPE codemerge_merge_cache_misses_total counter\ncodemerge_merge_cache_misses_total {misses}\n"
    ));
    let (band, passes) = app.svc.trim_cut_stats();
    text.push_str(&format!(
        "# HELP codemerge_trim_cuts_total ties trim cuts found, by one band pass or by radix passes (a band that missed or outgrew --trim-memory-bytes).\n# TYPE codemerge_trim_cuts_total counter\ncodemerge_trim_cuts_total{{way=\"band\"}} {band}\ncodemerge_trim_cuts_total{{way=\"passes\"}} {passes}\n"
    ));
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}

pub async fn not_found() -> ApiError {
    ApiError::new(
        axum::http::StatusCode::NOT_FOUND,
        "not_found",
        "no such route; the API is described in api/openapi.yaml",
    )
}
