//! `/v1/codebooks` and `/v1/codebooks/{name}`.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};

use super::auth::Scope;
use super::extract::{CodebookPath, JsonBody, JsonCode, Path};
use super::{call, ApiError, AppState};
use crate::codebook::config::ConfigRequest;

impl JsonCode for ConfigRequest {
    const CODE: &'static str = "invalid_config";
}

/// 201 when the answer made something new, 200 when it found it there.
pub(super) fn created_or_ok(created: bool) -> StatusCode {
    if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    }
}

pub async fn create_codebook(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    JsonBody(request): JsonBody<ConfigRequest>,
) -> Result<Response, ApiError> {
    let (view, created) = call(&app, move |svc| svc.create_codebook(&name, request)).await?;
    Ok((created_or_ok(created), Json(view)).into_response())
}

pub async fn list_codebooks(
    State(app): State<AppState>,
    scope: Option<Extension<Scope>>,
) -> Result<Response, ApiError> {
    let mut all = call(&app, |svc| svc.list_codebooks()).await?;
    if let Some(Extension(scope)) = scope {
        all.retain(|c| scope.allows(&c.name));
    }
    Ok(Json(serde_json::json!({ "codebooks": all })).into_response())
}

pub async fn get_codebook(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
) -> Result<Response, ApiError> {
    let view = call(&app, move |svc| svc.get_codebook(&name)).await?;
    Ok(Json(view).into_response())
}

pub async fn delete_codebook(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
) -> Result<Response, ApiError> {
    call(&app, move |svc| svc.delete_codebook(&name)).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}
