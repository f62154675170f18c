//! `/v1/codebooks/{name}/entries…`: the upload of an entry (multipart parts streamed into a
//! blocking worker), the download of its checkpoint, the small reads, and pins.

use axum::body::Bytes;
use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::{Multipart, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use tokio::sync::mpsc::Sender;

use super::codebooks::created_or_ok;
use super::extract::{de, CodebookPath, EntryPath, JsonBody, JsonCode, Path, Query};
use super::stream::{safetensors_response, stalled, upload};
use super::{call, ApiError, AppState};
use crate::codebook::ingest::EntryUpload;

/// What the body reader hands the upload's worker, in the order the parts arrive.
enum Msg {
    CheckpointStart,
    CheckpointData(Bytes),
    CheckpointEnd,
    Part {
        name: String,
        binary: bool,
        bytes: Bytes,
    },
    Finish,
}

pub async fn create_entry(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    let multipart = multipart.map_err(|e| multipart_rejection(&headers, e))?;
    let _permit = app.upload_permit()?;
    let consume = move |svc: &_, rx: &mut tokio::sync::mpsc::Receiver<Msg>| {
        let mut up = EntryUpload::new(svc, &name)?;
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Msg::CheckpointStart => up.checkpoint_start()?,
                Msg::CheckpointData(b) => up.checkpoint_data(&b)?,
                Msg::CheckpointEnd => up.checkpoint_end()?,
                Msg::Part {
                    name,
                    binary,
                    bytes,
                } => up.part(&name, binary, &bytes)?,
                Msg::Finish => return up.finish().map(Some),
            }
        }
        Ok(None) // the client went away: nothing is committed, pins are dropped.
    };
    let (result, created) = upload(&app.svc, consume, |tx| read_parts(&app, multipart, tx)).await?;
    if created {
        app.metrics
            .add_committed_upload(result.entry.logical_bytes, result.stored_bytes);
    }
    Ok((created_or_ok(created), Json(result)).into_response())
}

/// Reads the multipart body part by part: the checkpoint streamed, the small parts whole.
async fn read_parts(
    app: &AppState,
    mut multipart: Multipart,
    tx: Sender<Msg>,
) -> Result<(), ApiError> {
    let stall = app.stall();
    let max_part = app.limits.max_json_bytes;
    // A failed send means the worker stopped: its own error is the answer.
    macro_rules! send {
        ($msg:expr) => {
            if tx.send($msg).await.is_err() {
                return Ok(());
            }
        };
    }
    while let Some(mut field) = stalled(stall, multipart.next_field())
        .await?
        .map_err(multipart_error)?
    {
        let part = field.name().unwrap_or("").to_string();
        if part == "checkpoint" {
            send!(Msg::CheckpointStart);
            while let Some(chunk) = stalled(stall, field.chunk())
                .await?
                .map_err(multipart_error)?
            {
                app.metrics.add_uploaded_bytes(chunk.len() as u64);
                send!(Msg::CheckpointData(chunk));
            }
            send!(Msg::CheckpointEnd);
            continue;
        }
        let binary = field
            .content_type()
            .is_some_and(|t| t.starts_with("application/octet-stream"));
        let mut buf = Vec::new();
        while let Some(chunk) = stalled(stall, field.chunk())
            .await?
            .map_err(multipart_error)?
        {
            if buf.len() + chunk.len() > max_part {
                return Err(ApiError::too_large(format!(
                    "the `{part}` part is over {max_part} bytes"
                )));
            }
            buf.extend_from_slice(&chunk);
        }
        send!(Msg::Part {
            name: part,
            binary,
            bytes: Bytes::from(buf),
        });
    }
    send!(Msg::Finish);
    Ok(())
}

fn multipart_error(e: MultipartError) -> ApiError {
    ApiError::unreadable_body(e.status(), "the multipart body", &e.body_text())
}

/// axum refuses a body that is not `multipart/form-data` with a boundary as a bare 400; the
/// client sent the wrong kind of body (415), or a multipart one it cannot have meant (400).
fn multipart_rejection(headers: &HeaderMap, e: MultipartRejection) -> ApiError {
    let content_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if content_type
        .to_ascii_lowercase()
        .starts_with("multipart/form-data")
    {
        ApiError::bad_request(format!(
            "the multipart body could not be read: {}",
            e.body_text()
        ))
    } else {
        ApiError::unsupported_media_type(format!(
            "an entry is uploaded as multipart/form-data with a boundary, not `{content_type}`"
        ))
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
