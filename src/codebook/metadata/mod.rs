//! The codebooks' durable records behind one trait: what the domain reads at open and on
//! demand, and the one atomic write every change is.
//!
//! The domain says what changes (a codebook's new record, entries added and removed, chunk
//! references taken and released) and the engine makes it durable in one transaction,
//! deriving what follows from the counts it keeps: the bytes each codebook stores, the chunks
//! that became referenced for the first time and those whose last reference went. The
//! embedded engine ([`KvMetadata`]) lays the records out in an ordered key-value index
//! (`records` names the keys); an engine on a database keeps the same records as tables.
//!
//! Callers hold the codebook's writer lock for a change to that codebook, so an engine only
//! has to make changes of different codebooks agree on the chunk counts they share.

mod kv;

use std::collections::BTreeMap;

pub use kv::KvMetadata;

use super::records::{CodebookRecord, EntryRecord};
use super::Result;
use crate::store::ChunkId;

/// Reference-count changes of one commit, per chunk: (delta, chunk bytes). The bytes matter
/// for a chunk referenced for the first time; for one already referenced the engine keeps
/// its recorded size, so a release may give 0.
pub type RefDeltas = BTreeMap<ChunkId, (i64, u64)>;

pub fn add_refs(d: &mut RefDeltas, chunks: impl IntoIterator<Item = (ChunkId, u64)>, by: i64) {
    for (id, bytes) in chunks {
        let e = d.entry(id).or_insert((0, bytes));
        e.0 += by;
        e.1 = e.1.max(bytes);
    }
}

/// Adds the release of one reference to each of `ids` (an entry or a base going away).
pub fn release(deltas: &mut RefDeltas, ids: &[ChunkId]) {
    add_refs(deltas, ids.iter().map(|id| (*id, 0)), -1);
}

/// An entry a commit adds: its record, its fingerprint, and its idempotency key's digest of
/// the content (when it has a key).
pub struct Added {
    pub entry: EntryRecord,
    pub fingerprint: Vec<f32>,
    pub digest: Option<String>,
}

/// What one commit changes in one codebook.
#[derive(Default)]
pub struct Change {
    pub added: Vec<Added>,
    /// Entries removed: seq and idempotency key (which goes with the entry).
    pub removed: Vec<(u64, Option<String>)>,
    pub refs: RefDeltas,
}

impl Change {
    /// Adds the removal of `entry`, releasing its references.
    pub fn remove(&mut self, entry: &EntryRecord) {
        self.removed.push((entry.seq, entry.key.clone()));
        release(&mut self.refs, &entry.chunks);
    }
}

/// What a commit did beyond what it was told: the bytes of chunks referenced for the first
/// time, and the chunks no reference holds any more (the caller deletes them).
pub struct Committed {
    pub new_bytes: u64,
    pub freed: Vec<ChunkId>,
}

/// An idempotency key's record: the entry it made and the digest of that entry's content.
pub struct KeyUse {
    pub seq: u64,
    pub digest: String,
}

pub trait Metadata: Send + Sync + 'static {
    /// Every codebook's record.
    fn codebooks(&self) -> Result<Vec<CodebookRecord>>;
    /// Codebook `name`'s record, if it exists.
    fn codebook(&self, name: &str) -> Result<Option<CodebookRecord>>;
    /// The entries of codebook `name`, seq ascending.
    fn entries(&self, name: &str) -> Result<Vec<EntryRecord>>;
    /// The fingerprints of codebook `name`'s entries, seq ascending.
    fn fingerprints(&self, name: &str) -> Result<Vec<(u64, Vec<f32>)>>;
    /// What idempotency key `key` of codebook `name` made, if it was used.
    fn key_use(&self, name: &str, key: &str) -> Result<Option<KeyUse>>;
    /// Whether anything references chunk `id`.
    fn referenced(&self, id: &ChunkId) -> Result<bool>;
    /// Every chunk something references.
    fn referenced_chunks(&self) -> Result<Vec<ChunkId>>;
    /// Applies `change` and stores `record` as codebook `record.name`'s record, atomically and
    /// durably; `record.stored_bytes` is updated by the reference changes first.
    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed>;
    /// Deletes codebook `name` with its entries, fingerprints and keys, releasing every
    /// reference it holds, atomically and durably.
    fn delete_codebook(&self, name: &str) -> Result<Committed>;
}
