//! `/v1/codebooks` and `/v1/codebooks/{name}`.

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};

use super::auth::Scope;
use super::{ApiError, AppState};
use crate::codebook::config::ConfigRequest;

/// Parses a JSON body; an empty body is `{}`.
pub(super) fn parse_json<T: serde::de::DeserializeOwned + Default>(
    body: &[u8],
    code: &'static str,
) -> Result<T, ApiError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    serde_json::from_slice(body)
        .map_err(|e| ApiError::unprocessable(code, format!("the request body is not valid: {e}")))
}

pub async fn create_codebook(
    State(app): State<AppState>,
    Path(name): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let request: ConfigRequest = parse_json(&body, "invalid_config")?;
    let svc = app.svc.clone();
    let (view, created) = super::blocking(move || svc.create_codebook(&name, request)).await??;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(view)).into_response())
}

pub async fn list_codebooks(
    State(app): State<AppState>,
    scope: Option<Extension<Scope>>,
) -> Result<Response, ApiError> {
    let svc = app.svc.clone();
    let mut all = super::blocking(move || svc.list_codebooks()).await?;
    if let Some(Extension(scope)) = scope {
        all.retain(|c| scope.allows(&c.name));
    }
    Ok(Json(serde_json::json!({ "codebooks": all })).into_response())
}

pub async fn get_codebook(
    State(app): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let svc = app.svc.clone();
    let view = super::blocking(move || svc.get_codebook(&name)).await??;
    Ok(Json(view).into_response())
}

pub async fn delete_codebook(
    State(app): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let svc = app.svc.clone();
    super::blocking(move || svc.delete_codebook(&name)).await??;
    Ok(StatusCode::NO_CONTENT.into_response())
}
