//! What the domain keeps in the index, and under which keys. Everything here is small: the big
//! things (checkpoint bytes, manifests, schemas) are chunks, and records name them by hash.
//!
//! Keys (codebook names never contain `\0`, so it separates safely):
//! - `cb/{name}`               → [`CodebookRecord`] (JSON)
//! - `en/{name}\0{seq:be64}`   → [`EntryRecord`] (JSON)
//! - `fp/{name}\0{seq:be64}`   → the fingerprint, little-endian f32
//! - `ik/{name}\0{key}`        → [`KeyRecord`] (JSON), idempotency keys
//! - `cr/{name}\0{chunk}`      → [`RefCount`] of that chunk held by this codebook
//! - `gr/{chunk}`              → [`RefCount`] over all codebooks; a chunk with none is garbage

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::config::CodebookConfig;
use crate::safetensors::TensorInfo;
use crate::store::ChunkId;

pub fn codebook_key(name: &str) -> Vec<u8> {
    format!("cb/{name}").into_bytes()
}
pub const CODEBOOK_PREFIX: &[u8] = b"cb/";

fn scoped(tag: &str, name: &str, rest: &[u8]) -> Vec<u8> {
    let mut k = format!("{tag}/{name}\0").into_bytes();
    k.extend_from_slice(rest);
    k
}
pub fn scope_prefix(tag: &str, name: &str) -> Vec<u8> {
    scoped(tag, name, &[])
}
pub fn entry_key(name: &str, seq: u64) -> Vec<u8> {
    scoped("en", name, &seq.to_be_bytes())
}
pub fn fingerprint_key(name: &str, seq: u64) -> Vec<u8> {
    scoped("fp", name, &seq.to_be_bytes())
}
pub fn idem_key(name: &str, key: &str) -> Vec<u8> {
    scoped("ik", name, key.as_bytes())
}
pub fn codebook_ref_key(name: &str, id: &ChunkId) -> Vec<u8> {
    scoped("cr", name, &id.0)
}
pub const GLOBAL_REF_PREFIX: &[u8] = b"gr/";
pub fn global_ref_key(id: &ChunkId) -> Vec<u8> {
    let mut k = GLOBAL_REF_PREFIX.to_vec();
    k.extend_from_slice(&id.0);
    k
}
/// The chunk a reference key names: the 32 bytes after its `prefix` ([`GLOBAL_REF_PREFIX`], or
/// `scope_prefix("cr", name)`).
pub fn chunk_of_ref_key(prefix: &[u8], key: &[u8]) -> Option<ChunkId> {
    key.strip_prefix(prefix)
        .and_then(|r| <[u8; 32]>::try_from(r).ok())
        .map(ChunkId)
}

/// A record as stored: JSON.
pub fn json<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("records always serialise")
}

/// A stored record (`what` names it in the error).
pub fn parse<T: serde::de::DeserializeOwned>(what: &str, v: &[u8]) -> super::Result<T> {
    serde_json::from_slice(v).map_err(|e| {
        super::Error::Store(crate::store::StoreError::Index(format!(
            "unreadable {what}: {e}"
        )))
    })
}

/// A fingerprint as stored under `fp/` (and as a binary upload part sends it): little-endian
/// f32 values.
pub fn f32s_to_le(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The little-endian f32 values of `bytes` (a trailing partial value is ignored).
pub fn f32s_from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CodebookRecord {
    pub name: String,
    pub config: CodebookConfig,
    pub created_at: String,
    /// The seq the next entry gets; seqs are never reused.
    pub next_seq: u64,
    /// The schema chunk (a JSON [`Schema`]) once a checkpoint or the base fixed it.
    pub schema: Option<ChunkId>,
    /// The base checkpoint's manifest chunk.
    pub base: Option<ChunkId>,
    pub base_logical_bytes: u64,
    /// Bytes of the distinct chunks this codebook references.
    pub stored_bytes: u64,
    /// Where the record is in a shared metadata's history (`metadata::Shared`): set when read
    /// from one and by each commit to it. Not part of the stored JSON.
    #[serde(skip)]
    pub version: Option<Version>,
}

/// Where a codebook is in a shared metadata's history: its incarnation (a codebook deleted and
/// created again under its name is a new one) and the commits made to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Version {
    pub incarnation: i64,
    pub commits: i64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EntryRecord {
    pub seq: u64,
    pub created_at: String,
    pub metadata: serde_json::Value,
    pub logical_bytes: u64,
    pub manifest: ChunkId,
    /// Every distinct chunk the entry references (manifest, header, data): what its deletion
    /// releases.
    pub chunks: Vec<ChunkId>,
    /// The idempotency key it was created with; deleted with it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Never evicted (`PATCH .../entries/{seq}`); an explicit delete still removes it. Absent
    /// from the stored JSON when false, so records written before pins existed read as unpinned.
    #[serde(default, skip_serializing_if = "is_false")]
    pub pinned: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct KeyRecord {
    pub seq: u64,
    pub digest: String,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RefCount {
    pub count: u64,
    pub bytes: u64,
}

impl RefCount {
    pub fn encode(&self) -> Vec<u8> {
        let mut v = self.count.to_le_bytes().to_vec();
        v.extend_from_slice(&self.bytes.to_le_bytes());
        v
    }
    pub fn decode(v: &[u8]) -> Option<RefCount> {
        if v.len() != 16 {
            return None;
        }
        let count = u64::from_le_bytes(v[..8].try_into().ok()?);
        let bytes = u64::from_le_bytes(v[8..].try_into().ok()?);
        Some(RefCount { count, bytes })
    }
}

/// The name a checkpoint uploaded as one unnamed file has among files (`GET .../files`), the
/// name `save_pretrained` gives an unsharded model.
pub const DEFAULT_FILE_NAME: &str = "model.safetensors";

/// A stored checkpoint: how to rebuild its safetensors bytes from chunks.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// The raw JSON header (the bytes after the 8-byte length), as a chunk: a download gives back
    /// the uploaded file byte for byte.
    pub header: ChunkId,
    pub header_bytes: u64,
    /// In data-offset order (for several files: file after file).
    pub tensors: Vec<StoredTensor>,
    /// The files a checkpoint uploaded as a directory came in (shards, an index, side files);
    /// none for one unnamed safetensors file. Absent from the JSON then, so manifests written
    /// before files existed read as they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<Files>,
    /// Chunks that some of its chunks are stored as deltas of (`store::codec`), with what
    /// those need in turn: held with the checkpoint so that it can always be decoded, whatever
    /// happens to the entries they came from. Absent when empty, so manifests written before
    /// compression read as they were.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub deps: Vec<ChunkId>,
}

/// A checkpoint stored as named files: what `save_pretrained` writes, a sharded safetensors
/// checkpoint (`model-00001-of-00002.safetensors`, ..., and its `.index.json`) or a single
/// one, with the small files a loader needs beside it (`config.json`, tokenizer files). The
/// manifest's `tensors` are the shards' tensors, shard after shard, and its `header` is the
/// first shard's, so that merges, schemas and the carried `__metadata__` see one checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Files {
    /// The safetensors files, in upload order; each holds the next `tensors` of the manifest.
    pub shards: Vec<Shard>,
    /// Every other file (the index among them), in upload order, byte for byte.
    pub side: Vec<SideFile>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Shard {
    pub name: String,
    /// Its raw JSON header, as [`Manifest::header`] is for a single file.
    pub header: ChunkId,
    pub header_bytes: u64,
    /// How many of the manifest's tensors it holds.
    pub tensors: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SideFile {
    pub name: String,
    pub bytes: u64,
    /// Its bytes in order, in chunks of at most the chunk size.
    pub chunks: Vec<ChunkId>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StoredTensor {
    #[serde(flatten)]
    pub info: TensorInfo,
    pub chunks: Vec<ChunkId>,
}

impl Manifest {
    /// The bytes it was uploaded as: its file, or all its files.
    pub fn logical_bytes(&self) -> u64 {
        let data = self.tensors.iter().map(|t| t.info.nbytes()).sum::<u64>();
        match &self.files {
            None => 8 + self.header_bytes + data,
            Some(f) => {
                let headers = f.shards.iter().map(|s| 8 + s.header_bytes).sum::<u64>();
                headers + data + f.side.iter().map(|s| s.bytes).sum::<u64>()
            }
        }
    }

    /// The bytes of one safetensors file with every tensor: the stored file itself, unless
    /// the checkpoint is several shards (then `consolidated_prefix`'s length plus the data).
    pub fn single_file(&self) -> bool {
        self.files.as_ref().is_none_or(|f| f.shards.len() == 1)
    }

    /// The shards with their tensors: for one file, itself.
    pub fn shards(&self) -> Vec<(&str, ChunkId, u64, &[StoredTensor])> {
        let Some(files) = &self.files else {
            let one = (DEFAULT_FILE_NAME, self.header, self.header_bytes);
            return vec![(one.0, one.1, one.2, &self.tensors[..])];
        };
        let mut rest = &self.tensors[..];
        let mut out = Vec::with_capacity(files.shards.len());
        for s in &files.shards {
            let (own, after) = rest.split_at(s.tensors.min(rest.len()));
            out.push((s.name.as_str(), s.header, s.header_bytes, own));
            rest = after;
        }
        out
    }

    /// Every distinct chunk a stored checkpoint references: its data, its header and the
    /// manifest itself (stored as chunk `id`). What an entry or a base holds and releases.
    pub fn chunk_set(&self, id: ChunkId) -> Vec<ChunkId> {
        let mut chunks: Vec<ChunkId> = self
            .tensors
            .iter()
            .flat_map(|t| t.chunks.iter().copied())
            .collect();
        chunks.push(self.header);
        if let Some(f) = &self.files {
            chunks.extend(f.shards.iter().map(|s| s.header));
            chunks.extend(f.side.iter().flat_map(|s| s.chunks.iter().copied()));
        }
        chunks.extend_from_slice(&self.deps);
        chunks.push(id);
        chunks.sort();
        chunks.dedup();
        chunks
    }
}

/// The tensors every checkpoint of a codebook must have: names, dtypes, shapes, in the order of
/// the checkpoint that fixed them.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Schema {
    pub tensors: Vec<SchemaTensor>,
    /// Position of each name in `tensors`, built on the first lookup: an upload checks each of
    /// its tensors, so a scan per lookup would be quadratic in the tensor count.
    #[serde(skip)]
    by_name: std::sync::OnceLock<HashMap<String, usize>>,
}

impl PartialEq for Schema {
    fn eq(&self, other: &Schema) -> bool {
        self.tensors == other.tensors
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SchemaTensor {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<u64>,
}

impl Schema {
    pub fn of(tensors: &[TensorInfo]) -> Schema {
        Schema {
            tensors: tensors
                .iter()
                .map(|t| SchemaTensor {
                    name: t.name.clone(),
                    dtype: t.dtype.clone(),
                    shape: t.shape.clone(),
                })
                .collect(),
            by_name: Default::default(),
        }
    }

    pub fn get(&self, name: &str) -> Option<&SchemaTensor> {
        let by_name = self.by_name.get_or_init(|| {
            let names = self.tensors.iter().enumerate();
            names.map(|(i, t)| (t.name.clone(), i)).collect()
        });
        by_name.get(name).map(|&i| &self.tensors[i])
    }

    /// Checks one uploaded tensor against the schema; the message names the tensor.
    pub fn check_tensor(&self, t: &TensorInfo) -> Result<(), String> {
        match self.get(&t.name) {
            None => Err(format!(
                "tensor `{}` is not in the codebook's schema",
                t.name
            )),
            Some(s) if s.dtype != t.dtype || s.shape != t.shape => Err(format!(
                "tensor `{}` is {} {:?} but the codebook's schema has {} {:?}",
                t.name, t.dtype, t.shape, s.dtype, s.shape
            )),
            Some(_) => Ok(()),
        }
    }
}
