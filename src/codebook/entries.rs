//! A codebook's entries once stored: list (paged by seq), get, the stored fingerprint, delete.
//! Uploads are in `ingest`, downloads in `download`.

use serde::Serialize;

use super::metadata::Change;
use super::records::EntryRecord;
use super::{Codebook, Result, Service};

#[derive(Clone, Debug, Serialize)]
pub struct EntryView {
    pub seq: u64,
    pub created_at: String,
    pub metadata: serde_json::Value,
    pub logical_bytes: u64,
    pub pinned: bool,
}

impl EntryView {
    pub(crate) fn of(r: &EntryRecord) -> EntryView {
        EntryView {
            seq: r.seq,
            created_at: r.created_at.clone(),
            metadata: r.metadata.clone(),
            logical_bytes: r.logical_bytes,
            pinned: r.pinned,
        }
    }
}

impl Service {
    /// Up to `limit` entries with a seq above `after`, and the seq to continue after when more
    /// follow.
    pub fn list_entries(
        &self,
        name: &str,
        after: u64,
        limit: usize,
    ) -> Result<(Vec<EntryView>, Option<u64>)> {
        let snapshot = self.codebook(name)?.read();
        let mut out: Vec<EntryView> = snapshot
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
        self.codebook(name)?.read().entry(seq).map(EntryView::of)
    }

    pub fn fingerprint(&self, name: &str, seq: u64) -> Result<Vec<f32>> {
        let snapshot = self.read_resident(&*self.codebook(name)?)?;
        snapshot.entry(seq)?;
        Ok(snapshot
            .scores()?
            .fingerprint(seq)
            .map(<[f32]>::to_vec)
            .unwrap_or_default())
    }

    /// Pins or unpins entry `seq` (a pinned entry is never evicted); the entry as it is now.
    pub fn set_pinned(&self, name: &str, seq: u64, pinned: bool) -> Result<EntryView> {
        let cb = self.codebook(name)?;
        self.retry_stale(|| self.set_pinned_of(&cb, seq, pinned))
    }

    fn set_pinned_of(&self, cb: &Codebook, seq: u64, pinned: bool) -> Result<EntryView> {
        // The fingerprints are not needed: a codebook whose were dropped is not reloaded.
        let mut state = self.writer(cb)?;
        let mut entry = state.entry(seq)?.clone();
        if entry.pinned == pinned {
            return Ok(EntryView::of(&entry));
        }
        entry.pinned = pinned;
        let change = Change {
            updated: vec![entry.clone()],
            ..Change::default()
        };
        let mut record = state.record.clone();
        let committed = self.commit(&mut record, change);
        state.note_failed(&committed);
        committed?;
        state.record = record;
        let view = EntryView::of(&entry);
        state.add(entry);
        Ok(view)
    }

    pub fn delete_entry(&self, name: &str, seq: u64) -> Result<()> {
        let cb = self.codebook(name)?;
        self.retry_stale(|| self.delete_entry_of(&cb, seq))
    }

    fn delete_entry_of(&self, cb: &Codebook, seq: u64) -> Result<()> {
        let mut state = self.write_resident(cb)?;
        let entry = state.entry(seq)?.clone();
        let mut change = Change::default();
        change.remove(&entry);
        let mut record = state.record.clone();
        let committed = self.commit(&mut record, change);
        state.note_failed(&committed);
        let (_, freed) = committed?;
        state.record = record;
        state.forget(seq);
        drop(state);
        drop(freed);
        Ok(())
    }
}
