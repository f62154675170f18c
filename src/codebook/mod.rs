//! The domain: codebooks, their entries, selection and the merge plan.
//!
//! [`Service`] is synchronous and does blocking I/O through the `store` traits; the HTTP layer
//! calls it from blocking tasks. It keeps one [`Codebook`] per name in memory (config, entry
//! list, fingerprints and leverage state) and the index as the durable truth: every change is
//! one atomic index commit, made after the chunks it names are on disk, and applied to memory
//! only after the commit returned.
//!
//! Chunk lifetime: a chunk is kept while a reference count in the index or an in-memory pin (an
//! upload writing it, a download or merge reading it) holds it. The last one to let go deletes
//! the file; anything a crash left unreferenced is swept at open.

pub mod config;
pub mod error;
pub mod glob;
pub mod ingest;
pub mod merge;
pub mod query;
pub mod records;
mod state;
pub mod time;

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};

use serde::Serialize;

pub use error::{Error, Result};
use records::*;
use state::State;

use crate::store::{ChunkId, ChunkStore, Engines, Index, Op, StoreError};

/// Tensors are cut into chunks of at most this many bytes, at the same offsets in every
/// checkpoint, so identical tensors share chunks and a merge walks all K inputs chunk by chunk.
pub const CHUNK_BYTES: usize = 4 << 20;

#[derive(Clone, Debug)]
pub struct Limits {
    pub max_header_bytes: u64,
    pub max_tensors: usize,
    pub max_metadata_bytes: usize,
    /// Gaussian projection matrices above this are refused (suggesting srht).
    pub max_projection_bytes: usize,
    /// Bytes of recent merge outputs kept on disk to answer repeated merges (0: no cache).
    pub merge_cache_bytes: u64,
    /// Leverage state (fingerprints, engines) kept in memory over all codebooks; the least
    /// recently used are dropped beyond it and reloaded from the index on next use (0: no bound).
    pub memory_budget_bytes: u64,
    /// Writes that would leave less free disk than this are refused with 507. The headroom is
    /// for the index: sled 0.34 poisons itself on ENOSPC (every later write fails until a
    /// restart, and its in-memory tree keeps the failed batch), so it must never meet a full
    /// disk. Concurrent uploads can overshoot the check by about one chunk each.
    pub min_free_bytes: u64,
    /// A chunk hashed on a read less than this many seconds ago is not hashed again on the
    /// next (0: every read is hashed); see [`crate::store::RecentlyVerified`].
    pub verify_window_s: u64,
    /// Memory a `ties` merge may use to hold the magnitudes near its trim cuts (see
    /// `codebook::merge::trim`); past it, more passes over the inputs instead.
    pub trim_memory_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_header_bytes: 100_000_000,
            max_tensors: 100_000,
            max_metadata_bytes: 64 * 1024,
            max_projection_bytes: 1 << 30,
            merge_cache_bytes: 1 << 30,
            memory_budget_bytes: 8 << 30,
            min_free_bytes: 128 << 20,
            verify_window_s: 60,
            trim_memory_bytes: 64 << 20,
        }
    }
}

pub struct Codebook {
    pub name: String,
    state: Mutex<State>,
    /// The service's clock at the last use of this codebook's leverage state.
    last_used: std::sync::atomic::AtomicU64,
}

impl Codebook {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

pub struct Service {
    index: Arc<dyn Index>,
    chunks: Arc<dyn ChunkStore>,
    pub(crate) cache: Arc<crate::store::cache::FileCache>,
    codebooks: RwLock<BTreeMap<String, Arc<Codebook>>>,
    /// Serialises the read-modify-write of reference counts shared across codebooks.
    commit_lock: Mutex<()>,
    pins: Mutex<HashMap<ChunkId, usize>>,
    /// Ticks once per use of a codebook's leverage state (for least-recently-used unloading).
    clock: std::sync::atomic::AtomicU64,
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
    pub band: std::sync::atomic::AtomicU64,
    pub passes: std::sync::atomic::AtomicU64,
}

#[derive(Clone, Debug, Serialize)]
pub struct CodebookView {
    pub name: String,
    pub config: config::CodebookConfig,
    pub stats: Stats,
}

#[derive(Clone, Debug, Serialize)]
pub struct Stats {
    pub entries: u64,
    pub logical_bytes: u64,
    pub stored_bytes: u64,
}

/// Heap bytes of one codebook's in-memory state (entry records and the schema not counted:
/// they are small next to these).
#[derive(Clone, Debug)]
pub struct MemoryView {
    pub name: String,
    /// The fingerprint matrix, its seqs and the cached score vector.
    pub fingerprint_bytes: u64,
    /// The incremental leverage engine (P and the Gram), once the codebook is large enough.
    pub engine_bytes: u64,
    /// A `gaussian` projection matrix (an `srht` holds only signs and a sample).
    pub projection_bytes: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EntryView {
    pub seq: u64,
    pub created_at: String,
    pub metadata: serde_json::Value,
    pub logical_bytes: u64,
}

impl EntryView {
    fn of(r: &EntryRecord) -> EntryView {
        EntryView {
            seq: r.seq,
            created_at: r.created_at.clone(),
            metadata: r.metadata.clone(),
            logical_bytes: r.logical_bytes,
        }
    }
}

pub fn validate_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && name.as_bytes()[0].is_ascii_alphanumeric()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidName(format!(
            "codebook name `{name}` is invalid: use 1 to 128 characters from A-Z a-z 0-9 . _ -, starting with a letter or digit"
        )))
    }
}

fn json<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("records always serialise")
}

fn parse<T: serde::de::DeserializeOwned>(what: &str, v: &[u8]) -> Result<T> {
    serde_json::from_slice(v)
        .map_err(|e| Error::Store(StoreError::Index(format!("unreadable {what}: {e}"))))
}

/// Reference-count changes of one commit, per chunk: (delta, chunk bytes).
pub(crate) type RefDeltas = BTreeMap<ChunkId, (i64, u64)>;

pub(crate) fn add_refs(
    d: &mut RefDeltas,
    chunks: impl IntoIterator<Item = (ChunkId, u64)>,
    by: i64,
) {
    for (id, bytes) in chunks {
        let e = d.entry(id).or_insert((0, bytes));
        e.0 += by;
    }
}

/// Pins held by an upload, download or merge; dropping it lets go (and deletes what nothing
/// else holds).
pub struct Pins {
    svc: Arc<Service>,
    ids: Vec<ChunkId>,
}

impl Pins {
    pub fn add(&mut self, id: ChunkId) {
        self.svc.pin(&[id]);
        self.ids.push(id);
    }
    pub fn extend(&mut self, ids: &[ChunkId]) {
        self.svc.pin(ids);
        self.ids.extend_from_slice(ids);
    }
}

impl Drop for Pins {
    fn drop(&mut self) {
        let ids = std::mem::take(&mut self.ids);
        self.svc.unpin(&ids);
    }
}

impl Service {
    pub fn open(engines: Engines, limits: Limits) -> Result<Arc<Service>> {
        let svc = Arc::new(Service {
            index: engines.index,
            chunks: engines.chunks,
            cache: engines.cache,
            codebooks: RwLock::new(BTreeMap::new()),
            commit_lock: Mutex::new(()),
            pins: Mutex::new(HashMap::new()),
            clock: std::sync::atomic::AtomicU64::new(0),
            recent: crate::store::RecentlyVerified::new(std::time::Duration::from_secs(
                limits.verify_window_s,
            )),
            trim_cuts: TrimCuts::default(),
            limits,
        });
        let mut loaded = BTreeMap::new();
        for (_, v) in svc.index.scan_prefix(CODEBOOK_PREFIX)? {
            let record: CodebookRecord = parse("codebook record", &v)?;
            let state = State::load(svc.index.as_ref(), svc.chunks.as_ref(), record, &svc.limits)?;
            loaded.insert(
                state.record.name.clone(),
                Arc::new(Codebook {
                    name: state.record.name.clone(),
                    state: Mutex::new(state),
                    last_used: Default::default(),
                }),
            );
        }
        *svc.codebooks.write().unwrap_or_else(|p| p.into_inner()) = loaded;
        let swept = svc.sweep()?;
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

    pub fn chunks(&self) -> &dyn ChunkStore {
        self.chunks.as_ref()
    }

    /// Err(Full) unless writing `bytes` more leaves `min_free_bytes` free (see [`Limits`]).
    /// Called before every chunk write and before every commit that adds data; deletes skip it
    /// (they free space).
    pub(crate) fn ensure_room(&self, bytes: u64) -> Result<()> {
        let Some(free) = self.chunks.available_bytes()? else {
            return Ok(());
        };
        let need = bytes.saturating_add(self.limits.min_free_bytes);
        if free < need {
            return Err(Error::StorageFull(format!(
                "the disk is full: {free} bytes free, a write of {bytes} needs {need} (--min-free-bytes = {})",
                self.limits.min_free_bytes
            )));
        }
        Ok(())
    }

    /// Mark-and-sweep over the chunk files: deletes every chunk that no reference count names.
    /// Run at open, when no pins exist.
    fn sweep(&self) -> Result<usize> {
        let referenced: std::collections::HashSet<ChunkId> = self
            .index
            .scan_prefix(b"gr/")?
            .iter()
            .filter_map(|(k, _)| chunk_of_global_ref_key(k))
            .collect();
        let mut n = 0;
        for id in self.chunks.list()? {
            if !referenced.contains(&id) {
                self.chunks.remove(&id)?;
                n += 1;
            }
        }
        Ok(n)
    }

    pub fn pins(self: &Arc<Self>) -> Pins {
        Pins {
            svc: self.clone(),
            ids: Vec::new(),
        }
    }

    fn pin(&self, ids: &[ChunkId]) {
        let mut pins = self.pins.lock().unwrap_or_else(|p| p.into_inner());
        for id in ids {
            *pins.entry(*id).or_insert(0) += 1;
        }
    }

    fn unpin(&self, ids: &[ChunkId]) {
        let mut pins = self.pins.lock().unwrap_or_else(|p| p.into_inner());
        for id in ids {
            let Some(n) = pins.get_mut(id) else { continue };
            *n -= 1;
            if *n == 0 {
                pins.remove(id);
                // Written by an upload that never committed, or released while a reader held it.
                if matches!(self.index.get(&global_ref_key(id)), Ok(None)) {
                    if let Err(e) = self.chunks.remove(id) {
                        tracing::warn!(chunk = %id, error = %e, "could not remove an unreferenced chunk; the next start sweeps it");
                    }
                }
            }
        }
    }

    /// Applies `deltas` to the reference counts of codebook `name` and globally, adds the ops to
    /// `ops`, updates `record.stored_bytes` (and writes the record, unless it is None: the
    /// codebook is being deleted), commits atomically, then deletes chunks nothing holds.
    /// Returns the bytes of chunks that became referenced for the first time.
    pub(crate) fn commit(
        &self,
        name: &str,
        mut ops: Vec<Op>,
        deltas: &RefDeltas,
        record: Option<&mut CodebookRecord>,
    ) -> Result<u64> {
        let _guard = self.commit_lock.lock().unwrap_or_else(|p| p.into_inner());
        let mut new_bytes = 0u64;
        let mut stored_delta = 0i64;
        let mut freed = Vec::new();
        for (id, &(delta, bytes)) in deltas {
            if delta == 0 {
                continue;
            }
            let read = |k: &[u8]| -> Result<RefCount> {
                Ok(self
                    .index
                    .get(k)?
                    .and_then(|v| RefCount::decode(&v))
                    .unwrap_or_default())
            };
            let ck = codebook_ref_key(name, id);
            let gk = global_ref_key(id);
            let (c, g) = (read(&ck)?, read(&gk)?);
            let nc = c.count as i64 + delta;
            let ng = g.count as i64 + delta;
            if nc < 0 || ng < 0 {
                return Err(Error::Internal(format!(
                    "reference count of chunk {id} would go below zero"
                )));
            }
            if c.count == 0 && nc > 0 {
                stored_delta += bytes as i64;
            }
            if c.count > 0 && nc == 0 {
                stored_delta -= bytes as i64;
            }
            if g.count == 0 && ng > 0 {
                new_bytes += bytes;
            }
            if ng == 0 {
                freed.push(*id);
            }
            for (k, n) in [(ck, nc), (gk, ng)] {
                if n == 0 {
                    ops.push(Op::Delete(k));
                } else {
                    ops.push(Op::Put(
                        k,
                        RefCount {
                            count: n as u64,
                            bytes,
                        }
                        .encode(),
                    ));
                }
            }
        }
        if let Some(record) = record {
            record.stored_bytes = (record.stored_bytes as i64 + stored_delta).max(0) as u64;
            ops.push(Op::Put(codebook_key(name), json(record)));
        }
        self.index.commit(ops)?;
        let pins = self.pins.lock().unwrap_or_else(|p| p.into_inner());
        for id in freed {
            if !pins.contains_key(&id) {
                if let Err(e) = self.chunks.remove(&id) {
                    tracing::warn!(chunk = %id, error = %e, "could not remove a freed chunk; the next start sweeps it");
                }
            }
        }
        Ok(new_bytes)
    }

    /// Locks a codebook with its leverage state in memory (reloading it if it was dropped), after
    /// dropping other codebooks' state if the memory budget is exceeded.
    pub(crate) fn lock_resident<'a>(&self, cb: &'a Codebook) -> Result<MutexGuard<'a, State>> {
        use std::sync::atomic::Ordering::Relaxed;
        self.enforce_memory_budget(&cb.name);
        let mut state = cb.lock();
        state.ensure_resident(self.index.as_ref())?;
        cb.last_used
            .store(self.clock.fetch_add(1, Relaxed) + 1, Relaxed);
        Ok(state)
    }

    /// Heap bytes of the leverage state held now, over all codebooks (busy ones not counted).
    pub fn resident_state_bytes(&self) -> u64 {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values()
            .filter_map(|cb| {
                cb.state
                    .try_lock()
                    .ok()
                    .map(|s| s.scores.heap_bytes() as u64)
            })
            .sum()
    }

    fn enforce_memory_budget(&self, keep: &str) {
        use std::sync::atomic::Ordering::Relaxed;
        let budget = self.limits.memory_budget_bytes;
        if budget == 0 {
            return;
        }
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        // Codebooks busy in another request are neither counted nor dropped.
        let mut resident: Vec<(u64, u64, &Arc<Codebook>)> = map
            .values()
            .filter(|cb| cb.name != keep)
            .filter_map(|cb| {
                let s = cb.state.try_lock().ok()?;
                s.resident
                    .then(|| (cb.last_used.load(Relaxed), s.scores.heap_bytes() as u64, cb))
            })
            .collect();
        let mut total: u64 = resident.iter().map(|r| r.1).sum();
        if let Some(own) = map.get(keep).and_then(|cb| cb.state.try_lock().ok()) {
            total += own.scores.heap_bytes() as u64;
        }
        resident.sort_by_key(|r| r.0);
        for (_, bytes, cb) in resident {
            if total <= budget {
                break;
            }
            if let Ok(mut s) = cb.state.try_lock() {
                s.unload();
                total = total.saturating_sub(bytes);
                tracing::debug!(codebook.name = %cb.name, freed_bytes = bytes, "dropped a cold codebook's leverage state");
            }
        }
    }

    pub fn codebook(&self, name: &str) -> Result<Arc<Codebook>> {
        validate_name(name)?;
        self.codebooks
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(name)
            .cloned()
            .ok_or_else(|| Error::CodebookNotFound(name.to_string()))
    }

    fn view(state: &State) -> CodebookView {
        CodebookView {
            name: state.record.name.clone(),
            config: state.record.config.clone(),
            stats: Stats {
                entries: state.entries.len() as u64,
                logical_bytes: state.entries.values().map(|e| e.logical_bytes).sum::<u64>()
                    + state.record.base_logical_bytes,
                stored_bytes: state.record.stored_bytes,
            },
        }
    }

    /// Creates a codebook; `Ok((view, true))` when new, `(view, false)` when it existed with
    /// the same resolved config.
    pub fn create_codebook(
        &self,
        name: &str,
        request: config::ConfigRequest,
    ) -> Result<(CodebookView, bool)> {
        validate_name(name)?;
        let config = request.resolve().map_err(Error::InvalidConfig)?;
        let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
        if let Some(cb) = map.get(name) {
            let state = cb.lock();
            if state.record.config == config {
                return Ok((Self::view(&state), false));
            }
            return Err(Error::ConfigConflict(format!(
                "codebook `{name}` already exists with a different config; delete it first or use another name (existing: {})",
                serde_json::to_string(&state.record.config).unwrap_or_default()
            )));
        }
        // Build the projection first: a gaussian over the memory cap is refused before anything is stored.
        let record = CodebookRecord {
            name: name.to_string(),
            config,
            created_at: time::now_rfc3339(),
            next_seq: 1,
            schema: None,
            base: None,
            base_logical_bytes: 0,
            stored_bytes: 0,
        };
        let state = State::new(record.clone(), None, &self.limits)?;
        self.ensure_room(0)?;
        self.index
            .commit(vec![Op::Put(codebook_key(name), json(&record))])?;
        let view = Self::view(&state);
        map.insert(
            name.to_string(),
            Arc::new(Codebook {
                name: name.to_string(),
                state: Mutex::new(state),
                last_used: Default::default(),
            }),
        );
        Ok((view, true))
    }

    pub fn list_codebooks(&self) -> Vec<CodebookView> {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values().map(|cb| Self::view(&cb.lock())).collect()
    }

    /// Heap bytes each codebook's in-memory state holds, for `/metrics`.
    pub fn memory(&self) -> Vec<MemoryView> {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values()
            .map(|cb| {
                let state = cb.lock();
                let (fingerprint_bytes, engine_bytes) = state.scores.memory_bytes();
                MemoryView {
                    name: cb.name.clone(),
                    fingerprint_bytes: fingerprint_bytes as u64,
                    engine_bytes: engine_bytes as u64,
                    projection_bytes: state.projection.as_ref().map_or(0, |p| p.heap_bytes())
                        as u64,
                }
            })
            .collect()
    }

    pub fn get_codebook(&self, name: &str) -> Result<CodebookView> {
        Ok(Self::view(&self.codebook(name)?.lock()))
    }

    pub fn delete_codebook(&self, name: &str) -> Result<()> {
        validate_name(name)?;
        let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
        let cb = map
            .get(name)
            .cloned()
            .ok_or_else(|| Error::CodebookNotFound(name.to_string()))?;
        let state = cb.lock();
        let mut ops = vec![Op::Delete(codebook_key(name))];
        for tag in ["en", "fp", "ik"] {
            for (k, _) in self.index.scan_prefix(&scope_prefix(tag, name))? {
                ops.push(Op::Delete(k));
            }
        }
        let mut deltas = RefDeltas::new();
        for (k, v) in self.index.scan_prefix(&scope_prefix("cr", name))? {
            let id = <[u8; 32]>::try_from(&k[k.len() - 32..])
                .map(ChunkId)
                .map_err(|_| Error::Internal("bad ref key".into()))?;
            let rc = RefCount::decode(&v).unwrap_or_default();
            deltas.insert(id, (-(rc.count as i64), rc.bytes));
        }
        self.commit(name, ops, &deltas, None)?;
        drop(state);
        map.remove(name);
        Ok(())
    }

    pub fn list_entries(
        &self,
        name: &str,
        after: u64,
        limit: usize,
    ) -> Result<(Vec<EntryView>, Option<u64>)> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        let mut out: Vec<EntryView> = state
            .entries
            .range(after.saturating_add(1)..)
            .take(limit + 1)
            .map(|(_, e)| EntryView::of(e))
            .collect();
        let next = if out.len() > limit {
            out.pop();
            out.last().map(|e| e.seq)
        } else {
            None
        };
        Ok((out, next))
    }

    pub fn get_entry(&self, name: &str, seq: u64) -> Result<EntryView> {
        let cb = self.codebook(name)?;
        let state = cb.lock();
        state.entry(name, seq).map(EntryView::of)
    }

    pub fn fingerprint(&self, name: &str, seq: u64) -> Result<Vec<f32>> {
        let cb = self.codebook(name)?;
        let state = self.lock_resident(&cb)?;
        state.entry(name, seq)?;
        Ok(state
            .scores
            .fingerprint(seq)
            .map(<[f32]>::to_vec)
            .unwrap_or_default())
    }

    pub fn delete_entry(&self, name: &str, seq: u64) -> Result<()> {
        let cb = self.codebook(name)?;
        let mut state = self.lock_resident(&cb)?;
        let entry = state.entry(name, seq)?.clone();
        let mut ops = Vec::new();
        let mut deltas = RefDeltas::new();
        state.delete_ops(name, &entry, self.index.as_ref(), &mut ops, &mut deltas)?;
        let mut record = state.record.clone();
        self.commit(name, ops, &deltas, Some(&mut record))?;
        state.record = record;
        state.forget(seq);
        Ok(())
    }

    pub(crate) fn index(&self) -> &dyn Index {
        self.index.as_ref()
    }
}

/// Loads and parses a JSON chunk (manifests, schemas).
pub(crate) fn load_json_chunk<T: serde::de::DeserializeOwned>(
    chunks: &dyn ChunkStore,
    id: &ChunkId,
    what: &str,
) -> Result<T> {
    let bytes = chunks.get(id)?;
    parse(what, &bytes)
}
