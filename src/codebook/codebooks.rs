//! Codebooks as a whole: names, create (idempotent for the same resolved config), list, get,
//! delete, and the view the API answers with.

use std::sync::Arc;

use serde::Serialize;

use super::metadata::Change;
use super::records::*;
use super::snapshot::Snapshot;
use super::state::State;
use super::{config, time, Codebook, Error, Result, Service};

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
    /// Bytes its distinct chunks take in the store (compressed ones as stored).
    pub stored_bytes: u64,
    /// `logical_bytes - stored_bytes` (0 if the chunks take more): what deduplication and
    /// compression save.
    pub saved_bytes: u64,
    /// `logical_bytes / stored_bytes`; None when nothing is stored.
    pub compression_ratio: Option<f64>,
    /// The newest entry's `created_at` (RFC 3339 strings of one format sort as times); None
    /// when the codebook has no entries.
    pub last_upload_at: Option<String>,
    /// The base checkpoint's bytes as served (part of `logical_bytes`); None without a base.
    pub base_bytes: Option<u64>,
}

impl CodebookView {
    fn of(state: &Snapshot) -> CodebookView {
        let logical = state.entries.values().map(|e| e.logical_bytes).sum::<u64>()
            + state.record.base_logical_bytes;
        let stored = state.record.stored_bytes;
        CodebookView {
            name: state.record.name.clone(),
            config: state.record.config.clone(),
            stats: Stats {
                entries: state.entries.len() as u64,
                logical_bytes: logical,
                stored_bytes: stored,
                saved_bytes: logical.saturating_sub(stored),
                compression_ratio: (stored > 0).then(|| logical as f64 / stored as f64),
                last_upload_at: state.entries.values().map(|e| &e.created_at).max().cloned(),
                base_bytes: state.record.base.map(|_| state.record.base_logical_bytes),
            },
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

impl Service {
    /// Codebook `name`, current with the metadata (see `replica` for a shared one).
    pub fn codebook(&self, name: &str) -> Result<Arc<Codebook>> {
        validate_name(name)?;
        let known = self
            .codebooks
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(name)
            .cloned();
        self.current(name, known)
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
        // Another server may create it meanwhile: its commit then refuses ours as stale, and
        // the next round finds it.
        self.retry_stale(|| self.create_once(name, &config))
    }

    fn create_once(
        &self,
        name: &str,
        config: &config::CodebookConfig,
    ) -> Result<(CodebookView, bool)> {
        let _naming = self.naming.lock().unwrap_or_else(|p| p.into_inner());
        let existing = match self.codebook(name) {
            Ok(cb) => Some(cb),
            Err(Error::CodebookNotFound(_)) => None,
            Err(e) => return Err(e),
        };
        if let Some(cb) = existing.or_else(|| self.known(name)) {
            let state = cb.read();
            if state.record.config == *config {
                return Ok((CodebookView::of(&state), false));
            }
            return Err(Error::ConfigConflict(format!(
                "codebook `{name}` already exists with a different config; delete it first or use another name (existing: {})",
                serde_json::to_string(&state.record.config).unwrap_or_default()
            )));
        }
        // Build the projection first: a gaussian over the memory cap is refused before anything is stored.
        let mut record = CodebookRecord {
            name: name.to_string(),
            config: config.clone(),
            created_at: time::now_rfc3339(),
            next_seq: 1,
            schema: None,
            base: None,
            base_logical_bytes: 0,
            stored_bytes: 0,
            version: None,
        };
        let probe = State::new(record.clone(), None, &self.limits)?;
        self.ensure_room(0)?;
        self.metadata.commit(&mut record, Change::default())?;
        let state = State { record, ..probe };
        let cb = self.insert_new(Codebook::new(state));
        Ok((CodebookView::of(&cb.read()), true))
    }

    /// Codebook `name` as this server holds it in memory, if it does.
    pub(super) fn known(&self, name: &str) -> Option<Arc<Codebook>> {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.get(name).cloned()
    }

    /// Puts a codebook just created (by a commit under the naming lock) into the map; a copy
    /// that a read loaded from a shared metadata meanwhile, of the same commit, is kept instead.
    pub(super) fn insert_new(&self, cb: Arc<Codebook>) -> Arc<Codebook> {
        let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
        map.entry(cb.name.clone()).or_insert(cb).clone()
    }

    /// Every codebook (current with the metadata, for a shared one).
    pub fn list_codebooks(&self) -> Result<Vec<CodebookView>> {
        self.sync_codebooks()?;
        Ok(self.known_codebooks())
    }

    /// The codebooks this server holds in memory, as they are (for its metrics).
    pub fn known_codebooks(&self) -> Vec<CodebookView> {
        let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
        map.values()
            .map(|cb| CodebookView::of(&cb.read()))
            .collect()
    }

    pub fn get_codebook(&self, name: &str) -> Result<CodebookView> {
        Ok(CodebookView::of(&self.codebook(name)?.read()))
    }

    /// Deletes a codebook's records and releases every reference it holds, in one commit.
    pub fn delete_codebook(&self, name: &str) -> Result<()> {
        let _naming = self.naming.lock().unwrap_or_else(|p| p.into_inner());
        // Current first: another server may have created it, or deleted it.
        self.codebook(name)?;
        let cb = self
            .known(name)
            .ok_or_else(|| Error::CodebookNotFound(name.to_string()))?;
        let remove = || {
            let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
            map.remove(name);
        };
        let mut writer = match self.writer(&cb) {
            Ok(w) => w,
            // The metadata has it no more: an earlier delete whose answer was lost happened.
            Err(Error::CodebookNotFound(_)) => {
                remove();
                return Ok(());
            }
            Err(e) => return Err(e),
        };
        let deleted = self.metadata.delete_codebook(name);
        writer.note_failed(&deleted);
        let freed = self.freed(deleted?.freed);
        // Published empty: nothing it held is vouched for any more.
        writer.clear();
        drop(writer);
        remove();
        drop(freed);
        Ok(())
    }
}
