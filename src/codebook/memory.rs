//! The memory budget of the leverage state (`--memory-budget-bytes`): which codebooks keep
//! their fingerprints and engines in memory, the lock that reloads them, and the figures
//! `/metrics` reports.
//!
//! The least recently used codebooks lose their state when the budget is exceeded
//! ([`super::state::State::unload`]); [`Service::lock_resident`] reloads it from the index on
//! next use.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::{Arc, MutexGuard};

use super::state::State;
use super::{Codebook, Result, Service};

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
    /// Locks a codebook with its leverage state in memory (reloading it if it was dropped), after
    /// dropping other codebooks' state if the memory budget is exceeded.
    pub(crate) fn lock_resident<'a>(&self, cb: &'a Codebook) -> Result<MutexGuard<'a, State>> {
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
}
