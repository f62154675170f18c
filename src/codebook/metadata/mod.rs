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
//! has to make changes of different codebooks agree on the chunk counts they share. An engine
//! that other servers write too ([`Shared`]) also refuses a commit computed on a version of
//! the codebook that is no longer the newest ([`super::Error::Stale`]): the caller catches up and
//! computes it again.

mod kv;

use std::collections::BTreeMap;

pub use kv::KvMetadata;

pub use super::records::Version;
use super::records::{CodebookRecord, EntryRecord};
use super::Result;
use crate::store::{ChunkId, StoreError};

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
    /// Entries whose record is replaced (same seq, same fingerprint and chunks): a pin.
    pub updated: Vec<EntryRecord>,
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
    /// The engine's side for several servers, when it has one.
    fn shared(&self) -> Option<&dyn Shared> {
        None
    }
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
    /// durably; `record.stored_bytes` is updated by the reference changes first. A [`Shared`]
    /// engine commits only onto `record.version` (None: a new codebook) and sets it to the
    /// version made; else `Error::Stale`, and nothing changed.
    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed>;
    /// Deletes codebook `name` with its entries, fingerprints and keys, releasing every
    /// reference it holds, atomically and durably.
    fn delete_codebook(&self, name: &str) -> Result<Committed>;
}

/// A codebook as a [`Shared`] engine has it at one version, read in one transaction.
pub struct Loaded {
    pub record: CodebookRecord,
    pub version: Version,
    pub entries: Vec<EntryRecord>,
}

/// What a server whose copy of a codebook is at an older version applies to catch up.
pub enum CatchUp {
    /// The codebook is gone.
    Gone,
    /// Too far behind (the log of removals was pruned) or a new incarnation: load it whole.
    Reload,
    /// The newest `record` and `version`, the entries added since (seq ascending, with their
    /// fingerprints), the seqs removed since, and the older entries whose record changed since.
    Apply {
        record: Box<CodebookRecord>,
        version: Version,
        added: Vec<(EntryRecord, Vec<f32>)>,
        removed: Vec<u64>,
        updated: Vec<EntryRecord>,
    },
}

/// An engine that several servers may share (PostgreSQL): each server's codebooks in memory
/// are caches of a version of it, and chunks outlive their last reference by a grace period
/// so that another server's reads and uploads never lose one (see `crate::pg`).
pub trait Shared: Send + Sync {
    /// Whether other servers may be writing (false for a server that holds the database alone).
    fn others(&self) -> bool;
    /// How long a chunk no reference holds is kept (and an upload's lease on one lasts).
    fn grace(&self) -> std::time::Duration;
    /// Codebook `name`'s current version, if it exists: one cheap query.
    fn version(&self, name: &str) -> Result<Option<Version>>;
    /// Every codebook's name and version.
    fn versions(&self) -> Result<Vec<(String, Version)>>;
    /// Codebook `name` whole, at one version.
    fn load(&self, name: &str) -> Result<Option<Loaded>>;
    /// What to apply to a copy of codebook `name` at version `from` whose next seq is
    /// `next_seq`, to bring it to the newest.
    fn catch_up(&self, name: &str, from: Version, next_seq: u64) -> Result<CatchUp>;
    /// Leases chunk `id` (of `bytes`) that an upload is about to write or find stored: no
    /// sweep deletes it meanwhile, and the commit that references it needs its row. Waits
    /// while a sweep is deleting it.
    fn lease(&self, id: &ChunkId, bytes: u64) -> Result<()>;
    /// Ends one lease of this server's on each of `chunks` (its upload committed or failed).
    fn end_leases(&self, chunks: &[ChunkId]) -> Result<()>;
    /// Deletes the chunks whose grace ran out, except those `keep` names (pinned by this
    /// server), with `remove` (the chunk store's delete); returns how many went.
    fn sweep(
        &self,
        keep: &dyn Fn(&ChunkId) -> bool,
        remove: &dyn Fn(&ChunkId) -> std::result::Result<(), StoreError>,
    ) -> Result<usize>;
}
