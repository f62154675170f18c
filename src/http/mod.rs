//! Transport only: the router, one file per resource, the error mapping, auth, and the glue
//! between async bodies and the synchronous domain (which runs on blocking threads).
//! Handlers unpack the request, call `codebook::Service`, and map the result. This module never
//! touches `store`.

mod archive;
pub mod auth;
mod base;
mod codebooks;
mod entries;
pub mod error;
mod extract;
mod files;
mod health;
mod merges;
pub mod metrics;
mod multipart;
mod stream;
mod ui;

use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post, put};
use axum::Router;

use crate::codebook::{Error, Service};
pub use error::ApiError;

#[derive(Clone, Debug)]
pub struct HttpLimits {
    /// Upload bodies (entries, base).
    pub max_upload_bytes: u64,
    /// JSON bodies and small multipart parts.
    pub max_json_bytes: usize,
    /// An upload that sends nothing, or a download that takes nothing, for this long is ended.
    pub stall_timeout_s: u64,
    /// Uploads (entries, base) received at once; one more is answered 429.
    pub max_concurrent_uploads: usize,
}

impl Default for HttpLimits {
    fn default() -> Self {
        HttpLimits {
            max_upload_bytes: 16 << 30,
            max_json_bytes: 64 << 20,
            stall_timeout_s: 60,
            max_concurrent_uploads: 16,
        }
    }
}

#[derive(Clone)]
pub struct AppState {
    pub svc: Arc<Service>,
    pub limits: HttpLimits,
    pub auth: Arc<auth::Auth>,
    pub metrics: Arc<metrics::Metrics>,
    /// One permit per upload in progress (`max_concurrent_uploads` of them).
    pub uploads: Arc<tokio::sync::Semaphore>,
}

impl AppState {
    /// A permit for one upload, held until its answer; 429 when all are taken. Refusing at
    /// once (rather than queueing) keeps a burst of large uploads from holding sockets and
    /// memory while they wait; the client retries after `Retry-After`.
    pub(crate) fn upload_permit(&self) -> Result<tokio::sync::OwnedSemaphorePermit, ApiError> {
        self.uploads
            .clone()
            .try_acquire_owned()
            .map_err(|_| ApiError::too_many_uploads(self.limits.max_concurrent_uploads))
    }

    /// How long an upload may send nothing, or a download take nothing, before it is ended.
    pub(crate) fn stall(&self) -> std::time::Duration {
        std::time::Duration::from_secs(self.limits.stall_timeout_s)
    }
}

/// Every route, as (method, path) in OpenAPI's spelling; `tests/it/openapi/routes.rs` checks that
/// `api/openapi.yaml` lists exactly these. The dashboard's pages (`ui`) are not API and are not
/// listed.
pub const ROUTES: &[(&str, &str)] = &[
    ("get", "/healthz"),
    ("get", "/metrics"),
    ("get", "/v1/codebooks"),
    ("put", "/v1/codebooks/{name}"),
    ("get", "/v1/codebooks/{name}"),
    ("delete", "/v1/codebooks/{name}"),
    ("put", "/v1/codebooks/{name}/base"),
    ("get", "/v1/codebooks/{name}/base"),
    ("post", "/v1/codebooks/{name}/entries"),
    ("get", "/v1/codebooks/{name}/entries"),
    ("get", "/v1/codebooks/{name}/entries/{seq}"),
    ("patch", "/v1/codebooks/{name}/entries/{seq}"),
    ("delete", "/v1/codebooks/{name}/entries/{seq}"),
    ("get", "/v1/codebooks/{name}/entries/{seq}/checkpoint"),
    ("get", "/v1/codebooks/{name}/entries/{seq}/fingerprint"),
    ("get", "/v1/codebooks/{name}/entries/{seq}/files"),
    ("get", "/v1/codebooks/{name}/entries/{seq}/files/{file}"),
    ("get", "/v1/codebooks/{name}/base/files"),
    ("get", "/v1/codebooks/{name}/base/files/{file}"),
    ("get", "/v1/codebooks/{name}/leverage"),
    ("post", "/v1/codebooks/{name}/select"),
    ("post", "/v1/codebooks/{name}/merge"),
    ("get", "/v1/codebooks/{name}/merged"),
    ("get", "/v1/codebooks/{name}/archive"),
    ("put", "/v1/codebooks/{name}/archive"),
];

/// `spawn_blocking` inside the request's span, so the domain's log lines carry its request id.
pub(crate) fn blocking<F, R>(f: F) -> tokio::task::JoinHandle<R>
where
    F: FnOnce() -> R + Send + 'static,
    R: Send + 'static,
{
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(f))
}

/// Runs one call of the (synchronous, blocking) domain on the blocking pool: what every
/// handler does between unpacking its request and mapping the result.
pub(crate) async fn call<F, R>(app: &AppState, f: F) -> Result<R, ApiError>
where
    F: FnOnce(&Arc<Service>) -> Result<R, Error> + Send + 'static,
    R: Send + 'static,
{
    let svc = app.svc.clone();
    Ok(blocking(move || f(&svc)).await??)
}

pub fn router(state: AppState) -> Router {
    let upload_limit =
        DefaultBodyLimit::max(usize::try_from(state.limits.max_upload_bytes).unwrap_or(usize::MAX));
    let json_limit = DefaultBodyLimit::max(state.limits.max_json_bytes);
    let v1 = Router::new()
        .route("/codebooks", get(codebooks::list_codebooks))
        .route(
            "/codebooks/{name}",
            put(codebooks::create_codebook)
                .get(codebooks::get_codebook)
                .delete(codebooks::delete_codebook),
        )
        .route(
            "/codebooks/{name}/base",
            put(base::put_base).get(base::get_base).layer(upload_limit),
        )
        .route(
            "/codebooks/{name}/entries",
            post(entries::create_entry)
                .get(entries::list_entries)
                .layer(upload_limit),
        )
        .route(
            "/codebooks/{name}/entries/{seq}",
            get(entries::get_entry)
                .patch(entries::patch_entry)
                .delete(entries::delete_entry),
        )
        .route(
            "/codebooks/{name}/entries/{seq}/checkpoint",
            get(entries::get_checkpoint),
        )
        .route(
            "/codebooks/{name}/entries/{seq}/fingerprint",
            get(entries::get_fingerprint),
        )
        .route(
            "/codebooks/{name}/entries/{seq}/files",
            get(files::list_entry_files),
        )
        .route(
            "/codebooks/{name}/entries/{seq}/files/{file}",
            get(files::get_entry_file),
        )
        .route("/codebooks/{name}/base/files", get(files::list_base_files))
        .route(
            "/codebooks/{name}/base/files/{file}",
            get(files::get_base_file),
        )
        .route("/codebooks/{name}/leverage", get(merges::get_leverage))
        .route("/codebooks/{name}/select", post(merges::select))
        .route("/codebooks/{name}/merge", post(merges::merge))
        .route("/codebooks/{name}/merged", get(merges::merged))
        .route(
            "/codebooks/{name}/archive",
            get(archive::get_archive)
                .put(archive::put_archive)
                .layer(DefaultBodyLimit::disable()),
        );
    Router::new()
        .route("/healthz", get(health::healthz))
        .route("/metrics", get(health::metrics))
        .nest("/v1", v1)
        .merge(ui::routes())
        .fallback(error::not_found)
        .method_not_allowed_fallback(error::method_not_allowed)
        .layer(json_limit)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_token,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            metrics::record,
        ))
        .with_state(state)
}
