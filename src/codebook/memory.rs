//! The memory budget of the leverage state (`--memory-budget-bytes`): which codebooks keep
//! their fingerprints and engines in memory, the lock that reloads them, and the figures
//! `/metrics` reports.
//!
//! The least recently used codebooks lose their state when the budget is exceeded
//! ([`super::state::State::unload`]); [`Service::read_resident`] and
//! [`Service::write_resident`] reload it from the index on next use.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use super::snapshot::Snapshot;
use super::{Codebook, Error, Result, Service, Writer};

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

impl Service {
    /// The newest snapshot of a codebook with its fingerprints in memory (loading them from the
    /// index under the writer's lock if the budget had dropped them), after dropping other
    /// codebooks' state if the memory budget is exceeded.
    pub(crate) fn read_resident(&self, cb: &Codebook) -> Result<Arc<Snapshot>> {
        let snapshot = cb.read();
        if snapshot.scores.is_none() {
            return Ok(self.write_resident(cb)?.publish());
        }
        self.enforce_memory_budget(&cb.name);
        self.touch(cb);
        Ok(snapshot)
    }

    /// A codebook's writer's lock with its leverage state in memory.
    pub(crate) fn write_resident<'a>(&self, cb: &'a Codebook) -> Result<Writer<'a>> {
        self.enforce_memory_budget(&cb.name);
        let mut w = self.writer(cb)?;
        // Behind a shared metadata that moved on while the fingerprints were read: catch up.
        let mut rounds = 0;
        loop {
            match w.ensure_resident(self.metadata()) {
                Err(Error::Stale(_)) if rounds < 3 => self.catch_up_if_behind(&mut w, None)?,
                done => break done?,
            }
            rounds += 1;
        }
        self.touch(cb);
        Ok(w)
    }

    fn touch(&self, cb: &Codebook) {
        cb.last_used
            .store(self.clock.fetch_add(1, Relaxed) + 1, Relaxed);
    }

    /// Heap bytes of the leverage state held now, over all codebooks (as published).
    pub fn resident_state_bytes(&self) -> u64 {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values().map(|cb| state_bytes(&cb.read())).sum()
    }

    fn enforce_memory_budget(&self, keep: &str) {
        let budget = self.limits.memory_budget_bytes;
        if budget == 0 {
            return;
        }
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        let mut total = 0;
        let mut resident: Vec<(u64, u64, &Arc<Codebook>)> = Vec::new();
        for cb in map.values() {
            let bytes = state_bytes(&cb.read());
            total += bytes;
            if cb.name != keep && bytes > 0 {
                resident.push((cb.last_used.load(Relaxed), bytes, cb));
            }
        }
        resident.sort_by_key(|r| r.0);
        for (_, bytes, cb) in resident {
            if total <= budget {
                break;
            }
            // Codebooks busy in a write are not dropped; readers keep the snapshot they hold.
            if let Some(mut w) = cb.try_write() {
                w.unload();
                total = total.saturating_sub(bytes);
                tracing::debug!(codebook.name = %cb.name, freed_bytes = bytes, "dropped a cold codebook's leverage state");
            }
        }
    }

    /// Heap bytes each codebook's in-memory state holds, for `/metrics`.
    pub fn memory(&self) -> Vec<MemoryView> {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values()
            .map(|cb| {
                let snapshot = cb.read();
                let (fingerprint_bytes, engine_bytes) = snapshot
                    .scores
                    .as_ref()
                    .map_or((0, 0), |s| s.memory_bytes());
                MemoryView {
                    name: cb.name.clone(),
                    fingerprint_bytes: fingerprint_bytes as u64,
                    engine_bytes: engine_bytes as u64,
                    projection_bytes: snapshot.projection_bytes,
                }
            })
            .collect()
    }
}

/// Heap bytes of a snapshot's leverage state (0 when its fingerprints are not in memory).
fn state_bytes(s: &Snapshot) -> u64 {
    s.scores.as_ref().map_or(0, |v| {
        let (fingerprints, engine) = v.memory_bytes();
        (fingerprints + engine) as u64
    })
}
