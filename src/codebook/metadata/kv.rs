//! [`Metadata`] in an ordered key-value index (`store::Index`, sled in a data directory),
//! under the keys `records` lays out. Reference counts are read and written back under one
//! lock, so commits of different codebooks that share chunks count them right.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use super::{add_refs, Change, Committed, KeyUse, Metadata, RefDeltas};
use crate::codebook::records::*;
use crate::codebook::{Error, Result};
use crate::store::{ChunkId, Index, Op};

pub struct KvMetadata {
    index: Arc<dyn Index>,
    /// Serialises the read-modify-write of reference counts shared across codebooks.
    commit_lock: Mutex<()>,
}

impl KvMetadata {
    pub fn new(index: Arc<dyn Index>) -> KvMetadata {
        KvMetadata {
            index,
            commit_lock: Mutex::new(()),
        }
    }

    /// The reference count stored under `key` (none stored: zero).
    fn ref_count(&self, key: &[u8]) -> Result<RefCount> {
        let stored = self.index.get(key)?;
        Ok(stored
            .and_then(|v| RefCount::decode(&v))
            .unwrap_or_default())
    }

    /// Applies `deltas` to the counts of codebook `name` and globally, adds the ops to `ops`,
    /// updates `record` (None: the codebook is being deleted) and commits.
    fn apply(
        &self,
        name: &str,
        mut ops: Vec<Op>,
        deltas: &RefDeltas,
        record: Option<&mut CodebookRecord>,
    ) -> Result<Committed> {
        let _guard = self.commit_lock.lock().unwrap_or_else(|p| p.into_inner());
        let mut new_bytes = 0u64;
        let mut stored_delta = 0i64;
        let mut freed = Vec::new();
        for (id, &(delta, bytes)) in deltas {
            if delta == 0 {
                continue;
            }
            let ck = codebook_ref_key(name, id);
            let gk = global_ref_key(id);
            let (c, g) = (self.ref_count(&ck)?, self.ref_count(&gk)?);
            let bytes = if g.count > 0 { g.bytes } else { bytes };
            let nc = c.count as i64 + delta;
            let ng = g.count as i64 + delta;
            if nc < 0 || ng < 0 {
                return Err(Error::Internal(format!(
                    "reference count of chunk {id} would go below zero"
                )));
            }
            if c.count == 0 && nc > 0 {
                stored_delta += bytes as i64;
            }
            if c.count > 0 && nc == 0 {
                stored_delta -= bytes as i64;
            }
            if g.count == 0 && ng > 0 {
                new_bytes += bytes;
            }
            if ng == 0 {
                freed.push(*id);
            }
            for (k, n) in [(ck, nc), (gk, ng)] {
                ops.push(ref_op(k, n, bytes));
            }
        }
        if let Some(record) = record {
            record.stored_bytes = (record.stored_bytes as i64 + stored_delta).max(0) as u64;
            ops.push(Op::Put(codebook_key(name), json(record)));
        }
        self.index.commit(ops)?;
        Ok(Committed { new_bytes, freed })
    }
}

/// The op that stores reference count `n` of a chunk of `bytes` under `key` (0: none stored).
fn ref_op(key: Vec<u8>, n: i64, bytes: u64) -> Op {
    if n == 0 {
        return Op::Delete(key);
    }
    let count = n as u64;
    Op::Put(key, RefCount { count, bytes }.encode())
}

impl KvMetadata {
    /// The chunks codebook `name` holds and how many references it holds on each.
    pub fn references(&self, name: &str) -> Result<Vec<(ChunkId, u64)>> {
        let prefix = scope_prefix("cr", name);
        self.counts(&prefix)
            .map(|v| v.into_iter().map(|(id, rc)| (id, rc.count)).collect())
    }

    /// Every referenced chunk: references over all codebooks, and its bytes.
    pub fn chunk_counts(&self) -> Result<Vec<(ChunkId, RefCount)>> {
        self.counts(GLOBAL_REF_PREFIX)
    }

    fn counts(&self, prefix: &[u8]) -> Result<Vec<(ChunkId, RefCount)>> {
        let mut out = Vec::new();
        for (k, v) in self.index.scan_prefix(prefix)? {
            let id = chunk_of_ref_key(prefix, &k)
                .ok_or_else(|| Error::Internal("bad ref key".into()))?;
            out.push((id, RefCount::decode(&v).unwrap_or_default()));
        }
        Ok(out)
    }
}

impl Metadata for KvMetadata {
    fn codebooks(&self) -> Result<Vec<CodebookRecord>> {
        let records = self.index.scan_prefix(CODEBOOK_PREFIX)?;
        records
            .iter()
            .map(|(_, v)| parse("codebook record", v))
            .collect()
    }

    fn codebook(&self, name: &str) -> Result<Option<CodebookRecord>> {
        let record = self.index.get(&codebook_key(name))?;
        record.map(|v| parse("codebook record", &v)).transpose()
    }

    fn entries(&self, name: &str) -> Result<Vec<EntryRecord>> {
        let records = self.index.scan_prefix(&scope_prefix("en", name))?;
        records
            .iter()
            .map(|(_, v)| parse("entry record", v))
            .collect()
    }

    fn fingerprints(&self, name: &str) -> Result<Vec<(u64, Vec<f32>)>> {
        let prefix = scope_prefix("fp", name);
        let mut out = Vec::new();
        for (k, v) in self.index.scan_prefix(&prefix)? {
            let seq = k[prefix.len()..]
                .try_into()
                .map(u64::from_be_bytes)
                .map_err(|_| {
                    Error::Internal(format!("codebook `{name}`: a bad fingerprint key"))
                })?;
            out.push((seq, f32s_from_le(&v)));
        }
        Ok(out)
    }

    fn key_use(&self, name: &str, key: &str) -> Result<Option<KeyUse>> {
        let Some(v) = self.index.get(&idem_key(name, key))? else {
            return Ok(None);
        };
        let kr: KeyRecord = parse("idempotency record", &v)?;
        Ok(Some(KeyUse {
            seq: kr.seq,
            digest: kr.digest,
        }))
    }

    fn referenced(&self, id: &ChunkId) -> Result<bool> {
        Ok(self.index.get(&global_ref_key(id))?.is_some())
    }

    fn referenced_chunks(&self) -> Result<Vec<ChunkId>> {
        let refs = self.index.scan_prefix(GLOBAL_REF_PREFIX)?;
        let ids: HashSet<ChunkId> = refs
            .iter()
            .filter_map(|(k, _)| chunk_of_ref_key(GLOBAL_REF_PREFIX, k))
            .collect();
        Ok(ids.into_iter().collect())
    }

    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed> {
        let name = record.name.clone();
        let mut ops = Vec::new();
        for a in change.added {
            let seq = a.entry.seq;
            ops.push(Op::Put(entry_key(&name, seq), json(&a.entry)));
            ops.push(Op::Put(
                fingerprint_key(&name, seq),
                f32s_to_le(&a.fingerprint),
            ));
            if let (Some(key), Some(digest)) = (&a.entry.key, a.digest) {
                let kr = KeyRecord { seq, digest };
                ops.push(Op::Put(idem_key(&name, key), json(&kr)));
            }
        }
        for entry in &change.updated {
            ops.push(Op::Put(entry_key(&name, entry.seq), json(entry)));
        }
        for (seq, key) in change.removed {
            ops.push(Op::Delete(entry_key(&name, seq)));
            ops.push(Op::Delete(fingerprint_key(&name, seq)));
            if let Some(key) = key {
                ops.push(Op::Delete(idem_key(&name, &key)));
            }
        }
        self.apply(&name, ops, &change.refs, Some(record))
    }

    fn delete_codebook(&self, name: &str) -> Result<Committed> {
        let mut ops = vec![Op::Delete(codebook_key(name))];
        for tag in ["en", "fp", "ik"] {
            for (k, _) in self.index.scan_prefix(&scope_prefix(tag, name))? {
                ops.push(Op::Delete(k));
            }
        }
        let mut deltas = RefDeltas::new();
        for (id, rc) in self.counts(&scope_prefix("cr", name))? {
            add_refs(&mut deltas, [(id, rc.bytes)], -(rc.count as i64));
        }
        self.apply(name, ops, &deltas, None)
    }
}
