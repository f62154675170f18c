//! Downloads of stored checkpoints (an entry's, the base): the 8-byte header length, the raw
//! header chunk and the tensor chunks in order, each hash-checked as it is read, so a download
//! gives back the uploaded file byte for byte. Merged checkpoints are in `merge`.

use std::sync::Arc;

use bytes::Bytes;

use super::chunks::Pins;
use super::records::Manifest;
use super::snapshot::Snapshot;
use super::{Error, Result, Service};
use crate::store::ChunkId;

/// Bytes of a download read and checked before its answer starts (see
/// [`CheckpointStream::prefetch`]).
const PREFETCH_BYTES: usize = 8 << 20;

/// Chunks a download asks the store for ahead of the one it sends: with chunks in an object
/// store, a download then waits on several requests at once instead of one after the other.
const READ_AHEAD: usize = 4;

/// Bytes to send in order: literal bytes or a stored chunk.
enum Part {
    Inline(Bytes),
    Chunk(ChunkId),
}

/// A stored checkpoint ready to stream (entries' and the base's downloads).
pub struct CheckpointStream {
    pub content_length: u64,
    parts: Vec<Part>,
    svc: Arc<Service>,
    _pins: Pins,
}

impl CheckpointStream {
    pub(crate) fn of(svc: &Arc<Service>, manifest: &Manifest, pins: Pins) -> CheckpointStream {
        let mut parts = vec![
            Part::Inline(Bytes::copy_from_slice(&manifest.header_bytes.to_le_bytes())),
            Part::Chunk(manifest.header),
        ];
        for t in &manifest.tensors {
            for c in &t.chunks {
                parts.push(Part::Chunk(*c));
            }
        }
        CheckpointStream {
            content_length: manifest.logical_bytes(),
            parts,
            svc: svc.clone(),
            _pins: pins,
        }
    }

    /// Reads (and hash-checks) the chunks of the first `max_bytes` now, so that a corrupted or
    /// missing chunk there is an error answer (500 `data_corrupted`) instead of a 200 cut off
    /// after its headers. Small checkpoints are thus checked whole before the answer starts.
    pub fn prefetch(&mut self, max_bytes: usize) -> Result<()> {
        for i in 0..READ_AHEAD {
            self.read_ahead(i);
        }
        let mut read = 0usize;
        for p in self.parts.iter_mut() {
            if read >= max_bytes {
                break;
            }
            if let Part::Chunk(id) = p {
                let b = self.svc.verified_chunk(id)?;
                read += b.len();
                *p = Part::Inline(b);
            }
        }
        Ok(())
    }

    /// Sends the file piece by piece; stops early (Ok) when `emit` says the client is gone.
    pub fn run(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        for (i, p) in self.parts.iter().enumerate() {
            self.read_ahead(i + READ_AHEAD);
            let b = match p {
                Part::Inline(b) => b.clone(),
                Part::Chunk(id) => self.svc.verified_chunk(id)?,
            };
            if !emit(b) {
                return Ok(());
            }
        }
        Ok(())
    }
}

impl CheckpointStream {
    /// Asks the chunk store to start reading part `i` if it is a chunk (an object store
    /// fetches it into its cache meanwhile; the file engine asks the kernel to read ahead).
    fn read_ahead(&self, i: usize) {
        if let Some(Part::Chunk(id)) = self.parts.get(i) {
            self.svc.chunks().prefetch(id);
        }
    }
}

impl Service {
    pub fn checkpoint(self: &Arc<Self>, name: &str, seq: u64) -> Result<CheckpointStream> {
        self.stream_stored(name, |s| Ok(s.entry(seq)?.manifest))
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        self.stream_stored(name, |s| {
            s.record
                .base
                .ok_or_else(|| Error::BaseNotFound(name.to_string()))
        })
    }

    /// The stored checkpoint whose manifest `which` names in the newest snapshot, pinned, its
    /// first bytes read and checked.
    fn stream_stored(
        self: &Arc<Self>,
        name: &str,
        which: impl Fn(&Snapshot) -> Result<ChunkId>,
    ) -> Result<CheckpointStream> {
        let (manifest, pins) = self.read_pinned(name, false, |cb, s| {
            let id = which(s)?;
            let held = || {
                let newest = cb.read();
                !newest.uncertain && which(&newest).ok() == Some(id)
            };
            self.pinned_manifest(id, held)
        })?;
        let mut stream = CheckpointStream::of(self, &manifest, pins);
        stream.prefetch(PREFETCH_BYTES)?;
        Ok(stream)
    }
}
