//! Uploads: entries (multipart parts, in any order) and the base checkpoint (a raw body).
//!
//! The checkpoint arrives in pieces and goes straight through the safetensors stream reader
//! into [`ChunkSink`], which cuts every tensor into chunks of at most [`CHUNK_BYTES`], checks
//! float tensors for NaN/inf, and writes each chunk on a thread of its own while the next one
//! arrives (one chunk in flight at most). Only [`EntryUpload::finish`] touches the index, in one
//! commit, once every chunk is durable; until then the chunks are held by pins, so an upload
//! that fails or is cut off leaves nothing a reader sees and nothing kept.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Serialize;

use super::config::Eviction;
use super::records::*;
use super::{
    add_refs, json, load_json_chunk, time, Codebook, EntryView, Error, Pins, RefDeltas, Result,
    Service, CHUNK_BYTES,
};
use crate::math::dtype::{first_non_finite, FloatDtype};
use crate::math::select::top_leverage;
use crate::safetensors::{
    build_header, Header, SafetensorsError, StreamReader, TensorInfo, TensorSink,
};
use crate::store::{Check, ChunkId, ChunkReader, Op, Staged, StoreError, WRITE_ALIGN};

/// The chunk being filled, kept at a [`WRITE_ALIGN`]ed address so that the chunk store can
/// write it as it is (direct I/O) rather than copy it first.
#[derive(Default)]
struct ChunkBuf {
    /// Padding up to the aligned address, then the chunk's bytes; allocated once, at first use,
    /// with room for a whole chunk so it never moves.
    mem: Vec<u8>,
    start: usize,
}

impl ChunkBuf {
    fn bytes(&self) -> &[u8] {
        &self.mem[self.start..]
    }

    fn len(&self) -> usize {
        self.mem.len() - self.start
    }

    fn extend(&mut self, data: &[u8]) {
        if self.mem.capacity() == 0 {
            self.mem = Vec::with_capacity(CHUNK_BYTES + WRITE_ALIGN);
            let addr = self.mem.as_ptr() as usize;
            self.start = addr.next_multiple_of(WRITE_ALIGN) - addr;
            self.mem.resize(self.start, 0);
        }
        debug_assert!(self.len() + data.len() <= CHUNK_BYTES);
        self.mem.extend_from_slice(data);
    }

    fn clear(&mut self) {
        self.mem.truncate(self.start);
    }
}

/// A chunk being staged by a thread of its own, handing its buffer back when done.
type Writing = std::thread::JoinHandle<(std::result::Result<Staged, StoreError>, ChunkBuf)>;

/// Cuts tensors into chunks and writes them as they arrive.
pub struct ChunkSink {
    svc: Arc<Service>,
    schema: Option<Arc<Schema>>,
    pins: Pins,
    buf: ChunkBuf,
    /// Element offset of `buf` within the current tensor (for NaN messages).
    buf_start: u64,
    tensors: Vec<StoredTensor>,
    raw_header: Option<ChunkId>,
    raw_header_bytes: u64,
    /// The distinct chunks written or reused, with their sizes.
    chunk_sizes: BTreeMap<ChunkId, u64>,
    /// Written but not yet durable: published together before the commit.
    staged: Vec<Staged>,
    /// The chunks this upload wrote (not those the store had), once published.
    written: Vec<ChunkId>,
    /// The last chunk cut from a tensor, on its way to the store: the disk writes it while the next one is
    /// received, checked and hashed.
    writing: Option<Writing>,
    /// The buffer of the last chunk written, for the next one but one.
    spare: ChunkBuf,
    /// The typed error behind the last `SafetensorsError::Sink` this sink returned: the stream
    /// reader only carries a message, and a full disk (507) must not turn into a 422.
    failed: Option<Error>,
}

impl ChunkSink {
    pub fn new(svc: Arc<Service>, schema: Option<Arc<Schema>>) -> ChunkSink {
        let pins = svc.pins();
        ChunkSink {
            svc,
            schema,
            pins,
            buf: ChunkBuf::default(),
            buf_start: 0,
            tensors: Vec::new(),
            raw_header: None,
            raw_header_bytes: 0,
            chunk_sizes: BTreeMap::new(),
            staged: Vec::new(),
            written: Vec::new(),
            writing: None,
            spare: ChunkBuf::default(),
            failed: None,
        }
    }

    /// Keeps `e` for [`CheckpointIngest`] and hands the stream reader its message.
    fn sink_err(&mut self, e: Error) -> SafetensorsError {
        let msg = e.to_string();
        self.failed = Some(e);
        SafetensorsError::Sink(msg)
    }

    /// Writes `data` as a chunk (pinned until this upload ends) and returns its id. It becomes
    /// durable and visible at [`ChunkSink::publish`].
    pub fn put_chunk(&mut self, data: &[u8]) -> Result<ChunkId> {
        let id = ChunkId::of(data);
        self.wait_for_write()?;
        if self.claim(id, data.len())? {
            self.staged.push(self.svc.chunks().stage(&id, data)?);
        }
        Ok(id)
    }

    /// Pins chunk `id` of `len` bytes for this upload; true when it still has to be written
    /// (neither this upload nor the store has it). Call with no write in flight, so that the
    /// free-space check counts every byte written so far.
    fn claim(&mut self, id: ChunkId, len: usize) -> Result<bool> {
        if self.chunk_sizes.contains_key(&id) {
            return Ok(false);
        }
        if !self.svc.chunks().contains(&id)? {
            self.svc.ensure_room(len as u64)?;
        }
        self.pins.add(id);
        self.chunk_sizes.insert(id, len as u64);
        Ok(true)
    }

    /// Waits for the chunk in flight, if any, and keeps its buffer as the spare.
    fn wait_for_write(&mut self) -> Result<()> {
        let Some(writing) = self.writing.take() else {
            return Ok(());
        };
        let (staged, mut buf) = writing
            .join()
            .map_err(|_| Error::Internal("a chunk writer thread panicked".into()))?;
        buf.clear();
        self.spare = buf;
        self.staged.push(staged?);
        Ok(())
    }

    /// Makes every chunk written so far durable and visible: called right before the commit
    /// that references them.
    pub fn publish(&mut self) -> Result<()> {
        self.wait_for_write()?;
        let staged = std::mem::take(&mut self.staged);
        let written = staged.iter().filter(|s| s.tmp.is_some()).map(|s| s.id);
        let written: Vec<ChunkId> = written.collect();
        for id in &written {
            // A check recorded for an earlier file of the same chunk (since removed) does not
            // vouch for this one: its first read, the read-back below, hashes it.
            self.svc.recent.forget(id);
        }
        self.svc.chunks().publish(staged)?;
        self.written.extend(written);
        Ok(())
    }

    /// After the commit: reads the chunks this upload wrote back from the store, checking
    /// their hashes, on a thread of its own. Direct-I/O writes leave them out of the page
    /// cache, and the next merge usually includes the newest checkpoint: this brings them in
    /// and records the check (as any read does, see `store::RecentlyVerified`), off the
    /// upload's path. A mismatch means the disk gave back other bytes than were written: it is
    /// logged here, and every read fails the same way until the entry is deleted.
    pub fn read_back(mut self) {
        let ids = std::mem::take(&mut self.written);
        if ids.is_empty() {
            return;
        }
        let svc = self.svc.clone();
        // Best effort: without a thread the chunks are checked by their first merge instead.
        let _ = std::thread::Builder::new().spawn(move || {
            for id in ids {
                let read = ChunkReader::open(svc.chunks(), &id, Check::Recent(&svc.recent));
                match read.and_then(|r| r.whole()) {
                    // Deleted or evicted meanwhile: nothing to warm.
                    Ok(_) | Err(StoreError::MissingChunk(_)) => {}
                    Err(e) => {
                        tracing::error!(chunk = %id, error = %e, "a chunk read back after its upload failed")
                    }
                }
            }
        });
    }

    fn flush(&mut self, index: usize) -> Result<()> {
        if self.buf.len() == 0 {
            return Ok(());
        }
        let t = &self.tensors[index].info;
        if let Some(dt) = FloatDtype::from_safetensors_name(&t.dtype) {
            if let Some(i) = first_non_finite(dt, self.buf.bytes()) {
                return Err(Error::NonFinite(format!(
                    "tensor `{}` has a NaN or infinite value at element {}; checkpoints must be finite",
                    t.name,
                    self.buf_start + i as u64
                )));
            }
            self.buf_start += (self.buf.len() / dt.size()) as u64;
        }
        let id = ChunkId::of(self.buf.bytes());
        self.tensors[index].chunks.push(id);
        self.wait_for_write()?;
        if !self.claim(id, self.buf.len())? {
            self.buf.clear();
            return Ok(());
        }
        let buf = std::mem::replace(&mut self.buf, std::mem::take(&mut self.spare));
        let svc = self.svc.clone();
        let writing = std::thread::Builder::new()
            .name("chunk-writer".into())
            .spawn(move || (svc.chunks().stage(&id, buf.bytes()), buf))
            .map_err(|e| Error::Internal(format!("starting a chunk writer thread: {e}")))?;
        self.writing = Some(writing);
        Ok(())
    }
}

impl Drop for ChunkSink {
    fn drop(&mut self) {
        // Whatever was staged and not published belongs to an upload that did not commit.
        let _ = self.wait_for_write();
        let staged = std::mem::take(&mut self.staged);
        self.svc.chunks().discard(staged);
    }
}

impl TensorSink for ChunkSink {
    fn header(
        &mut self,
        header: &Header,
        raw_header: &[u8],
    ) -> std::result::Result<(), SafetensorsError> {
        if let Some(schema) = &self.schema {
            for t in &header.tensors {
                if let Err(m) = schema.check_tensor(t) {
                    return Err(self.sink_err(Error::SchemaMismatch(m)));
                }
            }
        }
        let id = self.put_chunk(raw_header).map_err(|e| self.sink_err(e))?;
        self.raw_header = Some(id);
        self.raw_header_bytes = raw_header.len() as u64;
        self.tensors = header
            .tensors
            .iter()
            .map(|t| StoredTensor {
                info: t.clone(),
                chunks: Vec::new(),
            })
            .collect();
        Ok(())
    }

    fn tensor_data(
        &mut self,
        index: usize,
        _tensor: &TensorInfo,
        mut bytes: &[u8],
    ) -> std::result::Result<(), SafetensorsError> {
        while !bytes.is_empty() {
            let room = CHUNK_BYTES - self.buf.len();
            let take = room.min(bytes.len());
            self.buf.extend(&bytes[..take]);
            bytes = &bytes[take..];
            if self.buf.len() == CHUNK_BYTES {
                self.flush(index).map_err(|e| self.sink_err(e))?;
            }
        }
        Ok(())
    }

    fn tensor_end(
        &mut self,
        index: usize,
        _tensor: &TensorInfo,
    ) -> std::result::Result<(), SafetensorsError> {
        self.flush(index).map_err(|e| self.sink_err(e))?;
        self.buf_start = 0;
        Ok(())
    }
}

/// A checkpoint being received: the stream reader and its sink.
pub struct CheckpointIngest {
    reader: StreamReader,
    pub sink: ChunkSink,
}

/// Turns a stream-reader error into the domain's: a sink error carries the domain's message.
fn reader_err(e: SafetensorsError) -> Error {
    match e {
        SafetensorsError::Sink(m) => Error::InvalidUpload(m),
        other => Error::InvalidSafetensors(format!(
            "the checkpoint is not a valid safetensors file: {other}"
        )),
    }
}

/// The sink's own typed error when it caused `e` (a full disk stays a 507), else the reader's.
fn typed_err(sink: &mut ChunkSink, e: SafetensorsError) -> Error {
    match (&e, sink.failed.take()) {
        (SafetensorsError::Sink(_), Some(typed)) => typed,
        _ => reader_err(e),
    }
}

impl CheckpointIngest {
    pub fn new(svc: Arc<Service>, schema: Option<Arc<Schema>>) -> CheckpointIngest {
        let limits = crate::safetensors::Limits {
            max_header_bytes: svc.limits.max_header_bytes,
            max_tensors: svc.limits.max_tensors,
        };
        CheckpointIngest {
            reader: StreamReader::new(limits),
            sink: ChunkSink::new(svc, schema),
        }
    }

    pub fn feed(&mut self, data: &[u8]) -> Result<()> {
        self.reader
            .feed(data, &mut self.sink)
            .map_err(|e| typed_err(&mut self.sink, e))
    }

    /// Ends the stream; returns the manifest of what was received.
    pub fn finish(mut self) -> Result<(Manifest, ChunkSink)> {
        if let Err(e) = self.reader.finish(&mut self.sink) {
            return Err(typed_err(&mut self.sink, e));
        }
        let header = self
            .sink
            .raw_header
            .ok_or_else(|| Error::InvalidSafetensors("the checkpoint has no header".into()))?;
        let manifest = Manifest {
            header,
            header_bytes: self.sink.raw_header_bytes,
            tensors: std::mem::take(&mut self.sink.tensors),
        };
        Ok((manifest, self.sink))
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct UploadResult {
    #[serde(flatten)]
    pub entry: EntryView,
    pub stored_bytes: u64,
    pub evicted: Vec<u64>,
}

enum FingerprintPart {
    Fingerprint(Vec<f32>),
    Features(Vec<f32>),
}

#[derive(Clone, Debug)]
enum Parent {
    Seq(u64),
    Base,
}

/// One `POST .../entries`: parts arrive in any order; `finish` validates and commits.
pub struct EntryUpload {
    svc: Arc<Service>,
    cb: Arc<Codebook>,
    checkpoint: Option<CheckpointIngest>,
    checkpoint_done: Option<(Manifest, ChunkSink)>,
    vector: Option<FingerprintPart>,
    metadata: Option<serde_json::Value>,
    parent: Option<Parent>,
    key: Option<String>,
}

/// Decodes a vector part: a JSON array of numbers, or little-endian f32 bytes.
fn decode_vector(what: &str, bytes: &[u8], binary: bool) -> Result<Vec<f32>> {
    let v: Vec<f32> = if binary {
        if !bytes.len().is_multiple_of(4) {
            return Err(Error::InvalidFingerprint(format!(
                "the {what} part is {} bytes, not a whole number of little-endian f32 values",
                bytes.len()
            )));
        }
        bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        let nums: Vec<f64> = serde_json::from_slice(bytes).map_err(|e| {
            Error::InvalidFingerprint(format!("the {what} part must be a JSON array of numbers (or f32 bytes sent as application/octet-stream): {e}"))
        })?;
        nums.into_iter().map(|x| x as f32).collect()
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite(format!(
            "the {what} has a NaN or infinite value at index {i} (also after conversion to f32)"
        )));
    }
    Ok(v)
}

impl EntryUpload {
    pub fn new(svc: &Arc<Service>, name: &str) -> Result<EntryUpload> {
        let cb = svc.codebook(name)?;
        Ok(EntryUpload {
            svc: svc.clone(),
            cb,
            checkpoint: None,
            checkpoint_done: None,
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

    pub fn checkpoint_start(&mut self) -> Result<()> {
        if self.checkpoint.is_some() || self.checkpoint_done.is_some() {
            return Err(self.dup("checkpoint"));
        }
        let schema = self.cb.lock().schema.clone();
        self.checkpoint = Some(CheckpointIngest::new(self.svc.clone(), schema));
        Ok(())
    }

    pub fn checkpoint_data(&mut self, data: &[u8]) -> Result<()> {
        match &mut self.checkpoint {
            Some(c) => c.feed(data),
            None => Err(Error::Internal("checkpoint data before its start".into())),
        }
    }

    pub fn checkpoint_end(&mut self) -> Result<()> {
        let c = self
            .checkpoint
            .take()
            .ok_or_else(|| Error::Internal("checkpoint end before its start".into()))?;
        self.checkpoint_done = Some(c.finish()?);
        Ok(())
    }

    /// A small part (everything but the checkpoint), whole.
    pub fn part(&mut self, name: &str, binary: bool, bytes: &[u8]) -> Result<()> {
        match name {
            "fingerprint" | "features" => {
                if self.vector.is_some() {
                    return Err(Error::InvalidUpload("send one of `fingerprint` or `features`, once".into()));
                }
                let v = decode_vector(name, bytes, binary)?;
                self.vector = Some(if name == "fingerprint" { FingerprintPart::Fingerprint(v) } else { FingerprintPart::Features(v) });
            }
            "metadata" => {
                if self.metadata.is_some() {
                    return Err(self.dup(name));
                }
                let max = self.svc.limits.max_metadata_bytes;
                if bytes.len() > max {
                    return Err(Error::TooLarge(format!("the metadata part is {} bytes; the limit is {max}", bytes.len())));
                }
                let v: serde_json::Value = serde_json::from_slice(bytes)
                    .map_err(|e| Error::InvalidUpload(format!("the metadata part must be a JSON object: {e}")))?;
                if !v.is_object() {
                    return Err(Error::InvalidUpload("the metadata part must be a JSON object".into()));
                }
                self.metadata = Some(v);
            }
            "parent" => {
                if self.parent.is_some() {
                    return Err(self.dup(name));
                }
                let s = std::str::from_utf8(bytes).unwrap_or("").trim();
                self.parent = Some(if s == "base" {
                    Parent::Base
                } else {
                    Parent::Seq(s.parse::<u64>().map_err(|_| {
                        Error::InvalidUpload(format!("the parent part must be an entry's seq or `base`, got `{s}`"))
                    })?)
                });
            }
            "key" => {
                if self.key.is_some() {
                    return Err(self.dup(name));
                }
                let s = std::str::from_utf8(bytes).map_err(|_| Error::InvalidUpload("the key part must be UTF-8 text".into()))?;
                if s.is_empty() || s.len() > 256 {
                    return Err(Error::InvalidUpload("the key part must be 1 to 256 bytes".into()));
                }
                self.key = Some(s.to_string());
            }
            other => {
                return Err(Error::InvalidUpload(format!(
                    "unknown part `{other}`; the parts are fingerprint or features, checkpoint, metadata, parent, key"
                )))
            }
        }
        Ok(())
    }

    pub fn finish(self) -> Result<(UploadResult, bool)> {
        let name = self.cb.name.clone();
        if self.checkpoint.is_some() {
            return Err(Error::Internal("checkpoint part not ended".into()));
        }
        let (uploaded, mut sink) = self.checkpoint_done.ok_or_else(|| {
            Error::InvalidUpload("the upload has no `checkpoint` part (a safetensors file)".into())
        })?;
        let vector = self.vector.ok_or_else(|| {
            Error::InvalidUpload(
                "the upload has neither a `fingerprint` nor a `features` part".into(),
            )
        })?;

        // Everything that needs the codebook's current state happens under its lock, so the
        // parent cannot vanish and seqs come out in order.
        let mut state = self.svc.lock_resident(&self.cb)?;
        let config = state.record.config.clone();
        let z = match vector {
            FingerprintPart::Fingerprint(z) => z,
            FingerprintPart::Features(f) => match &state.projection {
                Some(p) => p.project(&f).map_err(|e| Error::InvalidFingerprint(e.to_string()))?,
                None => {
                    return Err(Error::InvalidUpload(format!(
                        "codebook `{name}` has no feature_dim, so it cannot project features; send a `fingerprint` part instead"
                    )))
                }
            },
        };
        if z.len() != config.fingerprint_dim {
            return Err(Error::InvalidFingerprint(format!(
                "the fingerprint has {} values; codebook `{name}` expects fingerprint_dim = {}",
                z.len(),
                config.fingerprint_dim
            )));
        }

        // Compose the stored manifest: inherit missing tensors from the parent.
        let parent_manifest = match &self.parent {
            None => None,
            Some(Parent::Base) => {
                let id = state
                    .record
                    .base
                    .ok_or_else(|| Error::BaseNotFound(name.clone()))?;
                Some(load_json_chunk::<Manifest>(
                    self.svc.chunks(),
                    &id,
                    "manifest",
                )?)
            }
            Some(Parent::Seq(seq)) => {
                let e = state.entries.get(seq).ok_or_else(|| {
                    Error::InvalidUpload(format!(
                        "the parent entry {seq} does not exist in codebook `{name}`"
                    ))
                })?;
                Some(load_json_chunk::<Manifest>(
                    self.svc.chunks(),
                    &e.manifest,
                    "manifest",
                )?)
            }
        };
        let manifest = match parent_manifest {
            None => uploaded,
            Some(parent) => inherit(&mut sink, uploaded, &parent)?,
        };
        let new_schema = Schema::of(
            &manifest
                .tensors
                .iter()
                .map(|t| t.info.clone())
                .collect::<Vec<_>>(),
        );
        let mut fixes_schema = None;
        match &state.schema {
            Some(schema) => check_complete(schema, &new_schema)?,
            None => fixes_schema = Some(sink.put_chunk(&json(&new_schema))?),
        }
        let manifest_id = sink.put_chunk(&json(&manifest))?;
        let logical_bytes = manifest.logical_bytes();
        let metadata = self.metadata.unwrap_or_else(|| serde_json::json!({}));

        let z_bytes: Vec<u8> = z.iter().flat_map(|x| x.to_le_bytes()).collect();
        let digest = {
            let mut h = blake3::Hasher::new();
            h.update(&z_bytes);
            h.update(manifest_id.to_hex().as_bytes());
            h.update(&json(&metadata));
            h.finalize().to_hex().to_string()
        };
        if let Some(key) = &self.key {
            if let Some(v) = self.svc.index().get(&idem_key(&name, key))? {
                let kr: KeyRecord = super::parse("idempotency record", &v)?;
                if kr.digest != digest {
                    return Err(Error::IdempotencyConflict(format!(
                        "idempotency key `{key}` was used for entry {} with other content; use a new key for a new entry",
                        kr.seq
                    )));
                }
                let entry = state.entry(&name, kr.seq)?;
                let view = EntryView::of(entry);
                return Ok((
                    UploadResult {
                        entry: view,
                        stored_bytes: 0,
                        evicted: vec![],
                    },
                    false,
                ));
            }
        }

        // The commit: the entry, its fingerprint, its references, the record, evictions.
        let seq = state.record.next_seq;
        let chunks = manifest.chunk_set(manifest_id);
        let sizes = |id: &ChunkId| sink.chunk_sizes.get(id).copied();
        let mut deltas = RefDeltas::new();
        for id in &chunks {
            let bytes = match sizes(id) {
                Some(b) => b,
                None => self
                    .svc
                    .index()
                    .get(&global_ref_key(id))?
                    .and_then(|v| RefCount::decode(&v))
                    .map(|r| r.bytes)
                    .unwrap_or(0),
            };
            add_refs(&mut deltas, [(*id, bytes)], 1);
        }
        let entry = EntryRecord {
            seq,
            created_at: time::now_rfc3339(),
            metadata,
            logical_bytes,
            manifest: manifest_id,
            chunks,
            key: self.key.clone(),
        };
        let mut record = state.record.clone();
        record.next_seq = seq + 1;
        let mut ops = vec![
            Op::Put(entry_key(&name, seq), json(&entry)),
            Op::Put(fingerprint_key(&name, seq), z_bytes),
        ];
        if let Some(key) = &self.key {
            ops.push(Op::Put(
                idem_key(&name, key),
                json(&KeyRecord { seq, digest }),
            ));
        }
        let mut schema_arc = None;
        if let Some(schema_id) = fixes_schema {
            record.schema = Some(schema_id);
            add_refs(&mut deltas, [(schema_id, sink.chunk_sizes[&schema_id])], 1);
            schema_arc = Some(Arc::new(new_schema));
        }

        // Eviction is decided with the new entry counted, and committed with it. Whatever
        // fails from here on takes the new score out again (one rollback for every path).
        state.scores.insert(seq, &z)?;
        let outcome = (|| -> Result<(Vec<u64>, u64)> {
            let mut evicted = Vec::new();
            if let Some(cap) = config.capacity {
                let over = (state.entries.len() as u64 + 1).saturating_sub(cap) as usize;
                if over > 0 {
                    let candidates: Vec<u64> = match config.eviction {
                        Eviction::Oldest => state.entries.keys().take(over).copied().collect(),
                        Eviction::LowestLeverage => {
                            let params = state.params();
                            let scores = state.scores.scores(&params)?;
                            let seqs = state.scores.seqs().to_vec();
                            // Lowest first: the reverse of the leverage order (which breaks ties
                            // by larger seq first).
                            let order =
                                top_leverage(&seqs, &scores, seqs.len()).unwrap_or_default();
                            order
                                .iter()
                                .rev()
                                .map(|&i| seqs[i])
                                .filter(|&s| s != seq)
                                .take(over)
                                .collect()
                        }
                    };
                    for victim in candidates {
                        let e = state.entries[&victim].clone();
                        state.delete_ops(&name, &e, self.svc.index(), &mut ops, &mut deltas)?;
                        evicted.push(victim);
                    }
                }
            }
            sink.publish()?;
            self.svc.ensure_room(0)?;
            let new_bytes = self.svc.commit(&name, ops, &deltas, Some(&mut record))?;
            Ok((evicted, new_bytes))
        })();
        let (evicted, new_bytes) = outcome.inspect_err(|_| {
            state.scores.remove(seq);
        })?;
        state.record = record;
        if schema_arc.is_some() {
            state.schema = schema_arc;
        }
        for v in &evicted {
            state.forget(*v);
        }
        let view = EntryView::of(&entry);
        state.entries.insert(seq, entry);
        drop(state);
        sink.read_back();
        Ok((
            UploadResult {
                entry: view,
                stored_bytes: new_bytes,
                evicted,
            },
            true,
        ))
    }
}

/// Every schema tensor must be in a complete checkpoint; names the first one that is not.
fn check_complete(schema: &Schema, got: &Schema) -> Result<()> {
    for t in &schema.tensors {
        match got.get(&t.name) {
            None => {
                return Err(Error::SchemaMismatch(format!(
                    "the checkpoint has no tensor `{}`, which the codebook's schema has (send `parent` to inherit missing tensors)",
                    t.name
                )))
            }
            Some(g) if g != t => {
                return Err(Error::SchemaMismatch(format!(
                    "tensor `{}` is {} {:?} but the codebook's schema has {} {:?}",
                    t.name, g.dtype, g.shape, t.dtype, t.shape
                )))
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = got.tensors.iter().find(|t| schema.get(&t.name).is_none()) {
        return Err(Error::SchemaMismatch(format!(
            "tensor `{}` is not in the codebook's schema",
            extra.name
        )));
    }
    Ok(())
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
        sink.pins.extend(&t.chunks);
        parts.push(t);
    }
    if let Some((name, _)) = own.into_iter().next() {
        return Err(Error::SchemaMismatch(format!(
            "tensor `{name}` is not in the parent checkpoint"
        )));
    }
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
    Ok(Manifest {
        header,
        header_bytes: (prefix.len() - 8) as u64,
        tensors: parts,
    })
}

/// `PUT .../base`: a raw safetensors body. Replaces an earlier base; must match the schema.
pub struct BaseUpload {
    svc: Arc<Service>,
    cb: Arc<Codebook>,
    ingest: CheckpointIngest,
}

impl BaseUpload {
    pub fn new(svc: &Arc<Service>, name: &str) -> Result<BaseUpload> {
        let cb = svc.codebook(name)?;
        let schema = cb.lock().schema.clone();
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
        let name = self.cb.name.clone();
        let (manifest, mut sink) = self.ingest.finish()?;
        let mut state = self.cb.lock();
        let new_schema = Schema::of(
            &manifest
                .tensors
                .iter()
                .map(|t| t.info.clone())
                .collect::<Vec<_>>(),
        );
        let mut record = state.record.clone();
        let mut deltas = RefDeltas::new();
        let mut schema_arc = None;
        match &state.schema {
            Some(schema) => check_complete(schema, &new_schema)?,
            None => {
                let id = sink.put_chunk(&json(&new_schema))?;
                record.schema = Some(id);
                add_refs(&mut deltas, [(id, sink.chunk_sizes[&id])], 1);
                schema_arc = Some(Arc::new(new_schema));
            }
        }
        let manifest_id = sink.put_chunk(&json(&manifest))?;
        let chunks = manifest.chunk_set(manifest_id);
        for id in &chunks {
            add_refs(
                &mut deltas,
                [(*id, sink.chunk_sizes.get(id).copied().unwrap_or(0))],
                1,
            );
        }
        // Release the previous base's references.
        let created = record.base.is_none();
        if let Some(old) = record.base {
            let old_manifest: Manifest = load_json_chunk(self.svc.chunks(), &old, "manifest")?;
            let old_chunks = old_manifest.chunk_set(old);
            for id in old_chunks {
                let bytes = self
                    .svc
                    .index()
                    .get(&global_ref_key(&id))?
                    .and_then(|v| RefCount::decode(&v))
                    .map(|r| r.bytes)
                    .unwrap_or(0);
                add_refs(&mut deltas, [(id, bytes)], -1);
            }
        }
        record.base = Some(manifest_id);
        record.base_logical_bytes = manifest.logical_bytes();
        sink.publish()?;
        self.svc.ensure_room(0)?;
        let new_bytes = self.svc.commit(&name, vec![], &deltas, Some(&mut record))?;
        state.record = record;
        if schema_arc.is_some() {
            state.schema = schema_arc;
        }
        drop(state);
        sink.read_back();
        Ok((created, manifest.logical_bytes(), new_bytes))
    }
}
