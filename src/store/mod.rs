//! Storage: the only module that knows how bytes reach the disk.
//!
//! Two engines sit behind two small traits so that either can be replaced without touching the
//! rest of the server:
//! - [`Index`]: an ordered key-value map with atomic, durable multi-key commits (sled).
//! - [`ChunkStore`]: immutable content-addressed blobs named by their BLAKE3 hash: files in the
//!   data directory ([`FsChunkStore`], the default), or objects in an S3 bucket
//!   ([`ObjectChunkStore`], `--chunks s3://BUCKET/PREFIX`) with a bounded local cache.
//!
//! This module never imports `http` or `codebook`; it knows nothing of codebooks or tensors.
//! Key layout and record types are the domain's business; see `codebook::records`.

pub mod cache;
mod chunk_cache;
mod chunks;
pub mod codec;
pub mod crc;
mod framed;
pub mod migrate;
mod object;
pub mod runtime;
mod sled_index;
mod verify;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use chunks::FsChunkStore;
pub use framed::Framed;
pub use object::{Bucket, ObjectChunkStore};
pub use sled_index::SledIndex;
pub use verify::{Check, ChunkReader, Due, RecentlyVerified};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("the disk is full: {0}")]
    Full(String),
    #[error("chunk {0} is missing from the chunk store")]
    MissingChunk(ChunkId),
    #[error("chunk {0} is corrupted: its content does not match its hash")]
    CorruptChunk(ChunkId),
    #[error("the data directory has storage format version {found}, this build reads {supported}: {hint}")]
    Version {
        found: u32,
        supported: u32,
        hint: String,
    },
    #[error("the stored chunks are at {found}, not {given}: {hint}")]
    Location {
        found: String,
        given: String,
        hint: String,
    },
    #[error("this data directory's metadata was moved to {0}: start with --metadata {0}")]
    Moved(String),
    #[error("the chunks at {0} belong to other metadata: this metadata is new and references none of them, so its sweep at start would delete them all. Start with the metadata that owns them, or give an empty prefix")]
    Foreign(String),
    /// The chunk store could not be reached (an object store's server down or refusing).
    #[error("the chunk store is unavailable: {0}")]
    Unavailable(String),
    #[error("storage i/o error: {0}")]
    Io(String),
    #[error("index error: {0}")]
    Index(String),
}

impl StoreError {
    pub(crate) fn from_io(context: &str, err: std::io::Error) -> StoreError {
        // ENOSPC and EDQUOT: both mean "no room", and the client can act on that (507).
        if matches!(err.raw_os_error(), Some(28) | Some(122))
            || err.kind() == std::io::ErrorKind::StorageFull
        {
            StoreError::Full(format!("{context}: {err}"))
        } else {
            StoreError::Io(format!("{context}: {err}"))
        }
    }
}

/// A chunk's name: the BLAKE3 hash of its content.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ChunkId(pub [u8; 32]);

impl ChunkId {
    pub fn of(data: &[u8]) -> ChunkId {
        ChunkId(*blake3::hash(data).as_bytes())
    }

    pub fn to_hex(&self) -> String {
        blake3::Hash::from(self.0).to_hex().to_string()
    }

    pub fn from_hex(s: &str) -> Option<ChunkId> {
        blake3::Hash::from_hex(s)
            .ok()
            .map(|h| ChunkId(*h.as_bytes()))
    }
}

impl fmt::Display for ChunkId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_hex())
    }
}

impl fmt::Debug for ChunkId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ChunkId({})", &self.to_hex()[..12])
    }
}

impl serde::Serialize for ChunkId {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_hex())
    }
}

impl<'de> serde::Deserialize<'de> for ChunkId {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        ChunkId::from_hex(&s).ok_or_else(|| serde::de::Error::custom("invalid chunk id"))
    }
}

/// A chunk written by [`ChunkStore::stage`], not yet durable or visible (on an engine whose
/// write publishes, an object store's, already both). `tmp` is the engine's handle on the
/// pending write; None when nothing is left for `publish` to do.
#[derive(Debug)]
pub struct Staged {
    pub id: ChunkId,
    pub tmp: Option<std::path::PathBuf>,
    pub how: Staging,
}

/// What a [`Staged`] write does to the chunk's stored form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Staging {
    /// The store had the chunk already: nothing was written, and the stored form may be
    /// another writer's (another frame, or raw), so what it needs is its [`ChunkStore::deps`].
    Found,
    /// A first stored form: published only if the store does not have the chunk by then
    /// (else `publish` names it, and the form found stays).
    New,
    /// Replaces the stored form ([`ChunkStore::stage_over`]).
    Over,
}

/// A key and its value.
pub type Pair = (Vec<u8>, Vec<u8>);

/// One write of an [`Index`] commit.
#[derive(Debug, Clone)]
pub enum Op {
    Put(Vec<u8>, Vec<u8>),
    Delete(Vec<u8>),
}

/// An ordered key-value index. A commit is atomic (all ops or none, also across a crash) and
/// durable on return: this is where "an acknowledged write survives kill -9" is kept.
pub trait Index: Send + Sync + 'static {
    fn get(&self, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError>;
    /// Every pair whose key starts with `prefix`, in key order.
    fn scan_prefix(&self, prefix: &[u8]) -> Result<Vec<Pair>, StoreError>;
    fn commit(&self, ops: Vec<Op>) -> Result<(), StoreError>;
}

/// [`ChunkStore::stage`] can write data that starts at an address and has a length that are
/// multiples of this without copying it (direct I/O); other data is written too, with a copy.
pub const WRITE_ALIGN: usize = 4096;

/// Immutable blobs named by their hash, written in batches (`stage`, then `publish` makes them
/// durable and visible); `get` verifies the hash so a corrupted chunk is reported, never served.
///
/// A chunk's stored form may be a frame that needs other chunks to be read (a delta,
/// [`codec`]). Writers of one chunk at once may stage different forms; on a store that
/// [`keeps_first`], the first published stays, so each writer can learn the form that is
/// stored (`Staging::Found`, or named by `publish`) and hold what that one needs. Only
/// `stage_over` replaces a stored form, and callers replace only with one that needs nothing.
///
/// [`keeps_first`]: ChunkStore::keeps_first
pub trait ChunkStore: Send + Sync + 'static {
    /// Writes `data` (whose id must be `ChunkId::of(data)`) without waiting for the disk and without making it visible; [`publish`]
    /// makes a batch durable and visible at once (one wait for the disk instead of one per
    /// chunk). A staged chunk that is never published is removed at the next open.
    ///
    /// [`publish`]: ChunkStore::publish
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError>;
    /// Stages a frame of [`codec`] that decodes to the bytes named `id`, as [`stage`] does.
    ///
    /// [`stage`]: ChunkStore::stage
    fn stage_frame(&self, id: &ChunkId, frame: &[u8]) -> Result<Staged, StoreError> {
        self.stage(id, frame)
    }
    /// Stages `data` as [`stage`] does, replacing the stored form of `id` if there is one (a
    /// frame whose references are gone: the same bytes, readable again).
    ///
    /// [`stage`]: ChunkStore::stage
    fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError>;
    /// Makes `staged` durable and visible. Returns the chunks staged `New` that the store had
    /// by then (another writer published first): the form found stays, this batch's bytes of
    /// them are dropped, and what they need is the stored form's [`deps`].
    ///
    /// [`deps`]: ChunkStore::deps
    fn publish(&self, staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError>;
    /// Whether a write never replaces a stored chunk (only `stage_over` does), so that the
    /// first stored form of a chunk stays. Frames that need other chunks are written only to a
    /// store that does: elsewhere two writers could each believe their own frame stored.
    fn keeps_first(&self) -> Result<bool, StoreError> {
        Ok(false)
    }
    /// Forgets any local copy of `id` (an object store's cache), so that the next read fetches
    /// the stored form: another server may have replaced it (`stage_over`). Best effort.
    fn refresh(&self, _id: &ChunkId) {}
    /// Drops staged chunks that will not be published (a failed or repeated upload).
    fn discard(&self, staged: Vec<Staged>);
    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError>;
    /// A chunk's bytes without checking its hash, as cheaply as the engine can (the file
    /// engine maps the file): wrap it in a [`ChunkReader`] to verify while using it. The
    /// default reads it through `get`.
    fn load(&self, id: &ChunkId) -> Result<ChunkBytes, StoreError> {
        Ok(Box::new(self.get(id)?))
    }
    /// Hints that `id` will be read soon, so the engine can start fetching it (the file engine
    /// asks the kernel to read it into the page cache in the background). Best effort.
    fn prefetch(&self, _id: &ChunkId) {}
    /// The bytes at `ranges` (offset, length) of a chunk, one after another, without checking
    /// its hash: for a trimming sample, which only steers how the exact cut is found. A range
    /// past the end means the chunk is not what was recorded (CorruptChunk). The file engine
    /// reads just those bytes; the default loads the chunk.
    fn read_ranges(&self, id: &ChunkId, ranges: &[(u64, usize)]) -> Result<Vec<u8>, StoreError> {
        slice_ranges(id, self.load(id)?.as_ref().as_ref(), ranges)
    }
    /// A chunk's length in bytes.
    fn len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        Ok(self.load(id)?.as_ref().as_ref().len() as u64)
    }
    /// The bytes a chunk takes in the store: its frame's length when it is encoded.
    fn stored_len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        self.len(id)
    }
    /// The chunks that must be kept for this one to be read: its reference and theirs, when
    /// it is stored as a delta ([`codec`]); none otherwise.
    fn deps(&self, _id: &ChunkId) -> Result<Vec<ChunkId>, StoreError> {
        Ok(Vec::new())
    }
    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError>;
    fn remove(&self, id: &ChunkId) -> Result<(), StoreError>;
    fn list(&self) -> Result<Vec<ChunkId>, StoreError>;
    /// Bytes still free for writes on the store's disk (and the index's, which lives next to
    /// it in a data directory); None when the engine cannot tell.
    fn available_bytes(&self) -> Result<Option<u64>, StoreError>;
    /// Removes what interrupted writes left behind (temporary files).
    fn clean_temporaries(&self) -> Result<usize, StoreError>;
}

/// The bytes at `ranges` of chunk `id`'s `bytes`, one after another; a range past the end is a
/// corrupt chunk.
fn slice_ranges(
    id: &ChunkId,
    bytes: &[u8],
    ranges: &[(u64, usize)],
) -> Result<Vec<u8>, StoreError> {
    let mut out = Vec::with_capacity(ranges.iter().map(|r| r.1).sum());
    for &(off, len) in ranges {
        let r = usize::try_from(off)
            .ok()
            .and_then(|o| bytes.get(o..o.checked_add(len)?));
        out.extend_from_slice(r.ok_or(StoreError::CorruptChunk(*id))?);
    }
    Ok(out)
}

/// The engines a server runs on: the index (sled in `index/`), the chunks, and `cache/`
/// (recent merge outputs).
pub struct Engines {
    pub index: Arc<dyn Index>,
    pub chunks: Arc<dyn ChunkStore>,
    pub cache: Arc<cache::FileCache>,
}

/// Where a server keeps what it stores.
#[derive(Clone, Debug)]
pub struct Storage {
    /// The index (unless `metadata` names a database), the merge cache, and the chunks unless
    /// `chunks` names a bucket (then only the local chunk cache, `chunk-cache/`).
    pub data_dir: PathBuf,
    /// A PostgreSQL URL for the metadata, instead of the index in `data_dir` (`crate::pg`).
    pub metadata: Option<String>,
    pub chunks: Option<Bucket>,
    /// Bound of the local chunk cache in front of a bucket.
    pub chunk_cache_bytes: u64,
    /// With the metadata in a database: seconds a chunk outlives its last reference (see
    /// `crate::pg`).
    pub chunk_grace_s: u64,
}

impl Storage {
    /// Everything in `data_dir`: the embedded default.
    pub fn embedded(data_dir: &Path) -> Storage {
        Storage {
            data_dir: data_dir.to_path_buf(),
            metadata: None,
            chunks: None,
            chunk_cache_bytes: 0,
            chunk_grace_s: 0,
        }
    }

    /// How the metadata records where its chunks are.
    pub fn chunks_name(&self) -> String {
        self.chunks.as_ref().map_or("files".into(), Bucket::url)
    }
}

/// Opens (or creates) the storage, checks its format version and runs pending migration
/// steps, and checks that the chunks are where the index was made with.
pub fn open(storage: &Storage, merge_cache_bytes: u64) -> Result<Engines, StoreError> {
    let index = open_index(&storage.data_dir)?;
    let (chunks, cache) = open_chunks(storage, merge_cache_bytes)?;
    let empty = || Ok(chunks.list()?.is_empty());
    migrate::check_chunk_location(index.as_ref(), &storage.chunks_name(), &empty)?;
    Ok(Engines {
        index,
        chunks,
        cache,
    })
}

/// The index of data directory `dir` (created if new), upgraded to the current format; refused
/// if its metadata was moved to a database.
pub fn open_index(dir: &Path) -> Result<Arc<dyn Index>, StoreError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| StoreError::from_io("creating the data directory", e))?;
    let index: Arc<dyn Index> = Arc::new(SledIndex::open(&dir.join("index"))?);
    migrate::check_and_upgrade(index.as_ref())?;
    migrate::check_not_moved(index.as_ref())?;
    Ok(index)
}

/// The chunk store and the merge cache of `storage`, without the index (for metadata kept
/// elsewhere).
pub fn open_chunks(
    storage: &Storage,
    merge_cache_bytes: u64,
) -> Result<(Arc<dyn ChunkStore>, Arc<cache::FileCache>), StoreError> {
    let dir = &storage.data_dir;
    std::fs::create_dir_all(dir)
        .map_err(|e| StoreError::from_io("creating the data directory", e))?;
    let engine: Arc<dyn ChunkStore> = match &storage.chunks {
        None => Arc::new(FsChunkStore::open(&dir.join("chunks"))?),
        Some(bucket) => Arc::new(ObjectChunkStore::s3(
            bucket,
            &[],
            &dir.join("chunk-cache"),
            storage.chunk_cache_bytes,
        )?),
    };
    let chunks: Arc<dyn ChunkStore> = Arc::new(Framed::new(engine));
    let cache = Arc::new(cache::FileCache::open(
        &dir.join("cache"),
        merge_cache_bytes,
    )?);
    Ok((chunks, cache))
}

/// A chunk's bytes, owned or mapped.
pub type ChunkBytes = Box<dyn AsRef<[u8]> + Send + Sync>;

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(super) fn store_with(data: &[u8]) -> (tempfile::TempDir, FsChunkStore, ChunkId) {
        let dir = tempfile::tempdir().unwrap();
        let store = FsChunkStore::open(dir.path()).unwrap();
        let id = ChunkId::of(data);
        let staged = vec![store.stage(&id, data).unwrap()];
        store.publish(staged).unwrap();
        (dir, store, id)
    }

    pub(super) fn corrupt(dir: &Path, id: &ChunkId) {
        let hex = id.to_hex();
        let path = dir.join(&hex[..2]).join(&hex);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[3] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
    }

    /// The file engine through the trait's required methods only (its defaults for the rest),
    /// with a hook each `get` runs first, once.
    pub(super) struct ViaLoad(
        FsChunkStore,
        std::sync::Mutex<Option<Box<dyn FnOnce() + Send>>>,
    );

    impl ViaLoad {
        pub(super) fn new(store: FsChunkStore) -> ViaLoad {
            ViaLoad(store, Default::default())
        }

        pub(super) fn hooked(store: FsChunkStore, hook: impl FnOnce() + Send + 'static) -> ViaLoad {
            ViaLoad(store, std::sync::Mutex::new(Some(Box::new(hook))))
        }
    }

    impl ChunkStore for ViaLoad {
        fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
            self.0.stage(id, data)
        }
        fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
            self.0.stage_over(id, data)
        }
        fn publish(&self, staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError> {
            self.0.publish(staged)
        }
        fn discard(&self, staged: Vec<Staged>) {
            self.0.discard(staged)
        }
        fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError> {
            if let Some(hook) = self.1.lock().unwrap().take() {
                hook();
            }
            self.0.get(id)
        }
        fn contains(&self, id: &ChunkId) -> Result<bool, StoreError> {
            self.0.contains(id)
        }
        fn remove(&self, id: &ChunkId) -> Result<(), StoreError> {
            self.0.remove(id)
        }
        fn list(&self) -> Result<Vec<ChunkId>, StoreError> {
            self.0.list()
        }
        fn available_bytes(&self) -> Result<Option<u64>, StoreError> {
            self.0.available_bytes()
        }
        fn clean_temporaries(&self) -> Result<usize, StoreError> {
            self.0.clean_temporaries()
        }
    }

    /// The file engine's ranges and the trait's default (through `load`) agree with slicing;
    /// a range past the end is a corrupt chunk.
    #[test]
    fn read_ranges_reads_exactly_the_ranges() {
        let data: Vec<u8> = (0..10_000u32).map(|i| (i * 7 % 251) as u8).collect();
        let (_dir, store, id) = store_with(&data);
        let ranges = [(0u64, 3usize), (4096, 100), (9_990, 10), (17, 0)];
        let want: Vec<u8> = ranges
            .iter()
            .flat_map(|&(o, n)| data[o as usize..o as usize + n].to_vec())
            .collect();
        let default = ViaLoad::new(store);
        assert_eq!(default.0.read_ranges(&id, &ranges).unwrap(), want);
        assert_eq!(default.read_ranges(&id, &ranges).unwrap(), want);
        for s in [&default as &dyn ChunkStore, &default.0] {
            assert!(matches!(
                s.read_ranges(&id, &[(9_995, 10)]),
                Err(StoreError::CorruptChunk(c)) if c == id
            ));
        }
    }
}
