//! `.../entries/{seq}/files` and `.../base/files`: the files a stored checkpoint was uploaded
//! as (a sharded checkpoint's shards and index, the side files of its directory), listed and
//! downloaded one by one, byte for byte.

use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::extract::{BaseFilePath, CodebookPath, EntryFilePath, EntryPath, Path};
use super::stream::safetensors_response;
use super::{call, ApiError, AppState};
use crate::codebook::download::{CheckpointStream, Stored};

pub async fn list_entry_files(
    State(app): State<AppState>,
    Path(EntryPath { name, seq }): Path<EntryPath>,
) -> Result<Response, ApiError> {
    list(app, name, Stored::Entry(seq)).await
}

pub async fn list_base_files(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
) -> Result<Response, ApiError> {
    list(app, name, Stored::Base).await
}

pub async fn get_entry_file(
    State(app): State<AppState>,
    Path(EntryFilePath { name, seq, file }): Path<EntryFilePath>,
) -> Result<Response, ApiError> {
    get(app, name, Stored::Entry(seq), file).await
}

pub async fn get_base_file(
    State(app): State<AppState>,
    Path(BaseFilePath { name, file }): Path<BaseFilePath>,
) -> Result<Response, ApiError> {
    get(app, name, Stored::Base, file).await
}

async fn list(app: AppState, name: String, which: Stored) -> Result<Response, ApiError> {
    let files = call(&app, move |svc| svc.files(&name, which)).await?;
    Ok(Json(serde_json::json!({ "files": files })).into_response())
}

async fn get(
    app: AppState,
    name: String,
    which: Stored,
    file: String,
) -> Result<Response, ApiError> {
    let for_header = file.clone();
    let stream: CheckpointStream = call(&app, move |svc| svc.file(&name, which, &file)).await?;
    Ok(safetensors_response(
        stream.content_length,
        &for_header,
        app.stall(),
        move |emit| stream.run(emit),
    ))
}
