//! `/v1/codebooks/{name}/entries…`: the upload of an entry (multipart parts streamed into a
//! blocking worker), the download of its checkpoint, the small reads, and pins.

use axum::extract::multipart::MultipartRejection;
use axum::extract::{Multipart, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::codebooks::created_or_ok;
use super::extract::{de, CodebookPath, EntryPath, JsonBody, JsonCode, Path, Query};
use super::multipart::{multipart_rejection, multipart_upload, Parts};
use super::stream::safetensors_response;
use super::{call, ApiError, AppState};
use crate::codebook::ingest::files::Received;
use crate::codebook::ingest::{EntryUpload, UploadResult};
use crate::codebook::Error;

pub async fn create_entry(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    let multipart = multipart.map_err(|e| multipart_rejection(&headers, e))?;
    let _permit = app.upload_permit()?;
    let start = move |svc: &_| EntryUpload::new(svc, &name);
    let (result, created) = multipart_upload(&app, multipart, start).await?;
    if created {
        app.metrics
            .add_committed_upload(result.entry.logical_bytes, result.stored_bytes);
    }
    Ok((created_or_ok(created), Json(result)).into_response())
}

impl Parts for EntryUpload {
    type Done = (UploadResult, bool);
    fn files(&mut self) -> &mut Received {
        &mut self.files
    }
    fn part(&mut self, name: &str, binary: bool, bytes: &[u8]) -> Result<(), Error> {
        EntryUpload::part(self, name, binary, bytes)
    }
    fn finish(self) -> Result<Self::Done, Error> {
        EntryUpload::finish(self)
    }
}

/// `GET .../entries?after=&limit=`; unknown parameters are ignored.
#[derive(Deserialize)]
pub struct ListQuery {
    #[serde(default, deserialize_with = "de::int")]
    after: Option<u64>,
    #[serde(default, deserialize_with = "de::int")]
    limit: Option<u64>,
}

pub async fn list_entries(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    Query(q): Query<ListQuery>,
) -> Result<Response, ApiError> {
    let after = q.after.unwrap_or(0);
    let limit = q.limit.unwrap_or(100);
    if limit == 0 || limit > 1000 {
        return Err(ApiError::unprocessable(
            "invalid_parameter",
            format!("`limit` must be between 1 and 1000, got {limit}"),
        ));
    }
    let (entries, next) = call(&app, move |svc| {
        svc.list_entries(&name, after, limit as usize)
    })
    .await?;
    Ok(Json(serde_json::json!({ "entries": entries, "next": next })).into_response())
}

pub async fn get_entry(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
) -> Result<Response, ApiError> {
    let entry = call(&app, move |svc| svc.get_entry(&name, seq)).await?;
    Ok(Json(entry).into_response())
}

/// The body of `PATCH .../entries/{seq}`.
#[derive(Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EntryPatch {
    pinned: Option<bool>,
}

impl JsonCode for EntryPatch {
    const CODE: &'static str = "invalid_parameter";
}

pub async fn patch_entry(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
    JsonBody(patch): JsonBody<EntryPatch>,
) -> Result<Response, ApiError> {
    let pinned = patch.pinned.ok_or_else(|| {
        ApiError::unprocessable(
            "invalid_parameter",
            r#"the body must set `pinned`: {"pinned": true} keeps the entry from eviction, {"pinned": false} lets it go"#,
        )
    })?;
    let entry = call(&app, move |svc| svc.set_pinned(&name, seq, pinned)).await?;
    Ok(Json(entry).into_response())
}

pub async fn delete_entry(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
) -> Result<Response, ApiError> {
    call(&app, move |svc| svc.delete_entry(&name, seq)).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

pub async fn get_checkpoint(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
) -> Result<Response, ApiError> {
    let stream = call(&app, move |svc| svc.checkpoint(&name, seq)).await?;
    Ok(safetensors_response(
        stream.content_length,
        &format!("entry-{seq}.safetensors"),
        app.stall(),
        move |emit| stream.run(emit),
    ))
}

pub async fn get_fingerprint(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
) -> Result<Response, ApiError> {
    let z = call(&app, move |svc| svc.fingerprint(&name, seq)).await?;
    Ok(Json(serde_json::json!({ "fingerprint": z })).into_response())
}
