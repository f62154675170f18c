//! [`StreamReader`]: a push parser for a whole safetensors file arriving in pieces of any size.
//! It buffers only the length prefix and the header; tensor bytes go to a [`TensorSink`] as
//! they arrive.
//!
//! Must not: buffer the data section, allocate a header before its bytes have arrived, or do
//! I/O itself (the caller feeds it, e.g. from a multipart part).

use super::header::{parse_header, Header, Limits, TensorInfo};
use super::SafetensorsError;

/// Header buffers start at most this big and grow as bytes arrive, so that a 16-byte request
/// claiming a 100 MB header costs 16 bytes, not 100 MB.
const INITIAL_HEADER_CAPACITY: u64 = 64 * 1024;
const LENGTH_PREFIX_BYTES: usize = 8;

/// Receives a file's contents from a [`StreamReader`], in order: `header` once, then for each
/// tensor in `header.tensors` order zero or more `tensor_data` calls (pieces in order, together
/// exactly the tensor's bytes) followed by one `tensor_end` (also for zero-byte tensors).
/// `index` is the tensor's position in `header.tensors`. Returning an error aborts the stream
/// with that error (use [`SafetensorsError::Sink`] for the sink's own reasons).
pub trait TensorSink {
    /// `raw_header` is the N header bytes exactly as received, padding included.
    fn header(&mut self, header: &Header, raw_header: &[u8]) -> Result<(), SafetensorsError>;
    fn tensor_data(
        &mut self,
        index: usize,
        tensor: &TensorInfo,
        bytes: &[u8],
    ) -> Result<(), SafetensorsError>;
    fn tensor_end(&mut self, index: usize, tensor: &TensorInfo) -> Result<(), SafetensorsError>;
}

enum State {
    Prefix {
        buf: [u8; LENGTH_PREFIX_BYTES],
        have: usize,
    },
    Header {
        expected: u64,
        buf: Vec<u8>,
    },
    Data {
        header: Header,
        raw_header: Vec<u8>,
        /// Bytes of the data section seen so far.
        pos: u64,
        /// First tensor whose `tensor_end` has not been sent yet.
        next: usize,
    },
    /// An error was returned; the stream cannot be resumed.
    Failed,
}

/// Push parser for one safetensors file. Call [`feed`](Self::feed) with each piece, then
/// [`finish`](Self::finish). After any error the reader is spent: every later call fails with
/// [`SafetensorsError::ReaderFailed`].
pub struct StreamReader {
    limits: Limits,
    state: State,
    consumed_bytes: u64,
}

impl StreamReader {
    pub fn new(limits: Limits) -> Self {
        StreamReader {
            limits,
            state: State::Prefix {
                buf: [0; LENGTH_PREFIX_BYTES],
                have: 0,
            },
            consumed_bytes: 0,
        }
    }

    /// Bytes of the file accepted so far.
    pub fn consumed_bytes(&self) -> u64 {
        self.consumed_bytes
    }

    /// The parsed header, once all of it has arrived.
    pub fn header(&self) -> Option<&Header> {
        match &self.state {
            State::Data { header, .. } => Some(header),
            _ => None,
        }
    }

    /// The raw header bytes (as passed to [`TensorSink::header`]), once all have arrived.
    pub fn raw_header(&self) -> Option<&[u8]> {
        match &self.state {
            State::Data { raw_header, .. } => Some(raw_header),
            _ => None,
        }
    }

    /// Takes the next piece of the file. Errors as soon as the bytes so far are invalid: a header
    /// length over the limit (before any header byte is buffered), an invalid header, or bytes
    /// past the end of the data section.
    pub fn feed(
        &mut self,
        data: &[u8],
        sink: &mut impl TensorSink,
    ) -> Result<(), SafetensorsError> {
        let result = self.feed_inner(data, sink);
        if result.is_err() {
            self.state = State::Failed;
        }
        result
    }

    /// Ends the stream: the header if the file was complete, else what was missing. Every sink
    /// callback has already been made by `feed` (a complete file's last `tensor_end` is sent as
    /// soon as its last byte arrives); the sink is taken so a caller's code reads the same
    /// whichever call completes the file.
    pub fn finish(self, _sink: &mut impl TensorSink) -> Result<Header, SafetensorsError> {
        match self.state {
            State::Prefix { have, .. } => {
                Err(SafetensorsError::LengthPrefixTruncated { got: have })
            }
            State::Header { expected, buf } => Err(SafetensorsError::HeaderTruncated {
                got: buf.len() as u64,
                expected,
            }),
            State::Data {
                header, pos, next, ..
            } => {
                if pos < header.data_bytes {
                    let name = header
                        .tensors
                        .get(next)
                        .map(|t| t.name.clone())
                        .unwrap_or_default();
                    Err(SafetensorsError::DataTruncated {
                        name,
                        got: pos,
                        expected: header.data_bytes,
                    })
                } else {
                    Ok(header)
                }
            }
            State::Failed => Err(SafetensorsError::ReaderFailed),
        }
    }

    fn feed_inner(
        &mut self,
        mut data: &[u8],
        sink: &mut impl TensorSink,
    ) -> Result<(), SafetensorsError> {
        loop {
            match &mut self.state {
                State::Prefix { buf, have } => {
                    let take = (LENGTH_PREFIX_BYTES - *have).min(data.len());
                    buf[*have..*have + take].copy_from_slice(&data[..take]);
                    *have += take;
                    self.consumed_bytes += take as u64;
                    data = &data[take..];
                    if *have < LENGTH_PREFIX_BYTES {
                        return Ok(());
                    }
                    let expected = u64::from_le_bytes(*buf);
                    if expected > self.limits.max_header_bytes {
                        return Err(SafetensorsError::HeaderTooLarge {
                            header_bytes: expected,
                            limit: self.limits.max_header_bytes,
                        });
                    }
                    // Bounded by INITIAL_HEADER_CAPACITY, so the cast cannot truncate.
                    let capacity = expected.min(INITIAL_HEADER_CAPACITY) as usize;
                    self.state = State::Header {
                        expected,
                        buf: Vec::with_capacity(capacity),
                    };
                }
                State::Header { expected, buf } => {
                    let missing = *expected - buf.len() as u64;
                    // At most data.len(), so the cast cannot truncate.
                    let take = missing.min(data.len() as u64) as usize;
                    buf.extend_from_slice(&data[..take]);
                    self.consumed_bytes += take as u64;
                    data = &data[take..];
                    if (buf.len() as u64) < *expected {
                        return Ok(());
                    }
                    let raw_header = std::mem::take(buf);
                    let header = parse_header(&raw_header, &self.limits)?;
                    sink.header(&header, &raw_header)?;
                    // Fall through to Data even with no bytes left: zero-byte tensors at offset
                    // 0 get their tensor_end now.
                    self.state = State::Data {
                        header,
                        raw_header,
                        pos: 0,
                        next: 0,
                    };
                }
                State::Data {
                    header, pos, next, ..
                } => {
                    let before = *pos;
                    let result = feed_data(header, pos, next, data, sink);
                    self.consumed_bytes += *pos - before;
                    return result;
                }
                State::Failed => return Err(SafetensorsError::ReaderFailed),
            }
        }
    }
}

/// Hands `data` to the sink tensor by tensor, sending `tensor_end` for every tensor whose last
/// byte has arrived (zero-byte ones included) before looking at more bytes.
fn feed_data(
    header: &Header,
    pos: &mut u64,
    next: &mut usize,
    mut data: &[u8],
    sink: &mut impl TensorSink,
) -> Result<(), SafetensorsError> {
    loop {
        while let Some(t) = header.tensors.get(*next) {
            if t.end > *pos {
                break;
            }
            sink.tensor_end(*next, t)?;
            *next += 1;
        }
        if data.is_empty() {
            return Ok(());
        }
        let Some(t) = header.tensors.get(*next) else {
            return Err(SafetensorsError::TrailingBytes {
                data_bytes: header.data_bytes,
                extra_bytes: data.len() as u64,
            });
        };
        // t.end > *pos (loop above); the piece is at most data.len(), so the cast is lossless.
        let take = (t.end - *pos).min(data.len() as u64) as usize;
        sink.tensor_data(*next, t, &data[..take])?;
        *pos += take as u64;
        data = &data[take..];
    }
}
