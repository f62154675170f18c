//! `PUT .../base`: the base checkpoint (the source model `ties` merges from), a raw
//! safetensors body. A new base replaces an earlier one (whose references it releases in the
//! same commit) and must match the schema, or fixes it.

use std::sync::Arc;

use super::schema::check_or_fix;
use super::CheckpointIngest;
use crate::codebook::chunks::load_json_chunk;
use crate::codebook::metadata::{release, Change};
use crate::codebook::records::{json, Manifest};
use crate::codebook::{Codebook, Result, Service};

/// `PUT .../base`: a raw safetensors body. Replaces an earlier base; must match the schema.
pub struct BaseUpload {
    svc: Arc<Service>,
    cb: Arc<Codebook>,
    ingest: CheckpointIngest,
}

impl BaseUpload {
    pub fn new(svc: &Arc<Service>, name: &str) -> Result<BaseUpload> {
        let cb = svc.codebook(name)?;
        let schema = cb.read().schema.clone();
        Ok(BaseUpload {
            svc: svc.clone(),
            ingest: CheckpointIngest::new(svc.clone(), schema),
            cb,
        })
    }

    pub fn feed(&mut self, data: &[u8]) -> Result<()> {
        self.ingest.feed(data)
    }

    /// Returns whether this codebook had no base before, the base's size in bytes, and the
    /// bytes of chunks it stored for the first time.
    pub fn finish(self) -> Result<(bool, u64, u64)> {
        let (manifest, mut sink) = self.ingest.finish()?;
        // Durable before the lock, as for an entry (`EntryUpload::finish`).
        sink.publish()?;
        let mut state = self.svc.writer(&self.cb)?;
        let schema = check_or_fix(state.schema.as_deref(), &manifest, &mut sink)?;
        let manifest_id = sink.put_chunk(&json(&manifest))?;
        let mut record = state.record.clone();
        let mut change = Change::default();
        if let Some(fix) = &schema {
            fix.record(&mut record, &mut change.refs);
        }
        sink.reference(&mut change.refs, &manifest.chunk_set(manifest_id));
        // Release the previous base's references.
        let created = record.base.is_none();
        if let Some(old) = record.base {
            let old_manifest: Manifest = load_json_chunk(self.svc.chunks(), &old, "manifest")?;
            release(&mut change.refs, &old_manifest.chunk_set(old));
        }
        record.base = Some(manifest_id);
        record.base_logical_bytes = manifest.logical_bytes();
        let committed = sink.commit(&mut record, change);
        state.note_failed(&committed);
        let (new_bytes, freed) = committed?;
        state.record = record;
        if let Some(fix) = schema {
            fix.apply(&mut state);
        }
        drop(state);
        drop(freed);
        sink.read_back();
        Ok((created, manifest.logical_bytes(), new_bytes))
    }
}
