//! Glue between async bodies and the synchronous domain: uploads are fed to a blocking worker
//! through a bounded channel (backpressure: the socket is read only as fast as chunks are
//! written), downloads are produced by a blocking worker into a bounded channel.

use std::time::Duration;

use axum::body::Body;
use bytes::Bytes;
use tokio::sync::mpsc;

/// Pieces in flight between the producer thread and the socket: bounded memory per download.
const DOWNLOAD_DEPTH: usize = 4;

/// Runs `produce` on a blocking thread; its pieces become the response body. When the client
/// goes away the channel closes and `emit` returns false, so the producer stops; a client that
/// takes no data for `stall` is treated as gone, so a stalled reader cannot hold a thread and
/// the pins of a merge forever.
pub fn blocking_body<F>(stall: Duration, produce: F) -> Body
where
    F: FnOnce(&mut dyn FnMut(Bytes) -> bool) -> Result<(), String> + Send + 'static,
{
    let (tx, rx) = mpsc::channel::<Result<Bytes, std::io::Error>>(DOWNLOAD_DEPTH);
    let handle = tokio::runtime::Handle::current();
    super::blocking(move || {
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
            tracing::error!(error = %e, "a streamed response failed midway; the client sees a cut-off body");
            let _ = tx.blocking_send(Err(std::io::Error::other(e)));
        }
    });
    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|item| (item, rx))
    });
    Body::from_stream(stream)
}
