//! Multipart uploads (`POST .../entries`, and `PUT .../base` of a checkpoint directory): the
//! body read part by part on the async side and handed to the upload's worker on a blocking
//! thread in arrival order. `checkpoint` and `file` parts are streamed; every other part is
//! small and read whole (at most the JSON body limit).

use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::multipart::Field;
use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::Multipart;
use axum::http::{header, HeaderMap};
use tokio::sync::mpsc::{Receiver, Sender};

use super::stream::{stalled, upload};
use super::{ApiError, AppState};
use crate::codebook::ingest::files::Received;
use crate::codebook::{Error, Service};

/// What the body reader hands the upload's worker, in the order the parts arrive.
enum Msg {
    /// A `checkpoint` part, with its file name.
    CheckpointStart(Option<String>),
    CheckpointData(Bytes),
    CheckpointEnd,
    /// A `file` part (a side file of a checkpoint directory), with its file name.
    FileStart(Option<String>),
    FileData(Bytes),
    FileEnd,
    Part {
        name: String,
        binary: bool,
        bytes: Bytes,
    },
    Finish,
}

/// An upload that takes multipart parts: its checkpoint and file parts go to `files`.
pub trait Parts: Sized {
    type Done: Send + 'static;
    fn files(&mut self) -> &mut Received;
    /// A small part, whole.
    fn part(&mut self, name: &str, binary: bool, bytes: &[u8]) -> Result<(), Error>;
    fn finish(self) -> Result<Self::Done, Error>;
}

/// Reads `multipart` into the upload that `start` makes on a blocking thread, and finishes it
/// at the body's end.
pub async fn multipart_upload<U, S>(
    app: &AppState,
    multipart: Multipart,
    start: S,
) -> Result<U::Done, ApiError>
where
    U: Parts,
    S: FnOnce(&Arc<Service>) -> Result<U, Error> + Send + 'static,
{
    let consume = move |svc: &_, rx: &mut Receiver<Msg>| {
        let mut up = start(svc)?;
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Msg::CheckpointStart(f) => up.files().checkpoint_start(f)?,
                Msg::CheckpointData(b) => up.files().checkpoint_data(&b)?,
                Msg::CheckpointEnd => up.files().checkpoint_end()?,
                Msg::FileStart(f) => up.files().file_start(f)?,
                Msg::FileData(b) => up.files().file_data(&b)?,
                Msg::FileEnd => up.files().file_end()?,
                Msg::Part {
                    name,
                    binary,
                    bytes,
                } => up.part(&name, binary, &bytes)?,
                Msg::Finish => return up.finish().map(Some),
            }
        }
        Ok(None) // the client went away: nothing is committed, pins are dropped.
    };
    upload(&app.svc, consume, |tx| read_parts(app, multipart, tx)).await
}

/// Reads the multipart body part by part: the checkpoint streamed, the small parts whole.
async fn read_parts(
    app: &AppState,
    mut multipart: Multipart,
    tx: Sender<Msg>,
) -> Result<(), ApiError> {
    let stall = app.stall();
    let max_part = app.limits.max_json_bytes;
    // A failed send means the worker stopped: its own error is the answer, which the client
    // reads best once it has sent its body (see `drain`).
    let mut left = DRAIN_BYTES;
    macro_rules! send {
        ($msg:expr) => {
            if tx.send($msg).await.is_err() {
                drain(stall, multipart, left).await;
                return Ok(());
            }
        };
        ($msg:expr, $field:expr, $parts:lifetime) => {
            if tx.send($msg).await.is_err() {
                left = drain_field(stall, &mut $field, left).await;
                break $parts;
            }
        };
    }
    'parts: while let Some(mut field) = stalled(stall, multipart.next_field())
        .await?
        .map_err(multipart_error)?
    {
        let part = field.name().unwrap_or("").to_string();
        if part == "checkpoint" || part == "file" {
            let file_name = field.file_name().map(str::to_string);
            let checkpoint = part == "checkpoint";
            send!(
                if checkpoint {
                    Msg::CheckpointStart(file_name)
                } else {
                    Msg::FileStart(file_name)
                },
                field,
                'parts
            );
            while let Some(chunk) = stalled(stall, field.chunk())
                .await?
                .map_err(multipart_error)?
            {
                app.metrics.add_uploaded_bytes(chunk.len() as u64);
                send!(
                    if checkpoint {
                        Msg::CheckpointData(chunk)
                    } else {
                        Msg::FileData(chunk)
                    },
                    field,
                    'parts
                );
            }
            send!(if checkpoint {
                Msg::CheckpointEnd
            } else {
                Msg::FileEnd
            });
            continue;
        }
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
        send!(Msg::Part {
            name: part,
            binary,
            bytes: Bytes::from(buf),
        });
    }
    if !tx.is_closed() {
        send!(Msg::Finish);
        return Ok(());
    }
    drain(stall, multipart, left).await;
    Ok(())
}

/// Bytes of a refused upload's body read and dropped before the answer goes out.
const DRAIN_BYTES: usize = 16 << 20;

/// Reads what is left of a refused upload's body, up to [`DRAIN_BYTES`]: a server that
/// answers and closes while the client is still sending resets the connection, and the client
/// may then never read the answer. A longer rest is left unread (the connection closes).
async fn drain(stall: Duration, mut multipart: Multipart, mut left: usize) {
    while let Ok(Ok(Some(mut field))) = stalled(stall, multipart.next_field()).await {
        left = drain_field(stall, &mut field, left).await;
        if left == 0 {
            return;
        }
    }
}

/// Reads and drops the rest of `field`, up to `left` bytes; what is left of `left`.
async fn drain_field(stall: Duration, field: &mut Field<'_>, mut left: usize) -> usize {
    while let Ok(Ok(Some(chunk))) = stalled(stall, field.chunk()).await {
        match left.checked_sub(chunk.len()) {
            Some(l) => left = l,
            None => return 0,
        }
    }
    left
}

fn multipart_error(e: MultipartError) -> ApiError {
    ApiError::unreadable_body(e.status(), "the multipart body", &e.body_text())
}

/// axum refuses a body that is not `multipart/form-data` with a boundary as a bare 400; the
/// client sent the wrong kind of body (415), or a multipart one it cannot have meant (400).
pub fn multipart_rejection(headers: &HeaderMap, e: MultipartRejection) -> ApiError {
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
        ApiError::unsupported_media_type(format!(
            "an entry is uploaded as multipart/form-data with a boundary, not `{content_type}`"
        ))
    }
}
