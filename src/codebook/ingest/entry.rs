//! `POST .../entries`: one entry upload. The multipart parts arrive in any order (`part`,
//! `checkpoint_*`); [`EntryUpload::finish`] then, under the codebook's lock, makes the
//! fingerprint, completes a delta upload from its parent, checks the schema, answers a repeated
//! idempotency key with the entry it made, and commits the entry (record, fingerprint,
//! references, key) with the evictions it causes, in one commit.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Serialize;

use super::files::Received;
use super::parts::{self, FingerprintPart, Parent};
use super::schema::{check_or_fix, SchemaFix};
use super::{ChunkSink, References};
use crate::codebook::chunks::{load_json_chunk, Freed};
use crate::codebook::config::Eviction;
use crate::codebook::metadata::{Added, Change, Metadata};
use crate::codebook::records::*;
use crate::codebook::snapshot::Snapshot;
use crate::codebook::state::State;
use crate::codebook::{time, Codebook, EntryView, Error, Result, Service};
use crate::safetensors::build_header;
use crate::store::ChunkId;

#[derive(Debug, Clone, Serialize)]
pub struct UploadResult {
    #[serde(flatten)]
    pub entry: EntryView,
    pub stored_bytes: u64,
    pub evicted: Vec<u64>,
}

/// One `POST .../entries`: parts arrive in any order; `finish` validates and commits.
pub struct EntryUpload {
    svc: Arc<Service>,
    cb: Arc<Codebook>,
    /// The checkpoint and file parts (`files`).
    pub files: Received,
    vector: Option<FingerprintPart>,
    metadata: Option<serde_json::Value>,
    parent: Option<Parent>,
    key: Option<String>,
}

/// An entry ready to commit: its record and fingerprint, the ops and reference changes that
/// store it, the codebook's record after it, and the schema it fixes (the first checkpoint).
struct NewEntry {
    entry: EntryRecord,
    z: Vec<f32>,
    /// The entry's commit: it added, with the references it takes (evictions join it).
    change: Change,
    record: CodebookRecord,
    schema: Option<SchemaFix>,
}

impl EntryUpload {
    pub fn new(svc: &Arc<Service>, name: &str) -> Result<EntryUpload> {
        let cb = svc.codebook_to_upload(name)?;
        let snapshot = cb.read();
        let schema = snapshot.schema.clone();
        let against = references(svc, &snapshot);
        Ok(EntryUpload {
            svc: svc.clone(),
            files: Received::new(svc.clone(), schema).against(against),
            cb,
            vector: None,
            metadata: None,
            parent: None,
            key: None,
        })
    }

    fn dup(&self, part: &str) -> Error {
        Error::InvalidUpload(format!(
            "the `{part}` part appears twice; send each part once"
        ))
    }

    /// A small part (everything but the checkpoint), whole.
    pub fn part(&mut self, name: &str, binary: bool, bytes: &[u8]) -> Result<()> {
        match name {
            "fingerprint" | "features" => {
                if self.vector.is_some() {
                    return Err(Error::InvalidUpload(
                        "send one of `fingerprint` or `features`, once".into(),
                    ));
                }
                self.vector = Some(parts::vector(name, bytes, binary)?);
            }
            "metadata" if self.metadata.is_some() => return Err(self.dup(name)),
            "metadata" => {
                self.metadata = Some(parts::metadata(bytes, self.svc.limits.max_metadata_bytes)?)
            }
            "parent" if self.parent.is_some() => return Err(self.dup(name)),
            "parent" => self.parent = Some(parts::parent(bytes)?),
            "key" if self.key.is_some() => return Err(self.dup(name)),
            "key" => self.key = Some(parts::key(bytes)?),
            other => {
                return Err(Error::InvalidUpload(format!(
                    "unknown part `{other}`; the parts are fingerprint or features, checkpoint, file, metadata, parent, key"
                )))
            }
        }
        Ok(())
    }

    /// Checks the upload against the codebook and commits it: `(result, true)` for a new
    /// entry, `(result, false)` when an idempotency key's earlier upload answers it.
    pub fn finish(self) -> Result<(UploadResult, bool)> {
        if self.parent.is_some() && self.files.is_directory() {
            return Err(Error::InvalidUpload(
                "a delta upload (`parent`) is one safetensors file; send a directory's files \
                 without `parent`"
                    .into(),
            ));
        }
        let (uploaded, mut sink) = self.files.finish()?;
        let vector = self.vector.ok_or_else(|| {
            Error::InvalidUpload(
                "the upload has neither a `fingerprint` nor a `features` part".into(),
            )
        })?;

        // The tensors' chunks are made durable first, outside the codebook's lock, so that
        // uploads to one codebook overlap their fsyncs; they stay pinned (and unreferenced, so
        // a crash leaves them to the sweep at open) until the commit.
        sink.publish()?;
        let ready = Ready {
            svc: &self.svc,
            cb: &self.cb,
            vector,
            uploaded,
            metadata: self.metadata.unwrap_or_else(|| serde_json::json!({})),
            parent: self.parent,
            key: self.key,
        };
        // Another server's commit to the codebook meanwhile makes ours stale: run it again on
        // the state caught up.
        let (result, fresh) = self.svc.retry_stale(|| ready.commit(&mut sink))?;
        if fresh {
            sink.read_back();
        }
        Ok((result, fresh))
    }
}

/// An upload whose parts all arrived and whose chunks are durable: what its commit needs.
struct Ready<'a> {
    svc: &'a Arc<Service>,
    cb: &'a Codebook,
    vector: FingerprintPart,
    uploaded: Manifest,
    metadata: serde_json::Value,
    parent: Option<Parent>,
    key: Option<String>,
}

impl Ready<'_> {
    /// Everything that needs the codebook's current state, under its lock (so the parent
    /// cannot vanish and seqs come out in order): `(result, true)` for a new entry.
    fn commit(&self, sink: &mut ChunkSink) -> Result<(UploadResult, bool)> {
        let (svc, name) = (self.svc, self.cb.name.as_str());
        let mut state = svc.write_resident(self.cb)?;
        let z = fingerprint(&state, name, &self.vector)?;
        let manifest = match &self.parent {
            None => self.uploaded.clone(),
            Some(p) => inherit(
                sink,
                self.uploaded.clone(),
                &parent_manifest(svc, &state, p)?,
            )?,
        };
        let schema = check_or_fix(state.schema.as_deref(), &manifest, sink)?;
        let manifest_id = sink.put_chunk(&json(&manifest))?;
        let z_bytes = f32s_to_le(&z);
        let digest = content_digest(&z_bytes, manifest_id, &self.metadata);
        if let Some(key) = &self.key {
            if let Some(entry) = replayed(svc.metadata(), &state, name, key, &digest)? {
                let (stored_bytes, evicted) = (0, Vec::new());
                let replay = UploadResult {
                    entry,
                    stored_bytes,
                    evicted,
                };
                return Ok((replay, false));
            }
        }

        let seq = state.record.next_seq;
        let entry = EntryRecord {
            seq,
            created_at: time::now_rfc3339(),
            metadata: self.metadata.clone(),
            logical_bytes: manifest.logical_bytes(),
            manifest: manifest_id,
            chunks: manifest.chunk_set(manifest_id),
            key: self.key.clone(),
            pinned: false,
        };
        let mut change = Change::default();
        sink.reference(&mut change.refs, &entry.chunks);
        let mut record = state.record.clone();
        record.next_seq = seq + 1;
        if let Some(fix) = &schema {
            fix.record(&mut record, &mut change.refs);
        }
        change.added.push(Added {
            entry: entry.clone(),
            fingerprint: z.clone(),
            digest: Some(digest),
        });
        let new = NewEntry {
            entry,
            z,
            change,
            record,
            schema,
        };
        let (result, freed) = new.commit(&mut state, sink)?;
        // Published as the lock goes; the evicted entries' files are deleted after it.
        drop(state);
        drop(freed);
        Ok((result, true))
    }
}

impl NewEntry {
    /// Commits the entry with the evictions it causes (decided with it counted), then applies
    /// the commit to the codebook's state.
    fn commit<'s>(
        mut self,
        state: &mut State,
        sink: &'s mut ChunkSink,
    ) -> Result<(UploadResult, Freed<'s>)> {
        let seq = self.entry.seq;
        // Whatever fails from here on takes the new score out again (one rollback for every
        // path).
        state.scores.insert(seq, &self.z)?;
        let evicted = evict(state, seq, &mut self.change);
        let committed = evicted.and_then(|evicted| {
            let (new_bytes, freed) = sink.commit(&mut self.record, self.change)?;
            Ok((evicted, new_bytes, freed))
        });
        state.note_failed(&committed);
        let (evicted, new_bytes, freed) = committed.inspect_err(|_| {
            state.scores.remove(seq);
        })?;
        state.record = self.record;
        if let Some(fix) = self.schema {
            fix.apply(state);
        }
        for v in &evicted {
            state.forget(*v);
        }
        let view = EntryView::of(&self.entry);
        state.add(self.entry);
        let result = UploadResult {
            entry: view,
            stored_bytes: new_bytes,
            evicted,
        };
        Ok((result, freed))
    }
}

/// The entry's fingerprint: the one sent, or the features projected by the codebook; of the
/// codebook's `fingerprint_dim`.
fn fingerprint(state: &State, name: &str, vector: &FingerprintPart) -> Result<Vec<f32>> {
    let z = match vector {
        FingerprintPart::Fingerprint(z) => z.clone(),
        FingerprintPart::Features(f) => match &state.projection {
            Some(p) => p.project(f).map_err(|e| Error::InvalidFingerprint(e.to_string()))?,
            None => {
                return Err(Error::InvalidUpload(format!(
                    "codebook `{name}` has no feature_dim, so it cannot project features; send a `fingerprint` part instead"
                )))
            }
        },
    };
    let dim = state.record.config.fingerprint_dim;
    if z.len() != dim {
        return Err(Error::InvalidFingerprint(format!(
            "the fingerprint has {} values; codebook `{name}` expects fingerprint_dim = {dim}",
            z.len(),
        )));
    }
    Ok(z)
}

/// The stored checkpoint a delta upload inherits its missing tensors from.
fn parent_manifest(svc: &Service, state: &State, parent: &Parent) -> Result<Manifest> {
    let name = &state.record.name;
    let id = match parent {
        Parent::Base => state
            .record
            .base
            .ok_or_else(|| Error::BaseNotFound(name.to_string()))?,
        Parent::Seq(seq) => {
            let e = state.entries.get(seq).ok_or_else(|| {
                Error::InvalidUpload(format!(
                    "the parent entry {seq} does not exist in codebook `{name}`"
                ))
            })?;
            e.manifest
        }
    };
    load_json_chunk(svc.chunks(), &id, "manifest")
}

/// What an upload to the codebook of `snapshot` is stored as deltas of: its newest entry, then
/// its base (where the newest is too many deltas deep; see `sink`). None when the server does
/// not compress; a checkpoint that cannot be read now (released meanwhile) is left out.
fn references(svc: &Service, snapshot: &Snapshot) -> Option<Arc<References>> {
    if !svc.limits.compress {
        return None;
    }
    let newest = snapshot.entries.values().next_back().map(|e| e.manifest);
    let refs = newest
        .into_iter()
        .chain(snapshot.record.base)
        .filter_map(|id| {
            let manifest: Manifest = load_json_chunk(svc.chunks(), &id, "manifest").ok()?;
            let by_name = manifest.tensors.into_iter();
            Some(by_name.map(|t| (t.info.name, t.chunks)).collect())
        });
    Some(Arc::new(refs.collect()))
}

/// Completes a partial upload with the parent's tensors: the result has the parent's tensor
/// order and a freshly written header (the uploaded header describes only the uploaded part).
fn inherit(sink: &mut ChunkSink, uploaded: Manifest, parent: &Manifest) -> Result<Manifest> {
    let mut own: BTreeMap<String, StoredTensor> = uploaded
        .tensors
        .into_iter()
        .map(|t| (t.info.name.clone(), t))
        .collect();
    let mut parts = Vec::with_capacity(parent.tensors.len());
    for p in &parent.tensors {
        let t = own.remove(&p.info.name).unwrap_or_else(|| p.clone());
        // The parent's chunks become ours: pin them until the commit holds a reference.
        sink.hold(&t.chunks);
        parts.push(t);
    }
    if let Some((name, _)) = own.into_iter().next() {
        return Err(Error::SchemaMismatch(format!(
            "tensor `{name}` is not in the parent checkpoint"
        )));
    }
    // What the inherited chunks are deltas of comes with them (more than they need is harmless).
    sink.hold(&parent.deps);
    let mut deps = uploaded.deps;
    deps.extend_from_slice(&parent.deps);
    deps.sort();
    deps.dedup();
    let layout: Vec<(String, String, Vec<u64>)> = parts
        .iter()
        .map(|t| {
            (
                t.info.name.clone(),
                t.info.dtype.clone(),
                t.info.shape.clone(),
            )
        })
        .collect();
    let (prefix, infos) =
        build_header(&layout, None).map_err(|e| Error::Internal(e.to_string()))?;
    for (t, info) in parts.iter_mut().zip(infos) {
        t.info = info;
    }
    let header = sink.put_chunk(&prefix[8..])?;
    deps.extend(sink.deps_of(&[header])?);
    deps.sort();
    deps.dedup();
    Ok(Manifest {
        header,
        header_bytes: (prefix.len() - 8) as u64,
        tensors: parts,
        files: None,
        deps,
    })
}

/// What an idempotency key stands for: the fingerprint, the stored checkpoint, the metadata.
fn content_digest(z_bytes: &[u8], manifest_id: ChunkId, metadata: &serde_json::Value) -> String {
    let mut h = blake3::Hasher::new();
    h.update(z_bytes);
    h.update(manifest_id.to_hex().as_bytes());
    h.update(&json(metadata));
    h.finalize().to_hex().to_string()
}

/// The entry an earlier upload with idempotency key `key` made, when there is one: the same
/// content answers with it; other content is a conflict.
fn replayed(
    metadata: &dyn Metadata,
    state: &State,
    name: &str,
    key: &str,
    digest: &str,
) -> Result<Option<EntryView>> {
    let Some(kr) = metadata.key_use(name, key)? else {
        return Ok(None);
    };
    if kr.digest != digest {
        return Err(Error::IdempotencyConflict(format!(
            "idempotency key `{key}` was used for entry {} with other content; use a new key for a new entry",
            kr.seq
        )));
    }
    match state.entry(kr.seq) {
        Ok(entry) => Ok(Some(EntryView::of(entry))),
        // Another server committed it since this copy caught up: catch up and look again.
        Err(Error::EntryNotFound { .. }) if metadata.shared().is_some() => {
            Err(Error::Stale(format!(
                "idempotency key `{key}` names entry {}, which this server has not seen yet",
                kr.seq
            )))
        }
        Err(e) => Err(e),
    }
}

/// With the new entry `seq` counted, the entries over the codebook's capacity (the oldest, or
/// those of lowest leverage, never a pinned one), their removals added to `change`.
fn evict(state: &mut State, seq: u64, change: &mut Change) -> Result<Vec<u64>> {
    let Some(cap) = state.record.config.capacity else {
        return Ok(Vec::new());
    };
    let over = (state.entries.len() as u64 + 1).saturating_sub(cap) as usize;
    if over == 0 {
        return Ok(Vec::new());
    }
    // Sorted, since the entries are: the eviction choice asks for every row of a large
    // codebook, where a map lookup per row would cost more than the scores' pass.
    let pinned: Vec<u64> = state
        .entries
        .values()
        .filter(|e| e.pinned)
        .map(|e| e.seq)
        .collect();
    let pinned_count = pinned.len();
    if state.entries.len() - pinned_count < over {
        return Err(Error::CapacityPinned(format!(
            "codebook `{}` is at its capacity of {cap} and {pinned_count} of its {} entries are pinned, \
             so none can be evicted to make room; unpin one (PATCH \
             /v1/codebooks/{}/entries/{{seq}} with {{\"pinned\": false}}) or delete one",
            state.record.name,
            state.entries.len(),
            state.record.name
        )));
    }
    let entries = &state.entries;
    let victims: Vec<u64> = match state.record.config.eviction {
        Eviction::Oldest => {
            let unpinned = entries.values().filter(|e| !e.pinned);
            unpinned.take(over).map(|e| e.seq).collect()
        }
        Eviction::LowestLeverage => {
            let keep = |s: u64| s == seq || pinned.binary_search(&s).is_ok();
            state.scores.lowest(over, keep)?
        }
    };
    for victim in &victims {
        change.remove(&state.entries[victim]);
    }
    Ok(victims)
}
