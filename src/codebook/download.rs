//! Downloads of stored checkpoints (an entry's, the base): the 8-byte header length, the raw
//! header chunk and the tensor chunks in order, each hash-checked as it is read, so a download
//! gives back the uploaded file byte for byte. Merged checkpoints are in `merge`.

use std::sync::{Arc, MutexGuard};

use bytes::Bytes;

use super::chunks::{load_json_chunk, Pins};
use super::records::Manifest;
use super::state::State;
use super::{Error, Result, Service};
use crate::store::ChunkId;

/// Bytes of a download read and checked before its answer starts (see
/// [`CheckpointStream::prefetch`]).
const PREFETCH_BYTES: usize = 8 << 20;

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
    fn of(svc: &Arc<Service>, manifest: &Manifest) -> CheckpointStream {
        let mut pins = svc.pins();
        let mut parts = vec![
            Part::Inline(Bytes::copy_from_slice(&manifest.header_bytes.to_le_bytes())),
            Part::Chunk(manifest.header),
        ];
        let mut ids = vec![manifest.header];
        for t in &manifest.tensors {
            for c in &t.chunks {
                parts.push(Part::Chunk(*c));
                ids.push(*c);
            }
        }
        pins.extend(&ids);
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
        for p in &self.parts {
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

impl Service {
    pub fn checkpoint(self: &Arc<Self>, name: &str, seq: u64) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let id = state.entry(name, seq)?.manifest;
        self.stream_manifest(state, id)
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let id = state
            .record
            .base
            .ok_or_else(|| Error::BaseNotFound(name.to_string()))?;
        self.stream_manifest(state, id)
    }

    /// The stored checkpoint of manifest `id`, pinned while `state` (the codebook's lock) is
    /// still held, its first bytes read and checked once the lock is released.
    fn stream_manifest(
        self: &Arc<Self>,
        state: MutexGuard<'_, State>,
        id: ChunkId,
    ) -> Result<CheckpointStream> {
        let manifest: Manifest = load_json_chunk(self.chunks(), &id, "manifest")?;
        let mut stream = CheckpointStream::of(self, &manifest);
        drop(state);
        stream.prefetch(PREFETCH_BYTES)?;
        Ok(stream)
    }
}
