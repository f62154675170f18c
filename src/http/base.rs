//! `/v1/codebooks/{name}/base`: the base checkpoint, a raw safetensors body each way.

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::StreamExt;
use tokio::sync::mpsc::Sender;

use super::codebooks::created_or_ok;
use super::extract::{CodebookPath, Path};
use super::stream::{safetensors_response, stalled, upload};
use super::{call, ApiError, AppState};
use crate::codebook::ingest::BaseUpload;

pub async fn put_base(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    body: Body,
) -> Result<Response, ApiError> {
    let _permit = app.upload_permit()?;
    // Some(piece) of the body, then None at its end.
    let consume = move |svc: &_, rx: &mut tokio::sync::mpsc::Receiver<Option<Bytes>>| {
        let mut up = BaseUpload::new(svc, &name)?;
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Some(b) => up.feed(&b)?,
                None => return up.finish().map(Some),
            }
        }
        Ok(None)
    };
    let (created, logical_bytes, new_bytes) =
        upload(&app.svc, consume, |tx| read_body(&app, body, tx)).await?;
    app.metrics.add_committed_upload(logical_bytes, new_bytes);
    let answer = Json(serde_json::json!({ "logical_bytes": logical_bytes }));
    Ok((created_or_ok(created), answer).into_response())
}

async fn read_body(app: &AppState, body: Body, tx: Sender<Option<Bytes>>) -> Result<(), ApiError> {
    let limit = app.limits.max_upload_bytes;
    let too_large = || {
        ApiError::too_large(format!(
            "the base checkpoint is larger than the server's limit of {limit} bytes"
        ))
    };
    let mut stream = body.into_data_stream();
    let mut total = 0u64;
    while let Some(chunk) = stalled(app.stall(), stream.next()).await? {
        let chunk = chunk.map_err(|e| {
            let over_limit = std::error::Error::source(&e)
                .is_some_and(|s| s.to_string().contains("length limit"))
                || e.to_string().contains("length limit");
            if over_limit {
                too_large()
            } else {
                ApiError::bad_request(format!("the body could not be read: {e}"))
            }
        })?;
        total += chunk.len() as u64;
        app.metrics.add_uploaded_bytes(chunk.len() as u64);
        if total > limit {
            return Err(too_large());
        }
        if tx.send(Some(chunk)).await.is_err() {
            return Ok(());
        }
    }
    let _ = tx.send(None).await;
    Ok(())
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
