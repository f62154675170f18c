//! `/v1/codebooks/{name}/archive`: a whole codebook as one tar file each way (the layout is
//! in `codebook::archive`). The download is streamed from pinned chunks; the upload creates
//! the codebook, and is limited per checkpoint (`--max-upload-bytes`), not as a whole.

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::extract::{CodebookPath, Path};
use super::stream::{blocking_body, raw_upload, RawUpload};
use super::{call, ApiError, AppState};
use crate::codebook::ingest::{ArchiveImport, Imported};
use crate::codebook::Error;

pub async fn get_archive(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
) -> Result<Response, ApiError> {
    let filename = format!("{name}.tar");
    let archive = call(&app, move |svc| svc.archive(&name)).await?;
    let headers = [
        (header::CONTENT_TYPE, "application/x-tar".to_string()),
        (header::CONTENT_LENGTH, archive.content_length.to_string()),
        (
            header::CONTENT_DISPOSITION,
            format!("attachment; filename=\"{filename}\""),
        ),
    ];
    let body = blocking_body(app.stall(), move |emit| archive.run(emit));
    Ok((headers, body).into_response())
}

pub async fn put_archive(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    body: Body,
) -> Result<Response, ApiError> {
    let _permit = app.upload_permit()?;
    let per_checkpoint = app.limits.max_upload_bytes;
    let start = move |svc: &_| ArchiveImport::new(svc, &name, per_checkpoint);
    let imported = raw_upload(&app, body, "the archive", u64::MAX, start).await?;
    app.metrics
        .add_committed_upload(imported.logical_bytes, imported.stored_bytes);
    Ok((StatusCode::CREATED, Json(imported)).into_response())
}

impl RawUpload for ArchiveImport {
    type Done = Imported;
    fn feed(&mut self, data: &[u8]) -> Result<(), Error> {
        ArchiveImport::feed(self, data)
    }
    fn finish(self) -> Result<Imported, Error> {
        ArchiveImport::finish(self)
    }
}
