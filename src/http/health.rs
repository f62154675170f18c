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
    let text = app.metrics.render(&codebooks, &memory);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}

pub async fn not_found() -> ApiError {
    ApiError::new(
        axum::http::StatusCode::NOT_FOUND,
        "not_found",
        "no such route; the API is described in api/openapi.yaml",
    )
}
