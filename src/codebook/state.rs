//! A codebook's in-memory state: its record, schema, entries and the fingerprint matrix with
//! the leverage state that keeps queries cheap. Rebuilt from the index at open.

use std::collections::BTreeMap;
use std::sync::Arc;

use super::records::*;
use super::{load_json_chunk, parse, Error, Limits, RefDeltas, Result};
use crate::math::leverage::{exact_scores, Gram, LeverageParams};
use crate::math::projection::Projection;
use crate::store::{ChunkStore, Index, Op};

pub(crate) struct State {
    pub record: CodebookRecord,
    pub schema: Option<Arc<Schema>>,
    pub entries: BTreeMap<u64, EntryRecord>,
    pub scores: Scores,
    pub projection: Option<Arc<Projection>>,
}

impl State {
    pub fn new(
        record: CodebookRecord,
        schema: Option<Arc<Schema>>,
        limits: &Limits,
    ) -> Result<State> {
        let c = &record.config;
        let projection = match c.feature_dim {
            Some(d) => Some(Arc::new(
                Projection::new(
                    c.projection,
                    c.seed,
                    d,
                    c.fingerprint_dim,
                    limits.max_projection_bytes,
                )
                .map_err(|e| Error::InvalidConfig(e.to_string()))?,
            )),
            None => None,
        };
        let scores = Scores::new(c.fingerprint_dim);
        Ok(State {
            record,
            schema,
            entries: BTreeMap::new(),
            scores,
            projection,
        })
    }

    pub fn load(
        index: &dyn Index,
        chunks: &dyn ChunkStore,
        record: CodebookRecord,
        limits: &Limits,
    ) -> Result<State> {
        let name = record.name.clone();
        let schema = match &record.schema {
            Some(id) => Some(Arc::new(load_json_chunk::<Schema>(chunks, id, "schema")?)),
            None => None,
        };
        let mut state = State::new(record, schema, limits)?;
        let fps = index.scan_prefix(&scope_prefix("fp", &name))?;
        let ens = index.scan_prefix(&scope_prefix("en", &name))?;
        if fps.len() != ens.len() {
            return Err(Error::Internal(format!(
                "codebook `{name}`: {} entries but {} fingerprints in the index",
                ens.len(),
                fps.len()
            )));
        }
        for ((_, e), (_, f)) in ens.iter().zip(fps.iter()) {
            let entry: EntryRecord = parse("entry record", e)?;
            let z: Vec<f32> = f
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            state.scores.insert(entry.seq, &z).map_err(|e| {
                Error::Internal(format!("codebook `{name}` entry {}: {e}", entry.seq))
            })?;
            state.entries.insert(entry.seq, entry);
        }
        Ok(state)
    }

    pub fn entry(&self, name: &str, seq: u64) -> Result<&EntryRecord> {
        self.entries.get(&seq).ok_or_else(|| Error::EntryNotFound {
            codebook: name.to_string(),
            seq,
        })
    }

    /// The ops and reference changes that remove `entry`, to be committed by the caller.
    pub fn delete_ops(
        &self,
        name: &str,
        entry: &EntryRecord,
        index: &dyn Index,
        ops: &mut Vec<Op>,
        deltas: &mut RefDeltas,
    ) -> Result<()> {
        ops.push(Op::Delete(entry_key(name, entry.seq)));
        ops.push(Op::Delete(fingerprint_key(name, entry.seq)));
        // Its idempotency key goes with it: the key may then name a new entry.
        if let Some(key) = &entry.key {
            ops.push(Op::Delete(idem_key(name, key)));
        }
        for id in &entry.chunks {
            let bytes = index
                .get(&global_ref_key(id))?
                .and_then(|v| RefCount::decode(&v))
                .map(|r| r.bytes)
                .unwrap_or(0);
            super::add_refs(deltas, [(*id, bytes)], -1);
        }
        Ok(())
    }

    /// Drops an entry from memory after its deletion was committed.
    pub fn forget(&mut self, seq: u64) {
        self.entries.remove(&seq);
        self.scores.remove(seq);
    }

    pub fn params(&self) -> LeverageParams {
        let c = &self.record.config;
        LeverageParams {
            lambda: c.lambda,
            normalization: c.normalization,
            center: c.center,
            top_k: c.top_k,
        }
    }
}

/// The fingerprint matrix (rows in seq order) and its leverage state.
pub(crate) struct Scores {
    d: usize,
    seqs: Vec<u64>,
    z: Vec<f32>,
    gram: Gram,
    /// Scores under the codebook's own parameters, valid until the next change.
    cached: Option<(LeverageParams, Vec<f64>)>,
}

impl Scores {
    pub fn new(d: usize) -> Scores {
        Scores {
            d,
            seqs: Vec::new(),
            z: Vec::new(),
            gram: Gram::new(d),
            cached: None,
        }
    }

    pub fn len(&self) -> usize {
        self.seqs.len()
    }

    pub fn seqs(&self) -> &[u64] {
        &self.seqs
    }

    pub fn z(&self) -> &[f32] {
        &self.z
    }

    pub fn dim(&self) -> usize {
        self.d
    }

    pub fn insert(&mut self, seq: u64, z: &[f32]) -> Result<()> {
        debug_assert!(self.seqs.last().is_none_or(|&l| l < seq));
        self.gram.add(z)?;
        self.seqs.push(seq);
        self.z.extend_from_slice(z);
        self.cached = None;
        Ok(())
    }

    pub fn remove(&mut self, seq: u64) {
        if let Ok(i) = self.seqs.binary_search(&seq) {
            let row: Vec<f32> = self.z[i * self.d..(i + 1) * self.d].to_vec();
            // The row came from this matrix, so its length is right and this cannot fail.
            let _ = self.gram.remove(&row);
            self.seqs.remove(i);
            self.z.drain(i * self.d..(i + 1) * self.d);
            self.cached = None;
        }
    }

    pub fn fingerprint(&self, seq: u64) -> Option<&[f32]> {
        self.seqs
            .binary_search(&seq)
            .ok()
            .map(|i| &self.z[i * self.d..(i + 1) * self.d])
    }

    /// Scores of every row, in seq order. Cached for the most recent parameters.
    pub fn scores(&mut self, params: &LeverageParams) -> Result<Vec<f64>> {
        if let Some((p, s)) = &self.cached {
            if p == params {
                return Ok(s.clone());
            }
        }
        let n = self.seqs.len();
        let s = if params.center {
            exact_scores(&self.z, n, self.d, params)?
        } else {
            self.gram.scores(&self.z, n, params)?
        };
        self.cached = Some((*params, s.clone()));
        Ok(s)
    }
}
