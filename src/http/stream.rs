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
use futures_util::StreamExt;
use tokio::sync::mpsc;

use super::{blocking, ApiError, AppState};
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

/// An upload whose body is one file, taken in pieces (the base, an archive).
pub trait RawUpload: Sized {
    type Done: Send + 'static;
    fn feed(&mut self, data: &[u8]) -> Result<(), Error>;
    fn finish(self) -> Result<Self::Done, Error>;
}

/// Reads a raw body of at most `limit` bytes (`what` names it in the 413) into the upload
/// that `start` makes on a blocking thread, and finishes it at the body's end.
pub async fn raw_upload<U, S>(
    app: &AppState,
    body: Body,
    what: &'static str,
    limit: u64,
    start: S,
) -> Result<U::Done, ApiError>
where
    U: RawUpload,
    S: FnOnce(&Arc<Service>) -> Result<U, Error> + Send + 'static,
{
    // Some(piece) of the body, then None at its end.
    let consume = move |svc: &_, rx: &mut mpsc::Receiver<Option<Bytes>>| {
        let mut up = start(svc)?;
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Some(b) => up.feed(&b)?,
                None => return up.finish().map(Some),
            }
        }
        Ok(None)
    };
    upload(&app.svc, consume, |tx| read_raw(app, body, tx, what, limit)).await
}

async fn read_raw(
    app: &AppState,
    body: Body,
    tx: mpsc::Sender<Option<Bytes>>,
    what: &str,
    limit: u64,
) -> Result<(), ApiError> {
    let too_large = || {
        ApiError::too_large(format!(
            "{what} is larger than the server's limit of {limit} bytes"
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
