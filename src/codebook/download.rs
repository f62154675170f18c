//! Downloads of stored checkpoints (an entry's, the base): the 8-byte header length, the raw
//! header chunk and the tensor chunks in order, each checked as it is read
//! (`store::RecentlyVerified`), so a download
//! gives back the uploaded file byte for byte. Merged checkpoints are in `merge`.
//!
//! A chunk's read is the work of a download: its hash, and for a compressed chunk its decoding
//! (`store::Framed`). Chunks are read on one thread per core (at most [`READERS`]), each
//! taking every n-th chunk and at most [`READ_AHEAD`] ahead of the one sent, and sent in order;
//! so a download decodes on every core, and holds at most `READERS x (READ_AHEAD + 1)` chunks
//! whatever the checkpoint's size.

use std::sync::Arc;

use bytes::Bytes;

use super::chunks::Pins;
use serde::Serialize;

use super::records::{Manifest, StoredTensor};
use super::snapshot::Snapshot;
use super::{Error, Result, Service};
use crate::safetensors::build_header;
use crate::store::ChunkId;

/// Bytes of a download read and checked before its answer starts (see
/// [`CheckpointStream::prefetch`]).
const PREFETCH_BYTES: usize = 8 << 20;

/// Chunks a download asks the store for ahead of the one it sends: with chunks in an object
/// store, a download then waits on several requests at once instead of one after the other.
const PREFETCH_AHEAD: usize = 4;

/// Threads that read (hash, decode) a download's chunks at most: one per core up to this.
const READERS: usize = 4;

/// Chunks each reader may have read ahead of the one being sent.
const READ_AHEAD: usize = 1;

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
    /// `parts` with the exact length of what they send, pinned by `pins`.
    fn new(svc: &Arc<Service>, parts: Vec<Part>, content_length: u64, pins: Pins) -> Self {
        CheckpointStream {
            content_length,
            parts,
            svc: svc.clone(),
            _pins: pins,
        }
    }

    /// A stored checkpoint as one safetensors file: the file it was uploaded as, or for a
    /// sharded one every shard's tensors after one header written for them (the first
    /// shard's `__metadata__` kept, as a merge keeps it).
    pub(crate) fn of(svc: &Arc<Service>, manifest: &Manifest, pins: Pins) -> Result<Self> {
        let mut parts = Vec::with_capacity(2 + manifest.tensors.len());
        let mut length = data_bytes(&manifest.tensors);
        if manifest.single_file() {
            length += 8 + manifest.header_bytes;
            parts.push(Part::Inline(Bytes::copy_from_slice(
                &manifest.header_bytes.to_le_bytes(),
            )));
            parts.push(Part::Chunk(manifest.header));
        } else {
            let meta = svc.carried_metadata(Some(manifest))?;
            let layout: Vec<_> = manifest.tensors.iter().map(|t| t.info.layout()).collect();
            let (prefix, _) =
                build_header(&layout, Some(&meta)).map_err(|e| Error::Internal(e.to_string()))?;
            length += prefix.len() as u64;
            parts.push(Part::Inline(Bytes::from(prefix)));
        }
        parts.extend(chunks_of(&manifest.tensors));
        Ok(CheckpointStream::new(svc, parts, length, pins))
    }

    /// One file of a stored checkpoint (`GET .../files/{file}`), byte for byte as uploaded.
    pub(crate) fn file(
        svc: &Arc<Service>,
        manifest: &Manifest,
        file: &str,
        pins: Pins,
    ) -> Result<Self> {
        let side = manifest.files.iter().flat_map(|f| f.side.iter());
        if let Some(f) = side.into_iter().find(|f| f.name == file) {
            let parts = f.chunks.iter().map(|c| Part::Chunk(*c)).collect();
            return Ok(CheckpointStream::new(svc, parts, f.bytes, pins));
        }
        let shards = manifest.shards();
        let Some((_, header, header_bytes, tensors)) = shards.iter().find(|s| s.0 == file) else {
            return Err(Error::FileNotFound(format!(
                "the checkpoint has no file `{file}`; GET its `files` to list them"
            )));
        };
        let mut parts = vec![
            Part::Inline(Bytes::copy_from_slice(&header_bytes.to_le_bytes())),
            Part::Chunk(*header),
        ];
        parts.extend(chunks_of(tensors));
        let length = 8 + header_bytes + data_bytes(tensors);
        Ok(CheckpointStream::new(svc, parts, length, pins))
    }

    /// Reads (and hash-checks) the chunks of the first `max_bytes` now, so that a corrupted or
    /// missing chunk there is an error answer (500 `data_corrupted`) instead of a 200 cut off
    /// after its headers. Small checkpoints are thus checked whole before the answer starts.
    pub fn prefetch(&mut self, max_bytes: usize) -> Result<()> {
        for i in 0..PREFETCH_AHEAD {
            self.read_ahead(i);
        }
        // The chunks of the first `max_bytes`, by their recorded lengths, read in parallel.
        let mut first = 0;
        let mut bytes = 0u64;
        for p in &self.parts {
            if bytes >= max_bytes as u64 {
                break;
            }
            if let Part::Chunk(id) = p {
                bytes += self.svc.chunks().len(id).unwrap_or(0).max(1);
            }
            first += 1;
        }
        let mut read = Vec::with_capacity(first);
        self.read_in_order(0..first, &mut |b| {
            read.push(b);
            true
        })?;
        for (p, b) in self.parts.iter_mut().zip(read) {
            *p = Part::Inline(b);
        }
        Ok(())
    }

    /// Sends the file piece by piece; stops early (Ok) when `emit` says the client is gone.
    pub fn run(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        self.read_in_order(0..self.parts.len(), emit)
    }

    /// The parts in `range` read and given to `emit` in order, the chunks read on up to
    /// [`READERS`] threads; stops early (Ok) when `emit` returns false, and at the first error.
    fn read_in_order(
        &self,
        range: std::ops::Range<usize>,
        emit: &mut dyn FnMut(Bytes) -> bool,
    ) -> Result<()> {
        let first = range.start;
        let parts = &self.parts[range];
        let chunks = parts.iter().filter(|p| matches!(p, Part::Chunk(_))).count();
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(READERS)
            .min(chunks);
        let read = |i: usize| -> Result<Bytes> {
            self.read_ahead(first + i + PREFETCH_AHEAD);
            Ok(match &parts[i] {
                Part::Inline(b) => b.clone(),
                Part::Chunk(id) => self.svc.verified_chunk(id)?,
            })
        };
        if threads < 2 {
            for i in 0..parts.len() {
                if !emit(read(i)?) {
                    break;
                }
            }
            return Ok(());
        }
        std::thread::scope(|scope| {
            let mut outputs = Vec::with_capacity(threads);
            for w in 0..threads {
                let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Bytes>>(READ_AHEAD);
                outputs.push(rx);
                let read = &read;
                scope.spawn(move || {
                    for i in (w..parts.len()).step_by(threads) {
                        let b = read(i);
                        let failed = b.is_err();
                        if tx.send(b).is_err() || failed {
                            return;
                        }
                    }
                });
            }
            for i in 0..parts.len() {
                let b = outputs[i % threads]
                    .recv()
                    .map_err(|_| Error::Internal("a download's reader stopped".into()))??;
                if !emit(b) {
                    break;
                }
            }
            // Dropping the receivers stops the readers at their next chunk.
            Ok(())
        })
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

fn data_bytes(tensors: &[StoredTensor]) -> u64 {
    tensors.iter().map(|t| t.info.nbytes()).sum()
}

fn chunks_of(tensors: &[StoredTensor]) -> impl Iterator<Item = Part> + '_ {
    tensors
        .iter()
        .flat_map(|t| t.chunks.iter().map(|c| Part::Chunk(*c)))
}

/// A file of a stored checkpoint, as `GET .../files` lists it.
#[derive(Clone, Debug, Serialize)]
pub struct FileView {
    pub name: String,
    pub bytes: u64,
    /// `safetensors` (a shard, or the one file) or `file` (the index, a config, ...).
    pub kind: &'static str,
}

/// The files of a stored checkpoint: its shards, then the side files, in upload order; one
/// `model.safetensors` for a checkpoint uploaded as one unnamed file.
pub fn file_list(manifest: &Manifest) -> Vec<FileView> {
    let shards = manifest
        .shards()
        .into_iter()
        .map(|(name, _, hb, t)| FileView {
            name: name.to_string(),
            bytes: 8 + hb + data_bytes(t),
            kind: "safetensors",
        });
    let side = manifest.files.iter().flat_map(|f| &f.side);
    let side = side.map(|f| FileView {
        name: f.name.clone(),
        bytes: f.bytes,
        kind: "file",
    });
    shards.chain(side).collect()
}

/// Which stored checkpoint of a codebook: an entry's or the base.
#[derive(Clone, Copy)]
pub enum Stored {
    Entry(u64),
    Base,
}

impl Stored {
    fn manifest(self, name: &str, s: &Snapshot) -> Result<ChunkId> {
        match self {
            Stored::Entry(seq) => Ok(s.entry(seq)?.manifest),
            Stored::Base => s
                .record
                .base
                .ok_or_else(|| Error::BaseNotFound(name.to_string())),
        }
    }
}

impl Service {
    pub fn checkpoint(self: &Arc<Self>, name: &str, seq: u64) -> Result<CheckpointStream> {
        let (manifest, pins) = self.pinned_stored(name, Stored::Entry(seq))?;
        self.prefetched(CheckpointStream::of(self, &manifest, pins)?)
    }

    pub fn base(self: &Arc<Self>, name: &str) -> Result<CheckpointStream> {
        let (manifest, pins) = self.pinned_stored(name, Stored::Base)?;
        self.prefetched(CheckpointStream::of(self, &manifest, pins)?)
    }

    /// The files of a stored checkpoint (`GET .../files`).
    pub fn files(self: &Arc<Self>, name: &str, which: Stored) -> Result<Vec<FileView>> {
        let (manifest, _pins) = self.pinned_stored(name, which)?;
        Ok(file_list(&manifest))
    }

    /// One file of a stored checkpoint (`GET .../files/{file}`).
    pub fn file(
        self: &Arc<Self>,
        name: &str,
        which: Stored,
        file: &str,
    ) -> Result<CheckpointStream> {
        let (manifest, pins) = self.pinned_stored(name, which)?;
        self.prefetched(CheckpointStream::file(self, &manifest, file, pins)?)
    }

    fn prefetched(&self, mut stream: CheckpointStream) -> Result<CheckpointStream> {
        stream.prefetch(PREFETCH_BYTES)?;
        Ok(stream)
    }

    /// The manifest of the stored checkpoint `which` in the newest snapshot, pinned with every
    /// chunk it names.
    fn pinned_stored(self: &Arc<Self>, name: &str, which: Stored) -> Result<(Manifest, Pins)> {
        self.read_pinned(name, false, |cb, s| {
            let id = which.manifest(name, s)?;
            let held = || {
                let newest = cb.read();
                !newest.uncertain && which.manifest(name, &newest).ok() == Some(id)
            };
            self.pinned_manifest(id, held)
        })
    }
}
