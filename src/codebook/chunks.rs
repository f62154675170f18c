//! Chunk lifetime: reference counts in the metadata, pins in memory, and the commit that
//! changes both sides at once.
//!
//! A chunk is kept while a reference count (per codebook and over all of them, kept by the
//! `metadata` engine) or a pin (an upload writing it, a download or merge reading it) holds it.
//! The last one to let go deletes the chunk: the [`Freed`] of [`Service::commit`] for a count
//! that drops to zero, [`Pins`]'s drop for a pin. What a crash left unreferenced is swept at
//! open ([`Service::sweep`]).
//!
//! A metadata that several servers share keeps chunks longer, since pins are this server's
//! alone: a chunk no reference holds is deleted by the sweep after a grace period, and an
//! upload leases its chunks before it writes them ([`Service::lease`]; see `replica` and
//! `crate::pg`). Pins then only keep this server's sweep off what it reads.

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;

use bytes::Bytes;

use super::metadata::Change;
use super::records::*;
use super::{Error, Result, Service};
use crate::safetensors::{parse_header, Limits};
use crate::store::{Check, ChunkId, ChunkReader, ChunkStore, StoreError};

/// Loads and parses a JSON chunk (manifests, schemas).
pub(crate) fn load_json_chunk<T: serde::de::DeserializeOwned>(
    chunks: &dyn ChunkStore,
    id: &ChunkId,
    what: &str,
) -> Result<T> {
    let bytes = chunks.get(id)?;
    parse(what, &bytes)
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
    /// Takes over the pins `other` holds.
    pub fn absorb(&mut self, mut other: Pins) {
        self.ids.append(&mut other.ids);
    }
}

impl Drop for Pins {
    fn drop(&mut self) {
        let ids = std::mem::take(&mut self.ids);
        self.svc.unpin(&ids);
    }
}

impl Service {
    pub fn pins(self: &Arc<Self>) -> Pins {
        Pins {
            svc: self.clone(),
            ids: Vec::new(),
        }
    }

    /// The manifest of stored checkpoint `id` with a pin on every chunk it names, read from a
    /// snapshot that may be out of date: None when the checkpoint was released meanwhile (read
    /// again from a newer snapshot). Pinned first, then checked still `held` by the codebook's
    /// newest snapshot, so that whoever releases it later finds the pins: a release publishes
    /// its snapshot before it deletes, and deletes only what is not pinned. The check is in
    /// memory, so reads make no query of the metadata's engine of their own.
    pub(crate) fn pinned_manifest(
        self: &Arc<Self>,
        id: ChunkId,
        held: impl Fn() -> bool,
    ) -> Result<Option<(Manifest, Pins)>> {
        let mut pins = self.pins();
        pins.add(id);
        if !held() {
            return Ok(None);
        }
        let manifest: Manifest = load_json_chunk(self.chunks(), &id, "manifest")?;
        pins.extend(&manifest.chunk_set(id));
        // Whoever holds the manifest holds every chunk it names, and they are pinned now.
        if !held() {
            return Ok(None);
        }
        Ok(Some((manifest, pins)))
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
                // Written by an upload that never committed, or released while a reader held
                // it (a shared metadata's sweep deletes those after their grace).
                if self.metadata.shared().is_none() {
                    self.remove_unreferenced(id);
                }
            }
        }
    }

    /// Deletes chunk `id` unless the metadata still references it (metadata that cannot be
    /// read keeps it too: the next start sweeps what is left). Called with the pins' lock held
    /// and `id` unpinned, so no upload can be writing it meanwhile.
    fn remove_unreferenced(&self, id: &ChunkId) {
        if matches!(self.metadata.referenced(id), Ok(false)) {
            if let Err(e) = self.chunks.remove(id) {
                tracing::warn!(chunk = %id, error = %e, "could not remove an unreferenced chunk; the next start sweeps it");
            }
        }
    }

    /// A whole chunk, checked unless checked recently (`store::RecentlyVerified`), without
    /// copying it.
    pub(crate) fn verified_chunk(&self, id: &ChunkId) -> std::result::Result<Bytes, StoreError> {
        ChunkReader::open(self.chunks(), id, Check::Recent(&self.recent))?.whole()
    }

    /// The `__metadata__` of a stored checkpoint's header (empty when it has none), or None
    /// when the header is over `max_header_bytes` (it is then not read). The header passed the
    /// upload's checks, so no other limit applies here.
    pub(crate) fn file_metadata(
        &self,
        m: &Manifest,
        max_header_bytes: u64,
    ) -> Result<Option<BTreeMap<String, String>>> {
        if m.header_bytes > max_header_bytes {
            return Ok(None);
        }
        let raw = self.verified_chunk(&m.header)?;
        let limits = Limits {
            max_header_bytes,
            max_tensors: usize::MAX,
        };
        let header = parse_header(&raw, &limits)
            .map_err(|e| Error::Internal(format!("a stored header no longer parses: {e}")))?;
        Ok(Some(header.metadata.unwrap_or_default()))
    }

    /// Err(Full) unless writing `bytes` more leaves `min_free_bytes` free (see
    /// [`super::Limits`]). Called before every chunk write and before every commit that adds
    /// data; deletes skip it (they free space).
    pub(crate) fn ensure_room(&self, bytes: u64) -> Result<()> {
        let Some(free) = self.chunks.available_bytes()? else {
            return Ok(());
        };
        self.check_free(free, bytes)
    }

    /// [`Service::ensure_room`] for chunk `id` of `bytes`, unless the store has it already.
    /// Asks the store whether it has it only when the store has a free-space bound: for an
    /// object store that question is a request of its own, and its answer would change nothing.
    pub(crate) fn ensure_room_for(&self, id: &ChunkId, bytes: u64) -> Result<()> {
        let Some(free) = self.chunks.available_bytes()? else {
            return Ok(());
        };
        if self.chunks.contains(id)? {
            return Ok(());
        }
        self.check_free(free, bytes)
    }

    fn check_free(&self, free: u64, bytes: u64) -> Result<()> {
        let need = bytes.saturating_add(self.limits.min_free_bytes);
        if free < need {
            return Err(Error::StorageFull(format!(
                "the disk is full: {free} bytes free, a write of {bytes} needs {need} (--min-free-bytes = {})",
                self.limits.min_free_bytes
            )));
        }
        Ok(())
    }

    /// Leases chunk `id` of `bytes` for an upload that is about to write it or find it stored,
    /// when the metadata is shared (see `Shared::lease`).
    pub(crate) fn lease(&self, id: &ChunkId, bytes: u64) -> Result<()> {
        match self.metadata.shared() {
            Some(shared) => shared.lease(id, bytes),
            None => Ok(()),
        }
    }

    /// Ends the leases an upload took (see [`Service::lease`]) as it ends; a failure leaves
    /// them to run out by their time.
    pub(crate) fn end_leases(&self, ids: &[ChunkId]) {
        let Some(shared) = self.metadata.shared() else {
            return;
        };
        if ids.is_empty() {
            return;
        }
        if let Err(e) = shared.end_leases(ids) {
            tracing::warn!(error = %e, "could not end an upload's leases; they run out by their time");
        }
    }

    /// Mark-and-sweep over the chunk store: deletes every chunk that no reference count
    /// names. Run at open, when no pins exist. A shared metadata's chunks are swept by their
    /// rows instead (other servers may be writing chunks their rows lease).
    pub(super) fn sweep(&self) -> Result<usize> {
        if self.metadata.shared().is_some() {
            return self.sweep_shared();
        }
        let referenced: HashSet<ChunkId> = self.metadata.referenced_chunks()?.into_iter().collect();
        let mut n = 0;
        for id in self.chunks.list()? {
            if !referenced.contains(&id) {
                self.chunks.remove(&id)?;
                n += 1;
            }
        }
        Ok(n)
    }

    /// Commits `change` with `record` as the codebook's new record (see
    /// `Metadata::commit`). Returns the bytes of chunks that became referenced for the first
    /// time, and the chunks whose last reference went: they are deleted when the [`Freed`] is
    /// dropped, which callers do after letting go of the codebook's lock (deleting a
    /// checkpoint's chunks takes tens of milliseconds).
    pub(crate) fn commit(
        &self,
        record: &mut CodebookRecord,
        change: Change,
    ) -> Result<(u64, Freed<'_>)> {
        let done = self.metadata.commit(record, change)?;
        Ok((done.new_bytes, self.freed(done.freed)))
    }

    /// The chunks of a commit to delete once the caller lets go of its locks.
    pub(crate) fn freed(&self, ids: Vec<ChunkId>) -> Freed<'_> {
        Freed { svc: self, ids }
    }
}

/// Chunks a commit left without a reference, deleted on drop unless something holds them by
/// then: a pin, or a reference a later commit added (another upload of the same bytes). Both
/// are checked under the pins' lock, which an upload takes to pin a chunk before it writes one,
/// so a file written meanwhile is never deleted. The lock is taken per chunk, so a reader
/// pinning meanwhile waits for one file's deletion at most.
pub(crate) struct Freed<'a> {
    svc: &'a Service,
    ids: Vec<ChunkId>,
}

impl Drop for Freed<'_> {
    fn drop(&mut self) {
        if let Some(shared) = self.svc.metadata.shared() {
            // Kept for the grace period; with none, swept now.
            if !self.ids.is_empty() && shared.grace().is_zero() {
                if let Err(e) = self.svc.sweep_shared() {
                    tracing::warn!(error = %e, "the chunk sweep failed; it runs again soon");
                }
            }
            return;
        }
        for id in &self.ids {
            let pins = self.svc.pins.lock().unwrap_or_else(|p| p.into_inner());
            if !pins.contains_key(id) {
                self.svc.remove_unreferenced(id);
            }
        }
    }
}
