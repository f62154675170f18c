//! A checkpoint uploaded as files: one safetensors file (a `checkpoint` part, as always), or a
//! directory as `save_pretrained` writes it, sent as several named `checkpoint` parts (the
//! shards) and `file` parts (the index and the small files a loader needs: `config.json`,
//! tokenizer files). [`Received`] gathers them into one [`Manifest`]:
//!
//! - One `checkpoint` part and no `file` part is a single checkpoint as before: its file name,
//!   if the client sent one, is not kept (it is listed as `model.safetensors`).
//! - Otherwise every part needs a file name, unique among them, of at most 255 bytes of
//!   `A-Z a-z 0-9 . _ -`, not starting with a dot; `checkpoint` parts end in `.safetensors`.
//!   The shards' tensors are the checkpoint's (each name in one shard only), so the schema, the
//!   leverage and every merge see one checkpoint.
//! - A `file` part named `*.safetensors.index.json` is the index: a JSON object whose
//!   `weight_map` must map exactly the shards' tensors, each to the shard that holds it. A
//!   directory without an index is kept as it came.
//! - Side files are stored byte for byte in chunks: each at most [`MAX_SIDE_FILE_BYTES`], all of
//!   an upload's at most [`MAX_SIDE_BYTES`], at most [`MAX_FILES`] files in all.

use std::collections::HashMap;
use std::sync::Arc;

use super::{CheckpointIngest, ChunkSink, References};
use crate::codebook::records::{Files, Manifest, Schema, Shard, SideFile};
use crate::codebook::{Error, Result, Service, CHUNK_BYTES};
use crate::store::ChunkId;

/// Largest side file of an upload (a tokenizer.json is a few MiB; gemma's is 33 MiB).
pub const MAX_SIDE_FILE_BYTES: u64 = 64 << 20;
/// Largest total of an upload's side files.
pub const MAX_SIDE_BYTES: u64 = 256 << 20;
/// Most files (shards and side files) in one upload.
pub const MAX_FILES: usize = 1024;
/// How the index of a sharded checkpoint is named (`model.safetensors.index.json`).
pub const INDEX_SUFFIX: &str = ".safetensors.index.json";

/// The checkpoint parts and file parts of one upload, as they arrive.
pub struct Received {
    svc: Arc<Service>,
    schema: Option<Arc<Schema>>,
    /// Between parts: the one sink every part's chunks go to.
    sink: Option<ChunkSink>,
    checkpoint: Option<(Option<String>, CheckpointIngest)>,
    shards: Vec<(Option<String>, Manifest)>,
    side_in: Option<SideIngest>,
    side: Vec<SideFile>,
    side_bytes: u64,
    /// The index's name and bytes, kept to be checked against the shards.
    index: Option<(String, Vec<u8>)>,
    /// What the chunks may be stored as deltas of (see [`ChunkSink::against`]).
    against: Option<Arc<References>>,
}

/// A side file being received: its chunks so far and the piece not yet cut.
struct SideIngest {
    name: String,
    bytes: u64,
    buf: Vec<u8>,
    chunks: Vec<ChunkId>,
    /// A copy of every byte, for the index only.
    keep: Option<Vec<u8>>,
}

impl Received {
    pub fn new(svc: Arc<Service>, schema: Option<Arc<Schema>>) -> Received {
        Received {
            svc,
            schema,
            sink: None,
            checkpoint: None,
            shards: Vec::new(),
            side_in: None,
            side: Vec::new(),
            side_bytes: 0,
            index: None,
            against: None,
        }
    }

    /// Sends every part's chunks into `sink` (an archive's one sink for all its checkpoints).
    pub(super) fn with_sink(mut self, sink: ChunkSink) -> Received {
        self.sink = Some(sink);
        self
    }

    /// Stores the chunks received as deltas of `refs` where that is smaller.
    pub fn against(mut self, refs: Option<Arc<References>>) -> Received {
        self.against = refs;
        self
    }

    fn take_sink(&mut self) -> ChunkSink {
        let (svc, schema, against) = (&self.svc, &self.schema, &self.against);
        self.sink.take().unwrap_or_else(|| {
            let mut sink = ChunkSink::new(svc.clone(), schema.clone());
            sink.against(against.clone());
            sink
        })
    }

    fn count_file(&self) -> Result<()> {
        if self.shards.len() + self.side.len() >= MAX_FILES {
            return Err(Error::TooLarge(format!(
                "the upload has more than {MAX_FILES} files; the limit is {MAX_FILES}"
            )));
        }
        Ok(())
    }

    /// A `checkpoint` part begins, with the file name the client gave it.
    pub fn checkpoint_start(&mut self, file_name: Option<String>) -> Result<()> {
        self.count_file()?;
        if let Some(n) = &file_name {
            if !self.shards.is_empty() || !self.side.is_empty() {
                check_name(n, "checkpoint")?;
            }
        }
        let sink = self.take_sink();
        self.checkpoint = Some((file_name, CheckpointIngest::into_sink(sink)));
        Ok(())
    }

    pub fn checkpoint_data(&mut self, data: &[u8]) -> Result<()> {
        match &mut self.checkpoint {
            Some((_, c)) => c.feed(data),
            None => Err(Error::Internal("checkpoint data before its start".into())),
        }
    }

    pub fn checkpoint_end(&mut self) -> Result<()> {
        let (name, c) = self
            .checkpoint
            .take()
            .ok_or_else(|| Error::Internal("checkpoint end before its start".into()))?;
        let (manifest, sink) = c.finish()?;
        self.sink = Some(sink);
        self.shards.push((name, manifest));
        Ok(())
    }

    /// A `file` part begins.
    pub fn file_start(&mut self, file_name: Option<String>) -> Result<()> {
        self.count_file()?;
        let name = file_name.ok_or_else(|| {
            Error::InvalidUpload(
                "a `file` part needs a file name (Content-Disposition: form-data; name=\"file\"; \
                 filename=\"config.json\")"
                    .into(),
            )
        })?;
        check_name(&name, "file")?;
        let keep = name.ends_with(INDEX_SUFFIX).then(Vec::new);
        self.side_in = Some(SideIngest {
            name,
            bytes: 0,
            buf: Vec::new(),
            chunks: Vec::new(),
            keep,
        });
        Ok(())
    }

    pub fn file_data(&mut self, data: &[u8]) -> Result<()> {
        let total = self.side_bytes + data.len() as u64;
        let mut sink = self.take_sink();
        let fed = match &mut self.side_in {
            Some(f) => f.feed(&mut sink, data, total),
            None => Err(Error::Internal("file data before its start".into())),
        };
        self.sink = Some(sink);
        self.side_bytes = total;
        fed
    }

    pub fn file_end(&mut self) -> Result<()> {
        let f = self
            .side_in
            .take()
            .ok_or_else(|| Error::Internal("file end before its start".into()))?;
        let mut sink = self.take_sink();
        let done = f.finish(&mut sink);
        self.sink = Some(sink);
        let (file, keep) = done?;
        if let Some(bytes) = keep {
            if let Some((first, _)) = &self.index {
                return Err(Error::InvalidUpload(format!(
                    "the upload has two indexes, `{first}` and `{}`; send one",
                    file.name
                )));
            }
            self.index = Some((file.name.clone(), bytes));
        }
        self.side.push(file);
        Ok(())
    }

    /// Whether a `checkpoint` part is being received.
    pub fn in_checkpoint(&self) -> bool {
        self.checkpoint.is_some()
    }

    /// Whether the upload is more than one unnamed file.
    pub fn is_directory(&self) -> bool {
        self.shards.len() > 1 || !self.side.is_empty()
    }

    /// The checkpoint all parts make, and the sink holding their chunks.
    pub fn finish(mut self) -> Result<(Manifest, ChunkSink)> {
        if self.checkpoint.is_some() || self.side_in.is_some() {
            return Err(Error::Internal("a part was not ended".into()));
        }
        if self.shards.is_empty() {
            return Err(Error::InvalidUpload(
                "the upload has no `checkpoint` part (a safetensors file)".into(),
            ));
        }
        let mut sink = self.take_sink();
        if !self.is_directory() {
            let (_, manifest) = self.shards.pop().expect("one shard");
            return Ok((manifest, sink));
        }
        // A side file's chunk may be stored as a delta of another upload's chunk: its
        // references are the entry's too.
        let side_chunks: Vec<ChunkId> = self.side.iter().flat_map(|f| f.chunks.clone()).collect();
        let side_deps = sink.deps_of(&side_chunks)?;
        let mut manifest = assemble(self.shards, self.side)?;
        if !side_deps.is_empty() {
            manifest.deps.extend(side_deps);
            manifest.deps.sort();
            manifest.deps.dedup();
        }
        if let Some((name, bytes)) = &self.index {
            check_index(name, bytes, &manifest)?;
        }
        Ok((manifest, sink))
    }
}

impl SideIngest {
    /// `total`: the upload's side-file bytes with `data` counted.
    fn feed(&mut self, sink: &mut ChunkSink, mut data: &[u8], total: u64) -> Result<()> {
        self.bytes += data.len() as u64;
        if self.bytes > MAX_SIDE_FILE_BYTES {
            return Err(Error::TooLarge(format!(
                "file `{}` is over {MAX_SIDE_FILE_BYTES} bytes, the limit for a file beside the \
                 checkpoint (only safetensors files may be larger)",
                self.name
            )));
        }
        if total > MAX_SIDE_BYTES {
            return Err(Error::TooLarge(format!(
                "the files beside the checkpoint are over {MAX_SIDE_BYTES} bytes in all, the limit"
            )));
        }
        if let Some(keep) = &mut self.keep {
            keep.extend_from_slice(data);
        }
        while !data.is_empty() {
            let take = (CHUNK_BYTES - self.buf.len()).min(data.len());
            self.buf.extend_from_slice(&data[..take]);
            data = &data[take..];
            if self.buf.len() == CHUNK_BYTES {
                self.chunks.push(sink.put_chunk(&self.buf)?);
                self.buf.clear();
            }
        }
        Ok(())
    }

    fn finish(mut self, sink: &mut ChunkSink) -> Result<(SideFile, Option<Vec<u8>>)> {
        // An empty file is one empty chunk, so that every file has its chunks.
        if !self.buf.is_empty() || self.chunks.is_empty() {
            self.chunks.push(sink.put_chunk(&self.buf)?);
        }
        let file = SideFile {
            name: self.name,
            bytes: self.bytes,
            chunks: self.chunks,
        };
        Ok((file, self.keep))
    }
}

/// A name a file of an upload may have (`what`: its part).
fn check_name(name: &str, what: &str) -> Result<()> {
    let ok_chars = name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b));
    if name.is_empty() || name.len() > 255 || !ok_chars || name.starts_with('.') {
        return Err(Error::InvalidUpload(format!(
            "the file name `{name}` of a `{what}` part is not allowed: use 1 to 255 characters of \
             A-Z, a-z, 0-9, `.`, `_` and `-`, not starting with `.` (files of a checkpoint \
             directory, no paths)"
        )));
    }
    if what == "checkpoint" && !name.ends_with(".safetensors") {
        return Err(Error::InvalidUpload(format!(
            "the `checkpoint` part `{name}` must be a `.safetensors` file; send other files as \
             `file` parts"
        )));
    }
    Ok(())
}

/// The manifest of a directory's shards and side files.
fn assemble(shards: Vec<(Option<String>, Manifest)>, side: Vec<SideFile>) -> Result<Manifest> {
    let mut names: HashMap<&str, ()> = HashMap::new();
    let mut owner: HashMap<&str, &str> = HashMap::new();
    for (name, m) in &shards {
        let name = name.as_deref().ok_or_else(|| {
            Error::InvalidUpload(
                "with several checkpoint parts or `file` parts, every `checkpoint` part needs its \
                 file name (e.g. filename=\"model-00001-of-00002.safetensors\")"
                    .into(),
            )
        })?;
        check_name(name, "checkpoint")?;
        if names.insert(name, ()).is_some() {
            return Err(dup_name(name));
        }
        for t in &m.tensors {
            if let Some(other) = owner.insert(&t.info.name, name) {
                return Err(Error::InvalidUpload(format!(
                    "tensor `{}` is in both `{other}` and `{name}`; each tensor must be in one shard",
                    t.info.name
                )));
            }
        }
    }
    for f in &side {
        if names.insert(&f.name, ()).is_some() {
            return Err(dup_name(&f.name));
        }
    }
    let first = &shards[0].1;
    let (header, header_bytes) = (first.header, first.header_bytes);
    let mut tensors = Vec::new();
    let mut deps = Vec::new();
    let mut list = Vec::with_capacity(shards.len());
    for (name, m) in shards {
        deps.extend(m.deps);
        list.push(Shard {
            name: name.expect("checked above"),
            header: m.header,
            header_bytes: m.header_bytes,
            tensors: m.tensors.len(),
        });
        tensors.extend(m.tensors);
    }
    Ok(Manifest {
        header,
        header_bytes,
        tensors,
        files: Some(Files { shards: list, side }),
        deps: {
            deps.sort();
            deps.dedup();
            deps
        },
    })
}

fn dup_name(name: &str) -> Error {
    Error::InvalidUpload(format!(
        "the file name `{name}` appears twice in the upload; each file is sent once"
    ))
}

/// Checks the index `name` (its `bytes`) against the shards of `manifest`.
fn check_index(name: &str, bytes: &[u8], manifest: &Manifest) -> Result<()> {
    let bad = |why: String| Error::InvalidUpload(format!("the index `{name}` {why}"));
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| bad(format!("is not JSON: {e}")))?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| bad("has no `weight_map` object".into()))?;
    let mut held = 0usize;
    for (shard, _, _, tensors) in manifest.shards() {
        for t in tensors {
            match map.get(&t.info.name).and_then(|f| f.as_str()) {
                Some(f) if f == shard => held += 1,
                Some(f) => {
                    return Err(bad(format!(
                        "maps tensor `{}` to `{f}`, but it is in `{shard}`",
                        t.info.name
                    )))
                }
                None => {
                    return Err(bad(format!(
                        "does not map tensor `{}` (in `{shard}`)",
                        t.info.name
                    )))
                }
            }
        }
    }
    if held != map.len() {
        let known: HashMap<&str, ()> = manifest
            .tensors
            .iter()
            .map(|t| (t.info.name.as_str(), ()))
            .collect();
        let extra = map.keys().find(|k| !known.contains_key(k.as_str()));
        return Err(bad(format!(
            "maps tensor `{}`, which no shard of the upload holds",
            extra.map(String::as_str).unwrap_or("?")
        )));
    }
    Ok(())
}
