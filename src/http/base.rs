//! `/v1/codebooks/{name}/base`: the base checkpoint, a raw safetensors body each way.

use axum::body::Body;
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::codebooks::created_or_ok;
use super::extract::{CodebookPath, Path};
use super::stream::{raw_upload, safetensors_response, RawUpload};
use super::{call, ApiError, AppState};
use crate::codebook::ingest::BaseUpload;
use crate::codebook::Error;

pub async fn put_base(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    body: Body,
) -> Result<Response, ApiError> {
    let _permit = app.upload_permit()?;
    let limit = app.limits.max_upload_bytes;
    let start = move |svc: &_| BaseUpload::new(svc, &name);
    let (created, logical_bytes, new_bytes) =
        raw_upload(&app, body, "the base checkpoint", limit, start).await?;
    app.metrics.add_committed_upload(logical_bytes, new_bytes);
    let answer = Json(serde_json::json!({ "logical_bytes": logical_bytes }));
    Ok((created_or_ok(created), answer).into_response())
}

impl RawUpload for BaseUpload {
    type Done = (bool, u64, u64);
    fn feed(&mut self, data: &[u8]) -> Result<(), Error> {
        BaseUpload::feed(self, data)
    }
    fn finish(self) -> Result<Self::Done, Error> {
        BaseUpload::finish(self)
    }
}

pub async fn get_base(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
) -> Result<Response, ApiError> {
    let stream = call(&app, move |svc| svc.base(&name)).await?;
    Ok(safetensors_response(
        stream.content_length,
        "base.safetensors",
        app.stall(),
        move |emit| stream.run(emit),
    ))
}
