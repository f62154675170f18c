//! Glue between async bodies and the synchronous domain, which runs on blocking threads:
//! uploads are fed to a blocking worker through a bounded channel (backpressure: the socket is
//! read only as fast as chunks are written), downloads are produced by a blocking worker into
//! a bounded channel.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use tokio::sync::mpsc;

use super::{blocking, ApiError};
use crate::codebook::{Error, Service};

/// Pieces in flight between the producer thread and the socket: bounded memory per download.
const DOWNLOAD_DEPTH: usize = 4;

/// Pieces of an upload in flight to its worker: bounded memory per upload.
const UPLOAD_DEPTH: usize = 8;

/// Runs `produce` on a blocking thread; its pieces become the response body. When the client
/// goes away the channel closes and `emit` returns false, so the producer stops; a client that
/// takes no data for `stall` is treated as gone, so a stalled reader cannot hold a thread and
/// the pins of a merge forever.
pub fn blocking_body<F>(stall: Duration, produce: F) -> Body
where
    F: FnOnce(&mut dyn FnMut(Bytes) -> bool) -> Result<(), Error> + Send + 'static,
{
    let (tx, rx) = mpsc::channel::<Result<Bytes, std::io::Error>>(DOWNLOAD_DEPTH);
    let handle = tokio::runtime::Handle::current();
    blocking(move || {
        let mut emit = |b: Bytes| {
            // Blocking threads may wait on the runtime: the send, bounded by the stall timeout.
            match handle.block_on(tokio::time::timeout(stall, tx.send(Ok(b)))) {
                Ok(Ok(())) => true,
                Ok(Err(_)) => false,
                Err(_) => {
                    tracing::warn!(
                        stall_s = stall.as_secs(),
                        "a client took no data for too long; ending its download"
                    );
                    false
                }
            }
        };
        if let Err(e) = produce(&mut emit) {
            // The status line is gone: this log and a cut-off body are all that can tell.
            tracing::error!(error = %e, "a streamed response failed midway; the client sees a cut-off body");
            let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
        }
    });
    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|item| (item, rx))
    });
    Body::from_stream(stream)
}

/// A stored or merged checkpoint as a download: `Content-Length` exact, body streamed.
pub fn safetensors_response(
    len: u64,
    filename: &str,
    stall: Duration,
    produce: impl FnOnce(&mut dyn FnMut(Bytes) -> bool) -> Result<(), Error> + Send + 'static,
) -> Response {
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{filename}\""),
            ),
        ],
        blocking_body(stall, produce),
    )
        .into_response()
}

/// An upload: `consume` runs on a blocking thread and takes the messages that `read` sends
/// while it reads the request body; `consume` returns None when the messages stopped before
/// the end (nothing is committed then). `read` gives up quietly (Ok) when `consume` stopped
/// taking messages: `consume`'s own error explains that best.
pub async fn upload<M, R, C, F, Fut>(svc: &Arc<Service>, consume: C, read: F) -> Result<R, ApiError>
where
    M: Send + 'static,
    R: Send + 'static,
    C: FnOnce(&Arc<Service>, &mut mpsc::Receiver<M>) -> Result<Option<R>, Error> + Send + 'static,
    F: FnOnce(mpsc::Sender<M>) -> Fut,
    Fut: Future<Output = Result<(), ApiError>>,
{
    let (tx, mut rx) = mpsc::channel::<M>(UPLOAD_DEPTH);
    let svc = svc.clone();
    // Spawned now, so that it takes messages while `read` runs.
    let worker = blocking(move || consume(&svc, &mut rx));
    // On a read error the sender is dropped with `read`, and the worker ends without committing.
    let read_result = read(tx).await;
    match (read_result, worker.await?) {
        (_, Err(e)) => Err(e.into()),
        (Err(e), _) => Err(e),
        (Ok(()), Ok(Some(r))) => Ok(r),
        (Ok(()), Ok(None)) => Err(ApiError::bad_request(
            "the upload ended before it was complete",
        )),
    }
}

/// Awaits one piece of a request body, giving up when the client sends nothing for `stall`.
pub async fn stalled<T>(stall: Duration, f: impl Future<Output = T>) -> Result<T, ApiError> {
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
