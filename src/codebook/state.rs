//! A codebook's in-memory state: its record, schema, entries and the fingerprint matrix with
//! the leverage state that keeps queries cheap. Rebuilt from the index at open.
//!
//! Memory of the leverage state, d = fingerprint_dim (d' = 1024 in the figures):
//! - per entry: the fingerprint, 4 d bytes (4 KiB), its seq (8 B), and once the engine is kept
//!   m1 (8 B) and, for `normalization: rows`, m2 (8 B): 4,120 B per entry at d' = 1024, so
//!   100,000 entries hold about 412 MB; a cached full score vector adds 8 B per entry.
//! - per codebook, once it has [`engine_min_rows`] entries (280 at d' = 1024) and center is
//!   false: P = (C + mu0 I)^-1 and the Gram C, both f64 d x d, 16 d^2 bytes = 16 MiB, plus
//!   transient buffers while a rebuild runs (about 20 MiB at d' = 1024: a Cholesky copy, its
//!   inverse and two 256-row blocks). Smaller codebooks, and centred ones, keep no d x d state
//!   at all and score from scratch (dual form, O(n^2 d)), so hundreds of small codebooks cost
//!   only their fingerprints.
//!
//! Under a memory budget (`--memory-budget-bytes`) the service drops the leverage state of the
//! least recently used codebooks ([`State::unload`]) and reloads it from the index on next use
//! ([`State::ensure_resident`]); the engine then rebuilds at the first read. At open every
//! codebook starts unloaded, so a start costs the entry records, not the fingerprints.

use std::collections::BTreeMap;
use std::sync::Arc;

use super::chunks::{load_json_chunk, release, RefDeltas};
use super::records::*;
use super::{Error, Limits, Result};
use crate::math::incremental::{Incremental, Tuning};
use crate::math::leverage::{exact_scores, LeverageParams};
use crate::math::projection::Projection;
use crate::math::select::top_leverage;
use crate::math::MathError;
use crate::store::{ChunkStore, Index, Op};

pub(crate) struct State {
    pub record: CodebookRecord,
    pub schema: Option<Arc<Schema>>,
    pub entries: BTreeMap<u64, EntryRecord>,
    pub scores: Scores,
    pub projection: Option<Arc<Projection>>,
    /// Whether `scores` holds the codebook's fingerprints (false: dropped to save memory).
    pub resident: bool,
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
        let own = LeverageParams {
            lambda: c.lambda,
            normalization: c.normalization,
            center: c.center,
            top_k: c.top_k,
        };
        let scores = Scores::new(c.fingerprint_dim, own);
        Ok(State {
            record,
            schema,
            entries: BTreeMap::new(),
            scores,
            projection,
            resident: true,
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
        for (_, e) in index.scan_prefix(&scope_prefix("en", &name))? {
            let entry: EntryRecord = parse("entry record", &e)?;
            state.entries.insert(entry.seq, entry);
        }
        // Fingerprints load on first use.
        state.unload();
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
        release(index, deltas, &entry.chunks)
    }

    /// Drops the fingerprints and leverage state (they stay in the index).
    pub fn unload(&mut self) {
        self.scores = Scores::new(self.record.config.fingerprint_dim, self.params());
        self.resident = false;
    }

    /// Reloads the fingerprints from the index if they were dropped.
    pub fn ensure_resident(&mut self, index: &dyn Index) -> Result<()> {
        if self.resident {
            return Ok(());
        }
        let name = self.record.name.clone();
        let fps = index.scan_prefix(&scope_prefix("fp", &name))?;
        if fps.len() != self.entries.len() {
            return Err(Error::Internal(format!(
                "codebook `{name}`: {} entries but {} fingerprints in the index",
                self.entries.len(),
                fps.len()
            )));
        }
        let mut scores = Scores::new(self.record.config.fingerprint_dim, self.params());
        for ((&seq, _), (_, f)) in self.entries.iter().zip(fps.iter()) {
            let z = f32s_from_le(f);
            scores
                .insert(seq, &z)
                .map_err(|e| Error::Internal(format!("codebook `{name}` entry {seq}: {e}")))?;
        }
        self.scores = scores;
        self.resident = true;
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
///
/// The codebook's own parameters (center false) are kept current by the incremental engine of
/// `math::incremental` once the codebook has [`engine_min_rows`] rows; below that, and for
/// overrides or `center: true`, scores are computed from scratch (the dual form is cheap while
/// n is small). Inserts only append: the engine takes the new rows in at the next read (a query,
/// an eviction decision or a delete), so a bulk load at open costs one O(n d^2) build instead of
/// n updates, and an upload followed by a query costs one O(n d + d^2) update.
pub(crate) struct Scores {
    d: usize,
    seqs: Vec<u64>,
    z: Vec<f32>,
    own: LeverageParams,
    engine: Option<Incremental>,
    /// Trailing rows of `z` not yet taken into the engine.
    pending: usize,
    /// Scores for the most recent parameters, valid until the next change.
    cached: Option<(LeverageParams, Vec<f64>)>,
    /// The most recent top-k answer, valid until the next change: queries between two uploads
    /// (the serving load) cost a lookup instead of the engine's O(n d + d^2) selection.
    cached_top: Option<(LeverageParams, usize, Top)>,
}

/// A top-k answer: (index into `seqs`, score) in selection order.
type Top = Vec<(usize, f64)>;

/// Below this many rows the engine is not kept. Balances the engine's O(d^3) builds (amortised
/// over about 0.05 n inserts with `rows`) against a from-scratch dual-form scoring (O(n^2 d)):
/// n^3 ~ 20 d^2, about 280 rows at d = 1024. It also keeps the 16 MiB fixed cost off small
/// codebooks.
pub(crate) fn engine_min_rows(d: usize) -> usize {
    (((20 * d * d) as f64).cbrt().ceil() as usize).max(8)
}

impl Scores {
    pub fn new(d: usize, own: LeverageParams) -> Scores {
        Scores {
            d,
            seqs: Vec::new(),
            z: Vec::new(),
            own,
            engine: None,
            pending: 0,
            cached: None,
            cached_top: None,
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

    /// Heap bytes of the leverage state (Z, seqs and the engine), for the memory figures above.
    pub fn heap_bytes(&self) -> usize {
        let (fingerprints, engine) = self.memory_bytes();
        fingerprints + engine
    }

    /// (fingerprints: Z, seqs and the cached scores; engine: P, the Gram and per-row vectors),
    /// in heap bytes. Arithmetic on capacities only, so `/metrics` can ask on every scrape.
    pub fn memory_bytes(&self) -> (usize, usize) {
        let cached = self.cached.as_ref().map_or(0, |(_, s)| 8 * s.capacity());
        (
            4 * self.z.capacity() + 8 * self.seqs.capacity() + cached,
            self.engine.as_ref().map_or(0, |e| e.heap_bytes()),
        )
    }

    pub fn insert(&mut self, seq: u64, z: &[f32]) -> Result<()> {
        debug_assert!(self.seqs.last().is_none_or(|&l| l < seq));
        if z.len() != self.d {
            return Err(MathError::LengthMismatch {
                what: "fingerprint",
                expected: self.d,
                actual: z.len(),
            }
            .into());
        }
        if let Some(index) = z.iter().position(|x| !x.is_finite()) {
            return Err(MathError::NonFinite {
                what: "fingerprint",
                index,
            }
            .into());
        }
        self.seqs.push(seq);
        self.z.extend_from_slice(z);
        self.pending += 1;
        self.cached = None;
        self.cached_top = None;
        Ok(())
    }

    pub fn remove(&mut self, seq: u64) {
        let Ok(i) = self.seqs.binary_search(&seq) else {
            return;
        };
        let d = self.d;
        self.cached = None;
        self.cached_top = None;
        let n_before = self.seqs.len();
        // Without an engine every row is pending; with one, only the trailing `pending` rows are.
        let unseen = i >= n_before - self.pending;
        if !unseen && self.sync().is_err() {
            self.drop_engine();
        }
        let unseen = i >= n_before - self.pending;
        let row: Vec<f32> = self.z.drain(i * d..(i + 1) * d).collect();
        self.seqs.remove(i);
        let n = n_before - 1;
        if unseen {
            self.pending -= 1;
        } else if let Some(e) = &mut self.engine {
            if n < engine_min_rows(d) / 2 || e.remove(&self.z, n, i, &row).is_err() {
                // Small again, or a rebuild failed: drop the state; it is rebuilt when needed.
                self.drop_engine();
            }
        }
    }

    fn drop_engine(&mut self) {
        self.engine = None;
        self.pending = self.seqs.len();
    }

    pub fn fingerprint(&self, seq: u64) -> Option<&[f32]> {
        self.seqs
            .binary_search(&seq)
            .ok()
            .map(|i| &self.z[i * self.d..(i + 1) * self.d])
    }

    /// Whether the engine can serve `params`.
    fn kept(&self, params: &LeverageParams) -> bool {
        *params == self.own && !params.center
    }

    /// Brings the engine up to date with every row (building it once the codebook is large
    /// enough); a long backlog is cheaper as one rebuild than as separate updates.
    fn sync(&mut self) -> Result<()> {
        let n = self.seqs.len();
        if self.own.center {
            return Ok(());
        }
        match &mut self.engine {
            None if n < engine_min_rows(self.d) => return Ok(()),
            None => {
                self.engine = Some(Incremental::new(
                    &self.z,
                    n,
                    self.d,
                    &self.own,
                    Tuning::default(),
                )?);
            }
            Some(e) if self.pending > self.d / 4 => e.rebuild(&self.z, n)?,
            Some(e) => {
                for m in n + 1 - self.pending..=n {
                    e.insert(&self.z[..m * self.d], m)?;
                }
            }
        }
        self.pending = 0;
        Ok(())
    }

    /// Scores of every row, in seq order. Cached for the most recent parameters.
    pub fn scores(&mut self, params: &LeverageParams) -> Result<Vec<f64>> {
        if let Some((p, s)) = &self.cached {
            if p == params {
                return Ok(s.clone());
            }
        }
        let n = self.seqs.len();
        if !params.center {
            self.sync()?;
        }
        let s = match &mut self.engine {
            Some(e) if *params == self.own && !params.center => e.scores(&self.z, n)?,
            Some(e) if !params.center => e.gram().scores(&self.z, n, params)?,
            _ => exact_scores(&self.z, n, self.d, params)?,
        };
        self.cached = Some((*params, s.clone()));
        Ok(s)
    }

    /// The k best rows (indices into `seqs`) in selection order (highest score first,
    /// equal scores larger seq first: `GET .../leverage` in api/openapi.yaml) with their scores.
    /// With the codebook's own parameters this is the engine's O(n d)-ish path; otherwise it
    /// scores every row.
    pub fn top(&mut self, params: &LeverageParams, k: usize) -> Result<Vec<(usize, f64)>> {
        if let Some((p, kk, top)) = &self.cached_top {
            if p == params && *kk == k {
                return Ok(top.clone());
            }
        }
        let top = self.top_uncached(params, k)?;
        self.cached_top = Some((*params, k, top.clone()));
        Ok(top)
    }

    fn top_uncached(&mut self, params: &LeverageParams, k: usize) -> Result<Vec<(usize, f64)>> {
        let n = self.seqs.len();
        if self.kept(params) && self.cached.as_ref().is_none_or(|(p, _)| p != params) {
            self.sync()?;
            if let Some(e) = &mut self.engine {
                return Ok(e.top(&self.z, n, k)?);
            }
        }
        let s = self.scores(params)?;
        Ok(top_leverage(&self.seqs, &s, k)?
            .into_iter()
            .map(|i| (i, s[i]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::leverage::Normalization;
    use crate::math::rng::Rng;

    fn close(got: &[f64], want: &[f64], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 1e-9 * w.abs(), "{what}: {g} vs {w}");
        }
    }

    /// Inserts and deletes across the engine threshold (both ways), deletes of rows the engine
    /// has not taken in yet, and override queries, all checked against a from-scratch score.
    #[test]
    fn scores_and_top_match_exact_across_engine_build_and_drop() {
        let d = 4;
        let min = engine_min_rows(d);
        for (normalization, center) in [
            (Normalization::Rows, false),
            (Normalization::TopK, false),
            (Normalization::Rows, true),
        ] {
            let own = LeverageParams {
                lambda: 1e-2,
                normalization,
                center,
                top_k: 3,
            };
            let mut s = Scores::new(d, own);
            let mut r = Rng::new(11);
            let mut seq = 0;
            for step in 0..(4 * min) {
                let grow = step < 2 * min || step % 3 == 0;
                if grow || s.len() < 2 {
                    seq += 1;
                    let z: Vec<f32> = (0..d).map(|_| r.normal() as f32).collect();
                    s.insert(seq, &z).unwrap();
                } else {
                    // Oldest, newest (possibly not yet taken in) or random.
                    let seqs = s.seqs().to_vec();
                    let victim = match step % 3 {
                        1 => seqs[0],
                        2 => *seqs.last().unwrap(),
                        _ => seqs[r.below(seqs.len() as u64) as usize],
                    };
                    s.remove(victim);
                }
                if step % 2 == 0 {
                    continue; // let inserts pile up between reads
                }
                let n = s.len();
                let want = exact_scores(s.z(), n, d, &own).unwrap();
                let want_top = top_leverage(s.seqs(), &want, 3).unwrap();
                let got_top = s.top(&own, 3).unwrap();
                assert_eq!(
                    got_top.iter().map(|t| t.0).collect::<Vec<_>>(),
                    want_top,
                    "step {step}"
                );
                close(
                    &got_top.iter().map(|t| t.1).collect::<Vec<_>>(),
                    &want_top.iter().map(|&i| want[i]).collect::<Vec<_>>(),
                    "top",
                );
                if step % 5 == 1 {
                    close(&s.scores(&own).unwrap(), &want, "all scores");
                    let other = LeverageParams { lambda: 0.5, ..own };
                    close(
                        &s.scores(&other).unwrap(),
                        &exact_scores(s.z(), n, d, &other).unwrap(),
                        "override",
                    );
                }
                assert_eq!(
                    s.engine.is_some(),
                    !center && (s.engine.is_some() && n >= min / 2 || n >= min),
                    "step {step} n {n}"
                );
            }
            assert!(
                center || s.heap_bytes() >= 8 * 2 * d * d,
                "the engine was built"
            );
        }
    }
}
