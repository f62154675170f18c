//! The domain: codebooks, their entries, selection and the merge plan.
//!
//! [`Service`] is synchronous and does blocking I/O through the `store` traits; the HTTP layer
//! calls it from blocking tasks. It keeps one [`Codebook`] per name in memory (config, entry
//! list, fingerprints and leverage state) and the index as the durable truth: every change is
//! one atomic index commit, made after the chunks it names are on disk, and applied to memory
//! only after the commit returned. Writers to one codebook serialise on its lock; readers work
//! on the snapshot the last writer published and never wait for one (`snapshot`).
//!
//! The rooms:
//! - `codebooks`, `entries`: create, list, get and delete codebooks and their entries;
//! - `ingest`: uploads (entries, the base) from the stream reader to the commit;
//! - `download`: stored checkpoints streamed back; `merge`: the merge plan and its run;
//! - `query`: leverage reports and selections; `state`: a codebook's in-memory state, as its
//!   writer keeps it; `snapshot`: what readers see of it;
//! - `chunks`: chunk lifetime (reference counts, pins, the commit, the sweep at open);
//! - `memory`: the memory budget of the leverage state; `limits`: the service's bounds;
//! - `metadata`: the durable records behind one trait (entries, fingerprints, keys, reference
//!   counts) and the one atomic commit; `records`: the records, and their keys in an index;
//!   `config`: codebook configs;
//! - `relocate`: `codemerge move`, a data directory's chunks into a bucket;
//! - `replica`: codebooks as caches of a metadata other servers share (version checks,
//!   catch-up, retries of stale commits, the chunk sweep);
//! - `error`: the domain's errors, which `http::error` maps to status codes.

pub mod archive;
pub mod config;
pub mod error;
pub mod glob;
pub mod ingest;
pub mod merge;
pub mod metadata;
pub mod query;
pub mod records;
pub mod time;

mod chunks;
mod codebooks;
pub mod download;
mod entries;
mod limits;
mod memory;
mod relocate;
mod replica;
mod snapshot;
mod state;

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, MutexGuard, RwLock};

pub use chunks::Pins;
pub use codebooks::{validate_name, CodebookView, Stats};
pub use download::CheckpointStream;
pub use entries::EntryView;
pub use error::{Error, Result};
pub use limits::Limits;
pub use memory::MemoryView;
use metadata::{KvMetadata, Metadata};

pub use relocate::{move_chunks, Moved};
use snapshot::Snapshot;
use state::State;

use crate::store::{ChunkId, ChunkStore, Engines};

/// Tensors are cut into chunks of at most this many bytes, at the same offsets in every
/// checkpoint, so identical tensors share chunks and a merge walks all K inputs chunk by chunk.
pub const CHUNK_BYTES: usize = 4 << 20;

/// One codebook in memory: its writer's state behind a lock, and the snapshot readers use.
pub struct Codebook {
    pub name: String,
    /// Writers (uploads, deletes, loads and unloads of the fingerprints) serialise here.
    state: Mutex<State>,
    /// The state as of the last change, for readers; swapped by [`Writer`] as it lets go.
    published: RwLock<Arc<Snapshot>>,
    /// The service's clock at the last use of this codebook's leverage state.
    last_used: AtomicU64,
    /// Its version checks against a shared metadata (`replica`).
    checks: replica::Checks,
}

impl Codebook {
    fn new(mut state: State) -> Arc<Codebook> {
        Arc::new(Codebook {
            name: state.record.name.clone(),
            published: RwLock::new(Arc::new(state.snapshot())),
            state: Mutex::new(state),
            last_used: Default::default(),
            checks: Default::default(),
        })
    }

    /// The newest committed state; never waits for a writer.
    pub(crate) fn read(&self) -> Arc<Snapshot> {
        self.published
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The writer's lock; the state is published when it is let go. A codebook deleted since
    /// the caller found it is not found.
    pub(crate) fn write(&self) -> Result<Writer<'_>> {
        let state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if state.deleted {
            return Err(Error::CodebookNotFound(self.name.clone()));
        }
        Ok(Writer { cb: self, state })
    }

    /// The writer's lock if no one holds it (and the codebook was not deleted).
    pub(crate) fn try_write(&self) -> Option<Writer<'_>> {
        let state = self.state.try_lock().ok()?;
        (!state.deleted).then_some(Writer { cb: self, state })
    }
}

/// A codebook's state held for a change. Letting go publishes the state as it is then, which
/// is a committed one: every change is applied to memory only after its commit returned, and
/// a failed one is rolled back before it returns.
pub(crate) struct Writer<'a> {
    cb: &'a Codebook,
    state: MutexGuard<'a, State>,
}

impl Writer<'_> {
    /// Publishes the state now (the lock stays held) and returns the snapshot.
    pub fn publish(&mut self) -> Arc<Snapshot> {
        let snapshot = Arc::new(self.state.snapshot());
        *self.cb.published.write().unwrap_or_else(|p| p.into_inner()) = snapshot.clone();
        snapshot
    }
}

impl std::ops::Deref for Writer<'_> {
    type Target = State;
    fn deref(&self) -> &State {
        &self.state
    }
}

impl std::ops::DerefMut for Writer<'_> {
    fn deref_mut(&mut self) -> &mut State {
        &mut self.state
    }
}

impl Drop for Writer<'_> {
    fn drop(&mut self) {
        // A panic may have left the state mid-change: publish nothing from it.
        if !std::thread::panicking() {
            self.publish();
        }
    }
}

pub struct Service {
    metadata: Arc<dyn Metadata>,
    chunks: Arc<dyn ChunkStore>,
    pub(crate) cache: Arc<crate::store::cache::FileCache>,
    codebooks: RwLock<BTreeMap<String, Arc<Codebook>>>,
    /// Held while a name is taken or given up (create, import, delete): those run one at a
    /// time, and the map's lock is taken only to insert or remove, never through a commit, so
    /// a long one (an import of many entries) stalls no request to other codebooks.
    naming: Mutex<()>,
    pins: Mutex<HashMap<ChunkId, usize>>,
    /// Held by a shared metadata's sweep: one at a time, so that one started after a change
    /// finds every row that change left due (none is being deleted by another of ours).
    sweeping: Mutex<()>,
    /// Ticks once per use of a codebook's leverage state (for least-recently-used unloading).
    clock: AtomicU64,
    /// Chunks hashed recently (reads of them skip the hash for a while).
    pub(crate) recent: crate::store::RecentlyVerified,
    /// How the trim cuts of `ties` merges were found, since start.
    pub(crate) trim_cuts: TrimCuts,
    pub limits: Limits,
}

/// Trim cuts found by one band pass, and by the radix passes (a band that missed its cut or
/// outgrew `Limits::trim_memory_bytes`).
#[derive(Default)]
pub struct TrimCuts {
    pub band: AtomicU64,
    pub passes: AtomicU64,
}

impl Service {
    /// Opens the service over the store's engines, its metadata in the index (the embedded
    /// default).
    pub fn open(engines: Engines, limits: Limits) -> Result<Arc<Service>> {
        let metadata = Arc::new(KvMetadata::new(engines.index));
        Service::open_on(metadata, engines.chunks, engines.cache, limits)
    }

    /// Opens the service over `metadata` and `chunks`: loads every codebook's record and
    /// entries (their fingerprints load on first use), then sweeps chunks an interrupted write
    /// left behind.
    pub fn open_on(
        metadata: Arc<dyn Metadata>,
        chunks: Arc<dyn ChunkStore>,
        cache: Arc<crate::store::cache::FileCache>,
        limits: Limits,
    ) -> Result<Arc<Service>> {
        let svc = Arc::new(Service {
            metadata,
            chunks,
            cache,
            codebooks: RwLock::new(BTreeMap::new()),
            naming: Mutex::new(()),
            pins: Mutex::new(HashMap::new()),
            sweeping: Mutex::new(()),
            clock: AtomicU64::new(0),
            recent: crate::store::RecentlyVerified::new(std::time::Duration::from_secs(
                limits.verify_window_s,
            )),
            trim_cuts: TrimCuts::default(),
            limits,
        });
        let mut loaded = BTreeMap::new();
        for record in svc.metadata.codebooks()? {
            // One that another server deleted meanwhile is not loaded.
            if let Some(state) = svc.load_state(&record.name)? {
                loaded.insert(state.record.name.clone(), Codebook::new(state));
            }
        }
        *svc.codebooks.write().unwrap_or_else(|p| p.into_inner()) = loaded;
        let swept = svc.sweep()?;
        svc.start_sweeper();
        if swept > 0 {
            tracing::info!(
                chunks.swept = swept,
                "removed chunks left unreferenced by an interrupted write"
            );
        }
        Ok(svc)
    }

    /// Merge cache hits and misses since start.
    pub fn merge_cache_stats(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        (
            self.cache.hits.load(Relaxed),
            self.cache.misses.load(Relaxed),
        )
    }

    /// Trim cuts found by a band pass and by radix passes since start.
    pub fn trim_cut_stats(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        (
            self.trim_cuts.band.load(Relaxed),
            self.trim_cuts.passes.load(Relaxed),
        )
    }

    /// Chunks checked on read by BLAKE3 and by CRC since start (see `store::RecentlyVerified`).
    pub fn chunk_check_stats(&self) -> (u64, u64) {
        self.recent.counts()
    }

    pub fn chunks(&self) -> &dyn ChunkStore {
        self.chunks.as_ref()
    }

    pub(crate) fn metadata(&self) -> &dyn Metadata {
        self.metadata.as_ref()
    }

    /// A codebook's writer's lock, its state read again from the metadata first if a commit's
    /// outcome was left unknown: memory may not know of a commit that happened, and must never
    /// build on one that did not.
    pub(crate) fn writer<'a>(&self, cb: &'a Codebook) -> Result<Writer<'a>> {
        self.writer_seen(cb, None)
    }

    /// [`Service::writer`] for a caller that has just read the codebook's version in a shared
    /// metadata (`seen`), which spares the check its catch-up would make.
    pub(crate) fn writer_seen<'a>(
        &self,
        cb: &'a Codebook,
        seen: Option<metadata::Version>,
    ) -> Result<Writer<'a>> {
        let mut w = cb.write()?;
        if w.uncertain {
            self.reread(&mut w)?;
        } else {
            self.catch_up_if_behind(&mut w, seen)?;
        }
        Ok(w)
    }

    fn reread(&self, w: &mut Writer<'_>) -> Result<()> {
        let name = w.record.name.clone();
        let Some(state) = self.load_state(&name)? else {
            w.clear();
            return Err(Error::CodebookNotFound(name));
        };
        tracing::info!(codebook = %name, "re-read from the metadata");
        **w = state;
        Ok(())
    }

    /// Codebook `name`'s state as the metadata has it (at one version, for a shared one).
    fn load_state(&self, name: &str) -> Result<Option<State>> {
        let (record, entries) = match self.metadata.shared() {
            Some(shared) => match shared.load(name)? {
                Some(l) => (l.record, l.entries),
                None => return Ok(None),
            },
            None => match self.metadata.codebook(name)? {
                Some(record) => (record, self.metadata.entries(name)?),
                None => return Ok(None),
            },
        };
        State::load(self.chunks(), record, entries, &self.limits).map(Some)
    }
}
