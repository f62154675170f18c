//! [`Framed`]: the chunk store every server uses, over the file or object engine, which decodes
//! the frames of `store::codec` wherever chunks are read. Above it a chunk is its decoded bytes
//! whatever its stored form: `load` gives them, `len` counts them and readers hash them against
//! the chunk's name, so deduplication and integrity checks are those of raw chunks.
//!
//! Decoding a delta needs its reference decoded first; the last decoded chunks are kept in a
//! small bounded memory cache, so that a merge of the newest entries of one adaptation run,
//! each a delta of the one before, decodes each link of the chain once. A reference stored raw
//! is read in place (mapped), not copied. Decoded buffers that nothing uses any more, and
//! zstd's contexts and buffers, are kept for the next decodes (a few of each): a fresh 4 MiB
//! buffer faults in and zeroes every page, which costs about as much as the decoding.
//! Decoding runs on the reader's thread: downloads and merges read their chunks on a thread
//! per core, so they decode in parallel.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::codec::{self, Codec, FrameInfo};
use super::{ChunkBytes, ChunkId, ChunkStore, Staged, StoreError};

/// Bytes of decoded chunks kept in memory: the chain of one chunk position across the newest
/// entries (up to `MAX_DEPTH` references and a K of a few, 4 MiB each) for each of two merge
/// workers, with room for a download at once.
const DECODED_CACHE_BYTES: usize = 96 << 20;

/// Decoded buffers kept for reuse once nothing holds them (at most 4 MiB each, as chunks).
const KEEP_BUFFERS: usize = 6;

/// The largest buffer kept for reuse (chunks are at most 4 MiB).
const MAX_POOLED: usize = 8 << 20;

/// zstd contexts and their output buffers kept for reuse: about one per core decoding at once.
const KEEP_SCRATCH: usize = 4;

pub struct Framed {
    inner: Arc<dyn ChunkStore>,
    decoded: Mutex<Decoded>,
    pool: Arc<Pool>,
}

/// What decoding reuses: buffers of decoded chunks nothing holds any more, and scratch.
#[derive(Default)]
struct Pool {
    free: Mutex<Vec<Vec<u8>>>,
    scratch: Mutex<Vec<codec::Scratch>>,
}

impl Pool {
    fn take(&self) -> Vec<u8> {
        self.free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop()
            .unwrap_or_default()
    }

    fn scratch(&self) -> codec::Scratch {
        let mut s = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
        s.pop().unwrap_or_default()
    }

    fn give_scratch(&self, scratch: codec::Scratch) {
        let mut s = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
        if s.len() < KEEP_SCRATCH {
            s.push(scratch);
        }
    }
}

/// A decoded chunk; its buffer goes back to the pool when the last holder drops it.
struct Buf {
    bytes: Vec<u8>,
    pool: Arc<Pool>,
}

impl Drop for Buf {
    fn drop(&mut self) {
        let mut free = self.pool.free.lock().unwrap_or_else(|p| p.into_inner());
        if free.len() < KEEP_BUFFERS && self.bytes.capacity() <= MAX_POOLED {
            free.push(std::mem::take(&mut self.bytes));
        }
    }
}

/// A chunk's decoded bytes: a decoded frame's, or a raw chunk's as the engine reads it.
enum Plain {
    Decoded(Arc<Buf>),
    Raw(ChunkBytes),
}

impl AsRef<[u8]> for Plain {
    fn as_ref(&self) -> &[u8] {
        match self {
            Plain::Decoded(b) => &b.bytes,
            Plain::Raw(b) => b.as_ref().as_ref(),
        }
    }
}

/// Decoded chunks, least recently used dropped first. Each counts at its buffer's capacity, not
/// its length: a small chunk may be decoded into a reused buffer of a large one, and the bound
/// is on the memory held.
#[derive(Default)]
struct Decoded {
    map: HashMap<ChunkId, (Arc<Buf>, u64)>,
    clock: u64,
    bytes: usize,
}

impl Decoded {
    fn get(&mut self, id: &ChunkId) -> Option<Arc<Buf>> {
        self.clock += 1;
        let clock = self.clock;
        self.map.get_mut(id).map(|(b, used)| {
            *used = clock;
            b.clone()
        })
    }

    fn insert(&mut self, id: ChunkId, bytes: Arc<Buf>) {
        let len = bytes.bytes.capacity();
        if len > DECODED_CACHE_BYTES / 4 {
            return;
        }
        while self.bytes + len > DECODED_CACHE_BYTES {
            let oldest = self.map.iter().min_by_key(|(_, (_, used))| *used);
            let Some((&old, _)) = oldest else { break };
            self.remove(&old);
        }
        self.clock += 1;
        self.bytes += len;
        if let Some((b, _)) = self.map.insert(id, (bytes, self.clock)) {
            self.bytes -= b.bytes.capacity();
        }
    }

    fn remove(&mut self, id: &ChunkId) {
        if let Some((b, _)) = self.map.remove(id) {
            self.bytes -= b.bytes.capacity();
        }
    }
}

/// Whether a stored chunk is a frame: it starts with the magic and has a frame's header. A
/// chunk of storage format 1 that starts with the magic (only integer, boolean or 8-bit float
/// data can) is raw, and reads as raw unless its next bytes also make a frame header.
fn is_stored_frame(stored: &[u8]) -> bool {
    codec::is_frame(stored) && codec::parse(stored).is_ok()
}

impl Framed {
    pub fn new(inner: Arc<dyn ChunkStore>) -> Framed {
        Framed {
            inner,
            decoded: Mutex::default(),
            pool: Arc::default(),
        }
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, Decoded> {
        self.decoded.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The frame header of `id`, or None when it is stored raw.
    fn frame_info(&self, id: &ChunkId) -> Result<Option<FrameInfo>, StoreError> {
        let len = self.inner.len(id)?;
        if len < codec::MAGIC.len() as u64 {
            return Ok(None);
        }
        let head = self.inner.read_ranges(id, &[(0, codec::MAGIC.len())])?;
        if !codec::is_frame(&head) {
            return Ok(None);
        }
        let n = (codec::HEADER_MAX as u64).min(len) as usize;
        let head = self.inner.read_ranges(id, &[(0, n)])?;
        Ok(codec::parse(&head).ok())
    }

    /// The decoded bytes of frame `stored` of chunk `id`; `depth` guards against a damaged
    /// frame whose references loop.
    fn decode(&self, id: &ChunkId, stored: &[u8], depth: usize) -> Result<Arc<Buf>, StoreError> {
        if let Some(hit) = self.cache().get(id) {
            return Ok(hit);
        }
        let corrupt = |_| StoreError::CorruptChunk(*id);
        let info = codec::parse(stored).map_err(corrupt)?;
        let reference = match info.deps.first() {
            Some(r) if depth < codec::MAX_DEPTH => Some(self.plain(r, depth + 1)?),
            Some(_) => return Err(StoreError::CorruptChunk(*id)),
            None => None,
        };
        let mut out = self.pool.take();
        let mut scratch = self.pool.scratch();
        let reference = reference.as_ref().map(|r| r.as_ref());
        let decoded = codec::decode_into(stored, reference, &mut scratch, &mut out);
        self.pool.give_scratch(scratch);
        let bytes = Arc::new(Buf {
            bytes: out,
            pool: self.pool.clone(),
        });
        decoded.map_err(corrupt)?;
        if info.codec != Codec::Stored {
            self.cache().insert(*id, bytes.clone());
        }
        Ok(bytes)
    }

    /// Chunk `id`'s decoded bytes.
    fn plain(&self, id: &ChunkId, depth: usize) -> Result<Plain, StoreError> {
        if let Some(hit) = self.cache().get(id) {
            return Ok(Plain::Decoded(hit));
        }
        let stored = self.inner.load(id)?;
        if is_stored_frame(stored.as_ref().as_ref()) {
            Ok(Plain::Decoded(self.decode(
                id,
                stored.as_ref().as_ref(),
                depth,
            )?))
        } else {
            Ok(Plain::Raw(stored))
        }
    }
}

impl ChunkStore for Framed {
    /// Stores `data` as it is, unless it starts like a frame (then in a codec-0 frame).
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        if codec::is_frame(data) {
            return self.inner.stage(id, &codec::stored(data));
        }
        self.inner.stage(id, data)
    }

    fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        self.cache().remove(id);
        if codec::is_frame(data) {
            return self.inner.stage_over(id, &codec::stored(data));
        }
        self.inner.stage_over(id, data)
    }

    /// `frame` must be shorter than the bytes it decodes to (the object engine tells a raw
    /// chunk found stored by its length).
    fn stage_frame(&self, id: &ChunkId, frame: &[u8]) -> Result<Staged, StoreError> {
        debug_assert!(codec::parse(frame).is_ok_and(|i| (frame.len() as u64) < i.decoded_len));
        self.inner.stage(id, frame)
    }

    fn publish(&self, staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError> {
        self.inner.publish(staged)
    }

    fn keeps_first(&self) -> Result<bool, StoreError> {
        self.inner.keeps_first()
    }

    fn refresh(&self, id: &ChunkId) {
        self.cache().remove(id);
        self.inner.refresh(id)
    }

    fn discard(&self, staged: Vec<Staged>) {
        self.inner.discard(staged)
    }

    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError> {
        let bytes = self.load(id)?.as_ref().as_ref().to_vec();
        if ChunkId::of(&bytes) != *id {
            return Err(StoreError::CorruptChunk(*id));
        }
        Ok(bytes)
    }

    fn load(&self, id: &ChunkId) -> Result<ChunkBytes, StoreError> {
        if let Some(hit) = self.cache().get(id) {
            return Ok(Box::new(Plain::Decoded(hit)));
        }
        let stored = self.inner.load(id)?;
        if !is_stored_frame(stored.as_ref().as_ref()) {
            return Ok(stored);
        }
        match self.decode(id, stored.as_ref().as_ref(), 0) {
            Ok(bytes) => Ok(Box::new(Plain::Decoded(bytes))),
            // A local copy (an object store's cache) may be a frame that another server has
            // since replaced with the raw bytes, its references being gone: read the store's.
            Err(StoreError::MissingChunk(m)) if m != *id => {
                self.inner.refresh(id);
                let stored = self.inner.load(id)?;
                if !is_stored_frame(stored.as_ref().as_ref()) {
                    return Ok(stored);
                }
                let bytes = self.decode(id, stored.as_ref().as_ref(), 0)?;
                Ok(Box::new(Plain::Decoded(bytes)))
            }
            Err(e) => Err(e),
        }
    }

    fn prefetch(&self, id: &ChunkId) {
        self.inner.prefetch(id)
    }

    fn read_ranges(&self, id: &ChunkId, ranges: &[(u64, usize)]) -> Result<Vec<u8>, StoreError> {
        if self.frame_info(id)?.is_none() {
            return self.inner.read_ranges(id, ranges);
        }
        super::slice_ranges(id, self.plain(id, 0)?.as_ref(), ranges)
    }

    fn len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        match self.frame_info(id)? {
            Some(info) => Ok(info.decoded_len),
            None => self.inner.len(id),
        }
    }

    fn stored_len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        self.inner.len(id)
    }

    fn deps(&self, id: &ChunkId) -> Result<Vec<ChunkId>, StoreError> {
        Ok(self.frame_info(id)?.map(|i| i.deps).unwrap_or_default())
    }

    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError> {
        self.inner.contains(id)
    }

    fn remove(&self, id: &ChunkId) -> Result<(), StoreError> {
        self.cache().remove(id);
        self.inner.remove(id)
    }

    fn list(&self) -> Result<Vec<ChunkId>, StoreError> {
        self.inner.list()
    }

    fn available_bytes(&self) -> Result<Option<u64>, StoreError> {
        self.inner.available_bytes()
    }

    fn clean_temporaries(&self) -> Result<usize, StoreError> {
        self.inner.clean_temporaries()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::FsChunkStore;

    fn store() -> (tempfile::TempDir, Framed) {
        let dir = tempfile::tempdir().unwrap();
        let fs = FsChunkStore::open(dir.path()).unwrap();
        (dir, Framed::new(Arc::new(fs)))
    }

    fn put(s: &Framed, id: &ChunkId, stored: &[u8], frame: bool) {
        let staged = if frame {
            s.stage_frame(id, stored)
        } else {
            s.stage(id, stored)
        };
        s.publish(vec![staged.unwrap()]).unwrap();
    }

    /// A chain of deltas at the depth limit reads back as the bytes each chunk was named by,
    /// with the decoded length, ranges and references of each; a raw chunk that happens to
    /// start with the magic reads back as itself.
    #[test]
    fn chains_read_back_decoded() {
        let (_dir, s) = store();
        let mut prev: Option<(ChunkId, Vec<u8>, Vec<ChunkId>)> = None;
        let mut all = Vec::new();
        for step in 0..=codec::MAX_DEPTH as u32 {
            let data: Vec<u8> = (0..10_000u32)
                .flat_map(|i| ((i as f32) * (1.0 + step as f32 * 1e-6)).to_le_bytes())
                .collect();
            let id = ChunkId::of(&data);
            let frame = match &prev {
                Some((pid, pbytes, pdeps)) => codec::encode(
                    &data,
                    4,
                    Some(&codec::Reference {
                        id: *pid,
                        bytes: pbytes,
                        deps: pdeps,
                    }),
                ),
                None => codec::encode(&data, 4, None),
            };
            put(&s, &id, &frame, true);
            let deps = s.deps(&id).unwrap();
            assert_eq!(deps.len(), step as usize);
            assert_eq!(s.len(&id).unwrap(), data.len() as u64);
            assert!(s.stored_len(&id).unwrap() < data.len() as u64);
            all.push((id, data.clone()));
            prev = Some((id, data, deps));
        }
        for (id, data) in &all {
            s.cache().map.clear();
            assert_eq!(&s.get(id).unwrap(), data);
            assert_eq!(s.read_ranges(id, &[(4, 8)]).unwrap(), data[4..12].to_vec());
        }
        let mut odd = codec::MAGIC.to_vec();
        odd.extend_from_slice(b"integer data");
        let id = ChunkId::of(&odd);
        put(&s, &id, &odd, false);
        assert_eq!(s.get(&id).unwrap(), odd);
        assert_eq!(s.len(&id).unwrap(), odd.len() as u64);
        assert!(s.deps(&id).unwrap().is_empty());
    }

    /// A delta whose reference is gone reads as missing, not as other bytes.
    #[test]
    fn a_missing_reference_is_an_error() {
        let (_dir, s) = store();
        let r = vec![1u8; 4096];
        let rid = ChunkId::of(&r);
        put(&s, &rid, &r, false);
        let data = vec![2u8; 4096];
        let id = ChunkId::of(&data);
        let reference = codec::Reference {
            id: rid,
            bytes: &r,
            deps: &[],
        };
        put(&s, &id, &codec::encode(&data, 4, Some(&reference)), true);
        assert_eq!(s.get(&id).unwrap(), data);
        s.remove(&rid).unwrap();
        s.cache().map.clear();
        assert!(matches!(s.get(&id), Err(StoreError::MissingChunk(m)) if m == rid));
    }
}
