//! codemerge: a checkpoint store and model-merging server.
//!
//! A request reads top to bottom: `http` (transport) → `codebook` (the domain) → `math` (pure
//! maths) and `store` (bytes on disk), with `safetensors` for the file format; `pg` is the
//! domain's metadata in PostgreSQL, plugged in under `codebook` through its `Metadata` trait. `math`, `store`
//! and `safetensors` never import `http` or `codebook`; `http` never touches `store`. `cli` is
//! the other side of the wire: the client subcommands, talking HTTP to a server.

pub mod cli;
pub mod codebook;
pub mod config;
pub mod http;
pub mod math;
pub mod pg;
pub mod safetensors;
pub mod store;

use std::sync::Arc;

use codebook::{Limits, Service};
use http::{auth::Auth, metrics::Metrics, AppState, HttpLimits};

/// Opens the storage and builds the app around it: what `main` serves and tests drive.
pub fn open_app(
    storage: &store::Storage,
    limits: Limits,
    http_limits: HttpLimits,
    auth: Auth,
) -> Result<(axum::Router, Arc<Service>), codebook::Error> {
    let svc = match &storage.metadata {
        None => Service::open(store::open(storage, limits.merge_cache_bytes)?, limits)?,
        Some(url) => {
            let (chunks, cache) = store::open_chunks(storage, limits.merge_cache_bytes)?;
            let empty = || Ok(chunks.list()?.is_empty());
            let grace = std::time::Duration::from_secs(storage.chunk_grace_s);
            let metadata = Arc::new(pg::open(
                url,
                &storage.chunks_name(),
                &empty,
                grace,
                &storage.data_dir,
            )?);
            Service::open_on(metadata, chunks, cache, limits)?
        }
    };
    Ok((app_on(svc.clone(), http_limits, auth), svc))
}

/// The app around an opened service (a test may open one on metadata of its own).
pub fn app_on(svc: Arc<Service>, http_limits: HttpLimits, auth: Auth) -> axum::Router {
    let state = AppState {
        svc,
        uploads: Arc::new(tokio::sync::Semaphore::new(
            http_limits.max_concurrent_uploads,
        )),
        limits: http_limits,
        auth: Arc::new(auth),
        metrics: Arc::new(Metrics::default()),
    };
    http::router(state)
}
