//! [`CheckpointIngest`]: one safetensors checkpoint arriving in pieces, through the stream
//! reader (header and size checks) into a [`ChunkSink`], and the errors it reports.

use std::sync::Arc;

use super::ChunkSink;
use crate::codebook::records::{Manifest, Schema};
use crate::codebook::{Error, Result, Service};
use crate::safetensors::{SafetensorsError, StreamReader};

/// A checkpoint being received: the stream reader and its sink.
pub struct CheckpointIngest {
    reader: StreamReader,
    pub sink: ChunkSink,
}

/// Turns a stream-reader error into the domain's: a sink error carries the domain's message.
fn reader_err(e: SafetensorsError) -> Error {
    match e {
        SafetensorsError::Sink(m) => Error::InvalidUpload(m),
        other => Error::InvalidSafetensors(format!(
            "the checkpoint is not a valid safetensors file: {other}"
        )),
    }
}

/// The sink's own typed error when it caused `e` (a full disk stays a 507), else the reader's.
fn typed_err(sink: &mut ChunkSink, e: SafetensorsError) -> Error {
    match (&e, sink.take_failure()) {
        (SafetensorsError::Sink(_), Some(typed)) => typed,
        _ => reader_err(e),
    }
}

impl CheckpointIngest {
    pub fn new(svc: Arc<Service>, schema: Option<Arc<Schema>>) -> CheckpointIngest {
        let sink = ChunkSink::new(svc, schema);
        CheckpointIngest::into_sink(sink)
    }

    /// The next checkpoint of an upload of several (an archive), into the same `sink`: its
    /// chunks, pins and leases gather there until the one commit.
    pub(super) fn into_sink(sink: ChunkSink) -> CheckpointIngest {
        let limits = crate::safetensors::Limits {
            max_header_bytes: sink.svc().limits.max_header_bytes,
            max_tensors: sink.svc().limits.max_tensors,
        };
        CheckpointIngest {
            reader: StreamReader::new(limits),
            sink,
        }
    }

    pub fn feed(&mut self, data: &[u8]) -> Result<()> {
        self.reader
            .feed(data, &mut self.sink)
            .map_err(|e| typed_err(&mut self.sink, e))
    }

    /// Ends the stream; returns the manifest of what was received.
    pub fn finish(mut self) -> Result<(Manifest, ChunkSink)> {
        if let Err(e) = self.reader.finish(&mut self.sink) {
            return Err(typed_err(&mut self.sink, e));
        }
        let manifest = self.sink.take_manifest()?;
        Ok((manifest, self.sink))
    }
}
