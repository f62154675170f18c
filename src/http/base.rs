//! `/v1/codebooks/{name}/base`: the base checkpoint, a raw safetensors body each way; a
//! checkpoint directory is put as multipart `checkpoint` and `file` parts (`.../base/files`
//! gives them back).

use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::codebooks::created_or_ok;
use super::extract::{CodebookPath, Path};
use super::multipart::{multipart_rejection, multipart_upload, Parts};
use super::stream::{raw_upload, safetensors_response, RawUpload};
use super::{call, ApiError, AppState};
use crate::codebook::ingest::files::Received;
use crate::codebook::ingest::BaseUpload;
use crate::codebook::Error;

pub async fn put_base(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    req: Request,
) -> Result<Response, ApiError> {
    let _permit = app.upload_permit()?;
    let multipart = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|t| t.to_ascii_lowercase().starts_with("multipart/form-data"));
    let (created, logical_bytes, new_bytes) = if multipart {
        let headers = req.headers().clone();
        let parts = Multipart::from_request(req, &())
            .await
            .map_err(|e| multipart_rejection(&headers, e))?;
        let start = move |svc: &_| BaseUpload::parts(svc, &name);
        multipart_upload(&app, parts, start).await?
    } else {
        let limit = app.limits.max_upload_bytes;
        let start = move |svc: &_| BaseUpload::new(svc, &name);
        let body = req.into_body();
        raw_upload(&app, body, "the base checkpoint", limit, start).await?
    };
    app.metrics.add_committed_upload(logical_bytes, new_bytes);
    let answer = Json(serde_json::json!({ "logical_bytes": logical_bytes }));
    Ok((created_or_ok(created), answer).into_response())
}

impl Parts for BaseUpload {
    type Done = (bool, u64, u64);
    fn files(&mut self) -> &mut Received {
        &mut self.files
    }
    fn part(&mut self, name: &str, _binary: bool, _bytes: &[u8]) -> Result<(), Error> {
        BaseUpload::part(self, name)
    }
    fn finish(self) -> Result<Self::Done, Error> {
        BaseUpload::finish(self)
    }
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
