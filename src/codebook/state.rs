//! A codebook's in-memory state: its record, schema, entries and the fingerprint matrix with
//! the leverage state that keeps queries cheap. Rebuilt from the index at open.
//!
//! Memory of the leverage state, d = fingerprint_dim (d' = 1024 in the figures):
//! - per entry: the fingerprint, 4 d bytes (4 KiB) and 32 B for its place in the row list and
//!   its `Arc`, its seq (8 B), and once the engine is kept m1 (8 B) and, for
//!   `normalization: rows`, m2 (8 B): 4,152 B per entry at d' = 1024, so 100,000 entries hold
//!   about 415 MB; a snapshot's full score vector adds 8 B per entry.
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

use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};

use super::chunks::load_json_chunk;
use super::config::CodebookConfig;
use super::metadata::Metadata;
use super::records::*;
use super::snapshot::{entry_in, Entries, Kept, ScoreView, Snapshot};
use super::{Error, Limits, Result};
use crate::math::incremental::{flatten, End, FreshInverse, Incremental, Row, Tuning};
use crate::math::leverage::{exact_scores, LeverageParams};
use crate::math::projection::Projection;
use crate::math::MathError;
use crate::store::ChunkStore;

pub(crate) struct State {
    pub record: CodebookRecord,
    pub schema: Option<Arc<Schema>>,
    pub entries: Arc<Entries>,
    pub scores: Scores,
    pub projection: Option<Arc<Projection>>,
    /// Whether `scores` holds the codebook's fingerprints (false: dropped to save memory).
    pub resident: bool,
    /// Set by the codebook's deletion, under its lock: a writer that found the codebook before
    /// it went must not commit into it (that would write its record again).
    pub deleted: bool,
    /// A commit's outcome is unknown (the metadata's engine went away during it): the next
    /// writer reads the codebook again from the metadata first (`Service::writer`).
    pub uncertain: bool,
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
        let scores = Scores::of(c);
        Ok(State {
            record,
            schema,
            entries: Default::default(),
            scores,
            projection,
            resident: true,
            deleted: false,
            uncertain: false,
        })
    }

    /// The state of a codebook with `record` and `entries` (seq ascending), its fingerprints
    /// not loaded.
    pub fn load(
        chunks: &dyn ChunkStore,
        record: CodebookRecord,
        entries: Vec<EntryRecord>,
        limits: &Limits,
    ) -> Result<State> {
        let schema = load_schema(chunks, &record)?;
        let mut state = State::new(record, schema, limits)?;
        let map = Arc::make_mut(&mut state.entries);
        for entry in entries {
            map.insert(entry.seq, Arc::new(entry));
        }
        // Fingerprints load on first use.
        state.unload();
        Ok(state)
    }

    /// Brings the state to `record`'s version: the entries another server removed and added
    /// since (added ones seq ascending, above every seq known here), those whose record it
    /// replaced (pins), and the schema it fixed.
    pub fn apply(
        &mut self,
        chunks: &dyn ChunkStore,
        record: CodebookRecord,
        added: Vec<(EntryRecord, Vec<f32>)>,
        removed: &[u64],
        updated: Vec<EntryRecord>,
    ) -> Result<()> {
        if record.schema != self.record.schema {
            self.schema = load_schema(chunks, &record)?;
        }
        for &seq in removed {
            self.forget(seq);
        }
        for entry in updated {
            if self.entries.contains_key(&entry.seq) {
                self.add(entry);
            }
        }
        for (entry, z) in added {
            if self.entries.contains_key(&entry.seq) {
                continue;
            }
            if self.resident {
                self.scores.insert(entry.seq, &z)?;
            }
            self.add(entry);
        }
        self.record = record;
        Ok(())
    }

    pub fn entry(&self, seq: u64) -> Result<&EntryRecord> {
        entry_in(&self.entries, &self.record.name, seq)
    }

    /// What readers see of this state (cheap: it shares the entries, Z and the engine).
    pub fn snapshot(&mut self) -> Snapshot {
        Snapshot {
            record: self.record.clone(),
            schema: self.schema.clone(),
            entries: self.entries.clone(),
            scores: self.resident.then(|| self.scores.view()),
            projection_bytes: self.projection.as_ref().map_or(0, |p| p.heap_bytes()) as u64,
            uncertain: self.uncertain,
        }
    }

    /// Notes a commit that failed with `r`: one whose answer was lost may have happened.
    pub fn note_failed<T>(&mut self, r: &Result<T>) {
        if matches!(r, Err(Error::CommitUncertain(_))) {
            self.uncertain = true;
        }
    }

    /// Empties what readers see of a deleted codebook: nothing it held is vouched for.
    pub fn clear(&mut self) {
        self.entries = Default::default();
        self.record.base = None;
        self.deleted = true;
    }

    /// Adds an entry after its commit.
    pub fn add(&mut self, entry: EntryRecord) {
        Arc::make_mut(&mut self.entries).insert(entry.seq, Arc::new(entry));
    }

    /// Drops the fingerprints and leverage state (they stay in the metadata).
    pub fn unload(&mut self) {
        self.scores = Scores::of(&self.record.config);
        self.resident = false;
    }

    /// Reloads the fingerprints from the metadata if they were dropped. A shared metadata may
    /// be ahead of this state: fingerprints of entries it does not know yet are left out, and
    /// an entry whose fingerprint is gone (removed by another server) is `Error::Stale`.
    pub fn ensure_resident(&mut self, metadata: &dyn Metadata) -> Result<()> {
        if self.resident {
            return Ok(());
        }
        let name = self.record.name.clone();
        let mut fps = metadata.fingerprints(&name)?;
        fps.retain(|(seq, _)| self.entries.contains_key(seq));
        if fps.len() != self.entries.len() {
            let msg = format!(
                "codebook `{name}`: {} entries but {} of their fingerprints in the metadata",
                self.entries.len(),
                fps.len()
            );
            return Err(match metadata.shared() {
                Some(_) => Error::Stale(msg),
                None => Error::Internal(msg),
            });
        }
        let mut scores = Scores::of(&self.record.config);
        for (seq, z) in &fps {
            scores
                .insert(*seq, z)
                .map_err(|e| Error::Internal(format!("codebook `{name}` entry {seq}: {e}")))?;
        }
        self.scores = scores;
        self.resident = true;
        Ok(())
    }

    /// Drops an entry from memory after its deletion was committed.
    pub fn forget(&mut self, seq: u64) {
        Arc::make_mut(&mut self.entries).remove(&seq);
        self.scores.remove(seq);
    }
}

/// The schema `record` names, read from its chunk.
fn load_schema(chunks: &dyn ChunkStore, record: &CodebookRecord) -> Result<Option<Arc<Schema>>> {
    match &record.schema {
        Some(id) => Ok(Some(Arc::new(load_json_chunk(chunks, id, "schema")?))),
        None => Ok(None),
    }
}

/// The fingerprint matrix (rows in seq order) and its leverage state, as the writer keeps
/// them; readers see them through a [`ScoreView`].
///
/// The codebook's own parameters (center false) are kept current by the incremental engine of
/// `math::incremental` once the codebook has [`engine_min_rows`] rows; below that, and for
/// overrides or `center: true`, scores are computed from scratch (the dual form is cheap while
/// n is small). Inserts only append: the engine takes the new rows in at the next eviction
/// choice or view, so a bulk load at open costs one O(n d^2) build instead of n updates.
///
/// Z (a list of shared rows), the seqs and the engine sit behind `Arc`s that the published
/// view shares: the first change after a publication copies the lists (a pointer per row, a
/// seq per entry; never a fingerprint) and, when the view holds it, the engine (`Arc::make_mut`;
/// see `view` for when it does), and readers of the old view keep theirs untouched.
pub(crate) struct Scores {
    d: usize,
    seqs: Arc<Vec<u64>>,
    z: Arc<Vec<Row>>,
    own: LeverageParams,
    /// The codebook's capacity: at it, the engine is kept at the current shift (see `view`).
    capacity: Option<usize>,
    engine: Option<Arc<Incremental>>,
    /// Trailing rows of `z` not yet taken into the engine.
    pending: usize,
    /// The view of the current rows, once made; dropped by any change.
    view: Option<Arc<ScoreView>>,
    /// Held by a view's reader while it scores every row (see `ScoreView::scores`).
    rescoring: Arc<Mutex<()>>,
    /// The engine's refresh of P, computing on a thread of its own (see `tend_refresh`).
    refresh: Option<Receiver<FreshInverse>>,
}

/// Appends to a list a published view may share: a shared list is copied with room for just
/// the new item (`Arc::make_mut` would copy it at its length and the push then reallocate it
/// at twice that: two copies, and the list kept at twice its size).
fn push_shared<T: Clone>(list: &mut Arc<Vec<T>>, item: T) {
    if let Some(own) = Arc::get_mut(list) {
        own.push(item);
        return;
    }
    let mut copy = Vec::with_capacity(list.len() + 1);
    copy.extend_from_slice(list);
    copy.push(item);
    *list = Arc::new(copy);
}

/// Below this many rows the engine is not kept. Balances the engine's O(d^3) builds (amortised
/// over about 0.05 n inserts with `rows`) against a from-scratch dual-form scoring (O(n^2 d)):
/// n^3 ~ 20 d^2, about 280 rows at d = 1024. It also keeps the 16 MiB fixed cost off small
/// codebooks.
pub(crate) fn engine_min_rows(d: usize) -> usize {
    (((20 * d * d) as f64).cbrt().ceil() as usize).max(8)
}

impl Scores {
    pub fn new(d: usize, own: LeverageParams, capacity: Option<u64>) -> Scores {
        Scores {
            d,
            seqs: Default::default(),
            z: Default::default(),
            own,
            capacity: capacity.map(|c| c as usize),
            engine: None,
            pending: 0,
            view: None,
            rescoring: Default::default(),
            refresh: None,
        }
    }

    /// No rows yet, for a codebook of config `c`.
    fn of(c: &CodebookConfig) -> Scores {
        Scores::new(c.fingerprint_dim, c.leverage_params(), c.capacity)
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
        push_shared(&mut self.seqs, seq);
        push_shared(&mut self.z, Row::from(z));
        self.pending += 1;
        self.view = None;
        Ok(())
    }

    pub fn remove(&mut self, seq: u64) {
        let Ok(i) = self.seqs.binary_search(&seq) else {
            return;
        };
        let d = self.d;
        self.view = None;
        let n_before = self.seqs.len();
        // Without an engine every row is pending; with one, only the trailing `pending` rows are.
        let unseen = i >= n_before - self.pending;
        if !unseen && self.sync().is_err() {
            self.drop_engine();
        }
        let unseen = i >= n_before - self.pending;
        let row = Arc::make_mut(&mut self.z).remove(i);
        Arc::make_mut(&mut self.seqs).remove(i);
        let n = n_before - 1;
        if unseen {
            self.pending -= 1;
        } else if let Some(e) = &mut self.engine {
            if n < engine_min_rows(d) / 2 || Arc::make_mut(e).remove(&self.z, n, i, &row).is_err() {
                // Small again, or a rebuild failed: drop the state; it is rebuilt when needed.
                self.drop_engine();
            }
        }
        self.tend_refresh();
    }

    fn drop_engine(&mut self) {
        self.engine = None;
        self.pending = self.seqs.len();
        self.refresh = None;
    }

    /// Takes in a refresh of the engine's P that finished on its thread, and hands a due one
    /// to a new thread: the O(d^3) inversion (about 0.45 s at d = 1024, every d updates) runs
    /// off the writer's lock, and under it only the replay of the updates made meanwhile
    /// (`Incremental::finish_refresh`, O(d^2) each). Called after every change of the engine.
    fn tend_refresh(&mut self) {
        let n = self.seqs.len();
        let Some(e) = &mut self.engine else {
            return;
        };
        if self.pending > 0 {
            return;
        }
        if let Some(rx) = &self.refresh {
            match rx.try_recv() {
                Err(TryRecvError::Empty) => return,
                Err(TryRecvError::Disconnected) => self.refresh = None,
                Ok(fresh) => {
                    self.refresh = None;
                    if Arc::make_mut(e).finish_refresh(fresh, &self.z, n).is_err() {
                        self.drop_engine();
                        return;
                    }
                }
            }
        }
        if !e.refresh_due() {
            return;
        }
        let Some(job) = Arc::make_mut(e).start_refresh() else {
            return;
        };
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let thread = std::thread::Builder::new().name("leverage-refresh".into());
        // Without a thread the engine refreshes inline once the refresh is overdue.
        if thread.spawn(move || tx.send(job.run())).is_ok() {
            self.refresh = Some(rx);
        }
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
                let tuning = Tuning {
                    refresh_elsewhere: true,
                    ..Tuning::default()
                };
                let e = Incremental::new(&self.z, n, self.d, &self.own, tuning)?;
                self.engine = Some(Arc::new(e));
            }
            Some(e) if self.pending > self.d / 4 => Arc::make_mut(e).rebuild(&self.z, n)?,
            Some(e) => {
                let e = Arc::make_mut(e);
                for m in n + 1 - self.pending..=n {
                    e.insert(&self.z[..m], m)?;
                }
            }
        }
        self.pending = 0;
        self.tend_refresh();
        Ok(())
    }

    /// The `k` entries of lowest leverage under the codebook's own parameters, lowest first,
    /// never one `keep` says (the new entry, pinned ones): the eviction choice. From the
    /// engine's bounds when it is kept (only the rows near the bottom are scored exactly),
    /// else from every score.
    pub fn lowest(&mut self, k: usize, keep: impl Fn(u64) -> bool) -> Result<Vec<u64>> {
        let n = self.seqs.len();
        let seqs = self.seqs.clone();
        let exclude = |i: usize| keep(seqs[i]);
        if self.pending == 1 && k == 1 && n >= 4 * self.d {
            // One new row and one eviction, the upload into a full codebook: the insert
            // prepares the removal of the row it will most likely evict (one pass over Z).
            // Preparing reads P (8 d^2 bytes) twice more and saves a pass over Z (4 n d
            // bytes), so it pays from n = 4 d on.
            if let Some(e) = &mut self.engine {
                match Arc::make_mut(e).insert_preparing(&self.z, n, &exclude) {
                    Ok(()) => self.pending = 0,
                    Err(_) => self.drop_engine(),
                }
            }
        }
        if self.sync().is_err() {
            self.drop_engine();
        }
        let rows: Vec<usize> = match &self.engine {
            Some(e) => e
                .bottom(&self.z, n, k, &exclude)?
                .into_iter()
                .map(|(i, _)| i)
                .collect(),
            _ => {
                let scores = exact_scores(&flatten(&self.z), n, self.d, &self.own)?;
                let among: Vec<usize> = (0..n).filter(|&i| !exclude(i)).collect();
                End::Bottom.best(&among, &scores, k)
            }
        };
        Ok(rows.into_iter().map(|i| self.seqs[i]).collect())
    }

    /// The view readers score from: every row taken into the engine first (a failed update
    /// drops the engine, and the view then scores from scratch). A codebook at its capacity
    /// keeps its row count, so the engine is moved to its shift once (`rows`: the shift is
    /// n lambda), and every view after it reads its scores in O(n) instead of each view's
    /// first reader scoring every row.
    pub fn view(&mut self) -> Arc<ScoreView> {
        if let Some(v) = &self.view {
            return v.clone();
        }
        let n = self.seqs.len();
        let at_capacity = self.capacity == Some(n);
        let settled = self.sync().and_then(|()| match &mut self.engine {
            Some(e) if at_capacity => Ok(Arc::make_mut(e).settle(&self.z, n)?),
            _ => Ok(()),
        });
        if settled.is_err() {
            self.drop_engine();
        }
        // Scores the engine keeps current are read now, in O(n); only when they are not (a
        // `rows` codebook growing since its last rebuild) does the view share the engine, for
        // its bounds. Not sharing it spares the copy of P and the Gram at the next change.
        let engine = self.engine.as_ref().filter(|_| self.pending == 0);
        let kept = Kept {
            scores: engine
                .filter(|e| e.scores_are_kept())
                .and_then(|e| e.scores(&self.z, n).ok()),
            engine: engine.filter(|e| !e.scores_are_kept()).cloned(),
            engine_bytes: engine.map_or(0, |e| e.heap_bytes()),
            rescoring: self.rescoring.clone(),
        };
        let (seqs, z) = (self.seqs.clone(), self.z.clone());
        let v = Arc::new(ScoreView::new(self.d, self.own, seqs, z, kept));
        self.view = Some(v.clone());
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::leverage::Normalization;
    use crate::math::rng::Rng;
    use crate::math::select::top_leverage;

    fn close(got: &[f64], want: &[f64], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 1e-9 * w.abs(), "{what}: {g} vs {w}");
        }
    }

    /// Inserts and deletes across the engine threshold (both ways), deletes of rows the engine
    /// has not taken in yet, eviction choices and override queries, all checked against a
    /// from-scratch score; and views taken earlier keep answering for their own rows.
    #[test]
    fn views_and_eviction_choices_match_exact_across_engine_build_and_drop() {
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
            let mut s = Scores::new(d, own, None);
            let mut r = Rng::new(11);
            let mut seq = 0;
            let mut old: Option<(Arc<ScoreView>, Vec<f64>)> = None;
            for step in 0..(4 * min) {
                let grow = step < 2 * min || step % 3 == 0;
                if grow || s.seqs.len() < 2 {
                    seq += 1;
                    let z: Vec<f32> = (0..d).map(|_| r.normal() as f32).collect();
                    s.insert(seq, &z).unwrap();
                } else {
                    // Oldest, newest (possibly not yet taken in) or random.
                    let seqs = s.seqs.to_vec();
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
                let n = s.seqs.len();
                let want = exact_scores(&flatten(&s.z), n, d, &own).unwrap();
                let seqs = s.seqs.to_vec();
                if n >= 2 {
                    // Lowest first, never the newest: the reverse of the selection order.
                    let newest = *seqs.last().unwrap();
                    let order = top_leverage(&seqs, &want, n).unwrap();
                    let want_low: Vec<u64> = order
                        .iter()
                        .rev()
                        .map(|&i| seqs[i])
                        .filter(|&q| q != newest)
                        .take(2)
                        .collect();
                    assert_eq!(
                        s.lowest(2, |q| q == newest).unwrap(),
                        want_low,
                        "step {step}"
                    );
                }
                let view = s.view();
                let want_top = top_leverage(&seqs, &want, 3).unwrap();
                let got_top = view.top(&own, 3).unwrap();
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
                    close(&view.scores(&own).unwrap(), &want, "all scores");
                    let other = LeverageParams { lambda: 0.5, ..own };
                    close(
                        &view.scores(&other).unwrap(),
                        &exact_scores(&flatten(&s.z), n, d, &other).unwrap(),
                        "override",
                    );
                }
                // A view taken before the last changes still scores its own rows.
                if let Some((v, w)) = old.take() {
                    close(&v.scores(&own).unwrap(), &w, "an earlier view");
                }
                old = Some((view, want));
                assert_eq!(
                    s.engine.is_some(),
                    !center && (s.engine.is_some() && n >= min / 2 || n >= min),
                    "step {step} n {n}"
                );
            }
            let (fingerprints, engine) = s.view().memory_bytes();
            assert!(fingerprints >= 4 * d * s.seqs.len());
            assert!(center || engine >= 8 * 2 * d * d, "the engine was built");
        }
    }

    /// A full codebook evicting on every insert: each view's scores are the engine's kept
    /// values, ready at publication, and still exact.
    #[test]
    fn at_capacity_views_have_their_scores_ready_and_exact() {
        let d = 4;
        let own = LeverageParams {
            lambda: 1e-2,
            normalization: Normalization::Rows,
            center: false,
            top_k: 3,
        };
        // Capacities where the growth's last rebuild did and did not fall on the capacity.
        for cap in (3 * engine_min_rows(d))..(3 * engine_min_rows(d) + 4) {
            let mut s = Scores::new(d, own, Some(cap as u64));
            let mut r = Rng::new(5);
            for seq in 1..=(3 * cap as u64) {
                let z: Vec<f32> = (0..d).map(|_| r.normal() as f32).collect();
                s.insert(seq, &z).unwrap();
                if s.seqs.len() > cap {
                    for victim in s.lowest(1, |q| q == seq).unwrap() {
                        s.remove(victim);
                    }
                }
                // Views while it grows too: the engine is built, and its shift set, below
                // capacity.
                let view = s.view();
                if s.seqs.len() < cap {
                    continue;
                }
                assert!(view.scores_ready(), "cap {cap} seq {seq}");
                // Each change copied the shared lists once, at their size.
                assert!(s.z.capacity() <= cap + 1 && s.seqs.capacity() <= cap + 1);
                let want = exact_scores(&flatten(&s.z), cap, d, &own).unwrap();
                close(&view.scores(&own).unwrap(), &want, "at capacity");
            }
            // The evictions took their dots from their inserts (cap >= 4 d).
            let folded = s.engine.as_ref().map_or(0, |e| e.stats().folded);
            assert!(folded > cap, "cap {cap}: {folded} evictions folded");
        }
    }
}
