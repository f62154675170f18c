//! `/v1/codebooks/{name}/entries…` and `/base`: uploads (streamed into a blocking worker),
//! downloads (streamed out of one), and the small reads.

use std::collections::HashMap;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::StreamExt;
use tokio::sync::mpsc;

use super::error::unsupported_media_type;
use super::stream::blocking_body;
use super::{ApiError, AppState};
use crate::codebook::ingest::{BaseUpload, EntryUpload};
use crate::codebook::merge::CheckpointStream;
use crate::codebook::Error;

/// Pieces of an upload in flight to the worker: bounded memory per upload.
const UPLOAD_DEPTH: usize = 8;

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

/// Awaits one piece of a request body, giving up when the client sends nothing for `stall`.
async fn stalled<T>(
    stall: Duration,
    f: impl std::future::Future<Output = T>,
) -> Result<T, ApiError> {
    tokio::time::timeout(stall, f).await.map_err(|_| {
        ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "request_timeout",
            format!(
                "the upload sent nothing for {} s; nothing was stored",
                stall.as_secs()
            ),
        )
    })
}

fn multipart_error(e: MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        return ApiError::too_large(format!(
            "the upload is larger than the server's limit: {}",
            e.body_text()
        ));
    }
    ApiError::bad_request(format!(
        "the multipart body could not be read: {}",
        e.body_text()
    ))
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
        unsupported_media_type(format!(
            "an entry is uploaded as multipart/form-data with a boundary, not `{content_type}`"
        ))
    }
}

pub async fn create_entry(
    State(app): State<AppState>,
    Path(name): Path<String>,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    let mut multipart = multipart.map_err(|e| multipart_rejection(&headers, e))?;
    let _permit = app.upload_permit()?;
    let stall = Duration::from_secs(app.limits.stall_timeout_s);
    let (tx, mut rx) = mpsc::channel::<Msg>(UPLOAD_DEPTH);
    let svc = app.svc.clone();
    let worker = super::blocking(move || -> Result<_, Error> {
        let mut up = EntryUpload::new(&svc, &name)?;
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
    });
    let max_part = app.limits.max_json_bytes;
    let read = async {
        while let Some(mut field) = stalled(stall, multipart.next_field())
            .await?
            .map_err(multipart_error)?
        {
            let part = field.name().unwrap_or("").to_string();
            if part == "checkpoint" {
                if tx.send(Msg::CheckpointStart).await.is_err() {
                    return Ok(false);
                }
                while let Some(chunk) = stalled(stall, field.chunk())
                    .await?
                    .map_err(multipart_error)?
                {
                    app.metrics.add_uploaded_bytes(chunk.len() as u64);
                    if tx.send(Msg::CheckpointData(chunk)).await.is_err() {
                        return Ok(false);
                    }
                }
                if tx.send(Msg::CheckpointEnd).await.is_err() {
                    return Ok(false);
                }
            } else {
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
                if tx
                    .send(Msg::Part {
                        name: part,
                        binary,
                        bytes: Bytes::from(buf),
                    })
                    .await
                    .is_err()
                {
                    return Ok(false);
                }
            }
        }
        Ok::<bool, ApiError>(tx.send(Msg::Finish).await.is_ok())
    };
    let read_result = read.await;
    // On a read error the sender drops here, and the worker ends without committing.
    drop(tx);
    let outcome = worker.await?;
    match (read_result, outcome) {
        // The worker's own error explains an early stop best.
        (_, Err(e)) => Err(e.into()),
        (Err(e), _) => Err(e),
        (Ok(_), Ok(Some((result, created)))) => {
            if created {
                app.metrics
                    .add_committed_upload(result.entry.logical_bytes, result.stored_bytes);
            }
            let status = if created {
                StatusCode::CREATED
            } else {
                StatusCode::OK
            };
            Ok((status, Json(result)).into_response())
        }
        (Ok(_), Ok(None)) => Err(ApiError::bad_request(
            "the upload ended before it was complete",
        )),
    }
}

pub async fn put_base(
    State(app): State<AppState>,
    Path(name): Path<String>,
    body: Body,
) -> Result<Response, ApiError> {
    let _permit = app.upload_permit()?;
    let stall = Duration::from_secs(app.limits.stall_timeout_s);
    let (tx, mut rx) = mpsc::channel::<Option<Bytes>>(UPLOAD_DEPTH);
    let svc = app.svc.clone();
    let worker = super::blocking(move || -> Result<Option<(bool, u64, u64)>, Error> {
        let mut up = BaseUpload::new(&svc, &name)?;
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Some(b) => up.feed(&b)?,
                None => return up.finish().map(Some),
            }
        }
        Ok(None)
    });
    let limit = app.limits.max_upload_bytes;
    let read = async {
        let mut stream = body.into_data_stream();
        let mut total = 0u64;
        while let Some(chunk) = stalled(stall, stream.next()).await? {
            let chunk = chunk.map_err(|e| {
                if std::error::Error::source(&e)
                    .is_some_and(|s| s.to_string().contains("length limit"))
                    || e.to_string().contains("length limit")
                {
                    ApiError::too_large(format!(
                        "the base checkpoint is larger than the server's limit of {limit} bytes"
                    ))
                } else {
                    ApiError::bad_request(format!("the body could not be read: {e}"))
                }
            })?;
            total += chunk.len() as u64;
            app.metrics.add_uploaded_bytes(chunk.len() as u64);
            if total > limit {
                return Err(ApiError::too_large(format!(
                    "the base checkpoint is larger than the server's limit of {limit} bytes"
                )));
            }
            if tx.send(Some(chunk)).await.is_err() {
                return Ok(());
            }
        }
        let _ = tx.send(None).await;
        Ok(())
    };
    let read_result = read.await;
    drop(tx);
    match (read_result, worker.await?) {
        (_, Err(e)) => Err(e.into()),
        (Err(e), _) => Err(e),
        (Ok(()), Ok(Some((created, logical_bytes, new_bytes)))) => {
            app.metrics.add_committed_upload(logical_bytes, new_bytes);
            let status = if created {
                StatusCode::CREATED
            } else {
                StatusCode::OK
            };
            Ok((
                status,
                Json(serde_json::json!({ "logical_bytes": logical_bytes })),
            )
                .into_response())
        }
        (Ok(()), Ok(None)) => Err(ApiError::bad_request(
            "the upload ended before it was complete",
        )),
    }
}

pub async fn get_base(
    State(app): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let svc = app.svc.clone();
    let stream = super::blocking(move || svc.base(&name)).await??;
    Ok(safetensors_response(
        stream,
        "base.safetensors",
        Duration::from_secs(app.limits.stall_timeout_s),
    ))
}

fn safetensors_response(stream: CheckpointStream, filename: &str, stall: Duration) -> Response {
    let len = stream.content_length;
    let body = blocking_body(stall, move |emit| {
        stream.run(emit).map_err(|e| e.to_string())
    });
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{filename}\""),
            ),
        ],
        body,
    )
        .into_response()
}

pub(super) fn query_u64(q: &HashMap<String, String>, key: &str) -> Result<Option<u64>, ApiError> {
    q.get(key)
        .map(|v| {
            v.parse::<u64>().map_err(|_| {
                ApiError::unprocessable(
                    "invalid_parameter",
                    format!("`{key}` must be a non-negative integer, got `{v}`"),
                )
            })
        })
        .transpose()
}

pub async fn list_entries(
    State(app): State<AppState>,
    Path(name): Path<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    let after = query_u64(&q, "after")?.unwrap_or(0);
    let limit = query_u64(&q, "limit")?.unwrap_or(100);
    if limit == 0 || limit > 1000 {
        return Err(ApiError::unprocessable(
            "invalid_parameter",
            format!("`limit` must be between 1 and 1000, got {limit}"),
        ));
    }
    let svc = app.svc.clone();
    let (entries, next) =
        super::blocking(move || svc.list_entries(&name, after, limit as usize)).await??;
    Ok(Json(serde_json::json!({ "entries": entries, "next": next })).into_response())
}

fn parse_seq(s: &str) -> Result<u64, ApiError> {
    s.parse::<u64>().map_err(|_| {
        ApiError::bad_request(format!("`{s}` is not an entry seq (a positive integer)"))
    })
}

pub async fn get_entry(
    State(app): State<AppState>,
    Path((name, seq)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let seq = parse_seq(&seq)?;
    let svc = app.svc.clone();
    let entry = super::blocking(move || svc.get_entry(&name, seq)).await??;
    Ok(Json(entry).into_response())
}

pub async fn delete_entry(
    State(app): State<AppState>,
    Path((name, seq)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let seq = parse_seq(&seq)?;
    let svc = app.svc.clone();
    super::blocking(move || svc.delete_entry(&name, seq)).await??;
    Ok(StatusCode::NO_CONTENT.into_response())
}

pub async fn get_checkpoint(
    State(app): State<AppState>,
    Path((name, seq)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let seq = parse_seq(&seq)?;
    let svc = app.svc.clone();
    let stream = super::blocking(move || svc.checkpoint(&name, seq)).await??;
    let stall = Duration::from_secs(app.limits.stall_timeout_s);
    Ok(safetensors_response(
        stream,
        &format!("entry-{seq}.safetensors"),
        stall,
    ))
}

pub async fn get_fingerprint(
    State(app): State<AppState>,
    Path((name, seq)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let seq = parse_seq(&seq)?;
    let svc = app.svc.clone();
    let z = super::blocking(move || svc.fingerprint(&name, seq)).await??;
    Ok(Json(serde_json::json!({ "fingerprint": z })).into_response())
}
