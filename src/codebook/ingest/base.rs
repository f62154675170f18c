//! `PUT .../base`: the base checkpoint (the source model `ties` merges from), a raw
//! safetensors body, or a checkpoint directory's `checkpoint` and `file` parts (`files`). A
//! new base replaces an earlier one (whose references it releases in the same commit) and
//! must match the schema, or fixes it.

use std::sync::Arc;

use super::files::Received;
use super::schema::check_or_fix;
use super::ChunkSink;
use crate::codebook::chunks::load_json_chunk;
use crate::codebook::metadata::{release, Change};
use crate::codebook::records::{json, Manifest};
use crate::codebook::{Codebook, Result, Service};

/// `PUT .../base`. Replaces an earlier base; must match the schema.
pub struct BaseUpload {
    svc: Arc<Service>,
    cb: Arc<Codebook>,
    /// The parts received (for a raw body: one unnamed checkpoint).
    pub files: Received,
}

impl BaseUpload {
    /// A base upload of parts (`files`).
    pub fn parts(svc: &Arc<Service>, name: &str) -> Result<BaseUpload> {
        let cb = svc.codebook_to_upload(name)?;
        let schema = cb.read().schema.clone();
        Ok(BaseUpload {
            svc: svc.clone(),
            files: Received::new(svc.clone(), schema),
            cb,
        })
    }

    /// A base upload of one raw safetensors body (`feed`).
    pub fn new(svc: &Arc<Service>, name: &str) -> Result<BaseUpload> {
        let mut up = BaseUpload::parts(svc, name)?;
        up.files.checkpoint_start(None)?;
        Ok(up)
    }

    pub fn feed(&mut self, data: &[u8]) -> Result<()> {
        self.files.checkpoint_data(data)
    }

    /// A small part: the base takes none.
    pub fn part(&mut self, name: &str) -> Result<()> {
        Err(crate::codebook::Error::InvalidUpload(format!(
            "a base upload takes only `checkpoint` and `file` parts, not `{name}`"
        )))
    }

    /// Returns whether this codebook had no base before, the base's size in bytes, and the
    /// bytes of chunks it stored for the first time.
    pub fn finish(mut self) -> Result<(bool, u64, u64)> {
        if self.files.in_checkpoint() {
            self.files.checkpoint_end()?;
        }
        let (manifest, mut sink) = self.files.finish()?;
        // Durable before the lock, as for an entry (`EntryUpload::finish`).
        sink.publish()?;
        let (svc, cb) = (&self.svc, &self.cb);
        let (created, new_bytes) = svc.retry_stale(|| commit(svc, cb, &manifest, &mut sink))?;
        sink.read_back();
        Ok((created, manifest.logical_bytes(), new_bytes))
    }
}

/// Commits `manifest` as the codebook's base under its lock, releasing the previous one's
/// references: whether it had none before, and the bytes stored for the first time.
fn commit(
    svc: &Service,
    cb: &Codebook,
    manifest: &Manifest,
    sink: &mut ChunkSink,
) -> Result<(bool, u64)> {
    let mut state = svc.writer(cb)?;
    let schema = check_or_fix(state.schema.as_deref(), manifest, sink)?;
    let manifest_id = sink.put_chunk(&json(manifest))?;
    let mut record = state.record.clone();
    let mut change = Change::default();
    if let Some(fix) = &schema {
        fix.record(&mut record, &mut change.refs);
    }
    sink.reference(&mut change.refs, &manifest.chunk_set(manifest_id));
    let created = record.base.is_none();
    if let Some(old) = record.base {
        let old_manifest: Manifest = load_json_chunk(svc.chunks(), &old, "manifest")?;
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
    Ok((created, new_bytes))
}
