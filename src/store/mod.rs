//! Storage: the only module that knows how bytes reach the disk.
//!
//! Two engines sit behind two small traits so that either can be replaced (an S3 object store
//! for chunks, PostgreSQL for the index) without touching the rest of the server:
//! - [`Index`]: an ordered key-value map with atomic, durable multi-key commits (sled here).
//! - [`ChunkStore`]: immutable content-addressed blobs (files here, named by their BLAKE3 hash).
//!
//! This module never imports `http` or `codebook`; it knows nothing of codebooks or tensors.
//! Key layout and record types are the domain's business; see `codebook::records`.

pub mod cache;
mod chunks;
pub mod migrate;
mod sled_index;

use std::fmt;
use std::path::Path;
use std::sync::Arc;

pub use chunks::FsChunkStore;
pub use sled_index::SledIndex;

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

/// A chunk written by [`ChunkStore::stage`], not yet durable or visible. `tmp` is the
/// engine's handle on the pending write; None when the chunk was already stored.
#[derive(Debug)]
pub struct Staged {
    pub id: ChunkId,
    pub tmp: Option<std::path::PathBuf>,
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
pub trait ChunkStore: Send + Sync + 'static {
    /// Writes `data` (whose id must be `ChunkId::of(data)`) without waiting for the disk and without making it visible; [`publish`]
    /// makes a batch durable and visible at once (one wait for the disk instead of one per
    /// chunk). A staged chunk that is never published is removed at the next open.
    ///
    /// [`publish`]: ChunkStore::publish
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError>;
    fn publish(&self, staged: Vec<Staged>) -> Result<(), StoreError>;
    /// Drops staged chunks that will not be published (a failed or repeated upload).
    fn discard(&self, staged: Vec<Staged>);
    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError>;
    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError>;
    fn remove(&self, id: &ChunkId) -> Result<(), StoreError>;
    fn list(&self) -> Result<Vec<ChunkId>, StoreError>;
    /// Bytes still free for writes on the store's disk (and the index's, which lives next to
    /// it in a data directory); None when the engine cannot tell.
    fn available_bytes(&self) -> Result<Option<u64>, StoreError>;
    /// Removes what interrupted writes left behind (temporary files).
    fn clean_temporaries(&self) -> Result<usize, StoreError>;
}

/// The engines of a data directory: `index/` (sled), `chunks/` (files) and `cache/` (recent
/// merge outputs).
pub struct Engines {
    pub index: Arc<dyn Index>,
    pub chunks: Arc<dyn ChunkStore>,
    pub cache: Arc<cache::FileCache>,
}

/// Opens (or creates) the data directory, checks its format version and runs pending
/// migration steps.
pub fn open_data_dir(dir: &Path, merge_cache_bytes: u64) -> Result<Engines, StoreError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| StoreError::from_io("creating the data directory", e))?;
    let index: Arc<dyn Index> = Arc::new(SledIndex::open(&dir.join("index"))?);
    let chunks: Arc<dyn ChunkStore> = Arc::new(FsChunkStore::open(&dir.join("chunks"))?);
    migrate::check_and_upgrade(index.as_ref())?;
    let cache = Arc::new(cache::FileCache::open(
        &dir.join("cache"),
        merge_cache_bytes,
    )?);
    Ok(Engines {
        index,
        chunks,
        cache,
    })
}
