//! What readers see: an immutable snapshot of a codebook, published by its writer after every
//! change, so that reads (leverage, select, the entry listing and GETs, downloads, the merge
//! plan) never wait for an upload's I/O or an eviction's scoring.
//!
//! The writer holds the codebook's lock ([`super::Writer`]), changes its [`State`], and on
//! letting go swaps a new `Arc<Snapshot>` in (the swap is the only moment readers and writers
//! touch the same lock, and it copies no data: the snapshot shares the entry map, Z and the
//! engine through `Arc`s, see [`super::state::Scores`]). An upload publishes after its index
//! commit and before its answer, so a client's next read sees its own write; a half-done
//! upload is never in a snapshot.
//!
//! Scores are computed once per snapshot and shared by every reader of it: the full score
//! vector for the codebook's own parameters (an O(n) read of the engine's kept values when its
//! shift is current, which the writer does at publication), and a small memo of top-k answers,
//! override scorings and rendered `GET .../leverage` bodies. The body is the memo that matters
//! for a large codebook: 100,000 scores are about 4 MB of JSON, whose rendering costs far more
//! than the scores' O(n) read, so it is done once per snapshot and every reader of that
//! snapshot sends the same bytes.
//!
//! Chunks outlive a snapshot only while pinned: a reader pins what it will read, then checks
//! that the checkpoint is still held by the newest snapshot ([`super::Service::pinned_manifest`]); a stale
//! snapshot makes it read again from a newer one.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use bytes::Bytes;

use super::records::{CodebookRecord, EntryRecord, Schema};
use super::{Codebook, Error, Result, Service};
use crate::math::incremental::{flatten, Incremental, Row};
use crate::math::leverage::{exact_scores, LeverageParams};
use crate::math::select::top_leverage;
use crate::math::MathError;

/// A codebook's entries by seq.
pub(crate) type Entries = BTreeMap<u64, Arc<EntryRecord>>;

/// One committed state of a codebook.
pub(crate) struct Snapshot {
    pub record: CodebookRecord,
    pub schema: Option<Arc<Schema>>,
    pub entries: Arc<Entries>,
    /// None while the fingerprints are not in memory (the memory budget dropped them).
    pub scores: Option<Arc<ScoreView>>,
    /// Heap bytes of the codebook's projection matrix, for `/metrics`.
    pub projection_bytes: u64,
    /// A commit's outcome is unknown, so memory may name chunks the metadata released: what a
    /// reader pins from this snapshot is not vouched for (see `Service::pinned_manifest`).
    pub uncertain: bool,
}

impl Snapshot {
    pub fn entry(&self, seq: u64) -> Result<&EntryRecord> {
        entry_in(&self.entries, &self.record.name, seq)
    }

    /// The view of a snapshot taken with the fingerprints in memory.
    pub fn scores(&self) -> Result<&ScoreView> {
        self.scores.as_deref().ok_or_else(|| {
            Error::Internal(format!(
                "codebook `{}`: scores read from a snapshot without fingerprints",
                self.record.name
            ))
        })
    }
}

pub(crate) fn entry_in<'a>(entries: &'a Entries, name: &str, seq: u64) -> Result<&'a EntryRecord> {
    entries
        .get(&seq)
        .map(|e| &**e)
        .ok_or_else(|| Error::EntryNotFound {
            codebook: name.to_string(),
            seq,
        })
}

/// Heap bytes a row costs besides its values: its pointer in the list and the `Arc`'s counts.
const ROW_OVERHEAD: usize = 32;

/// Snapshots a pinning read tries before it reads under the writer's lock.
const STALE_ATTEMPTS: usize = 4;

impl Service {
    /// Runs `read` on the newest snapshot of codebook `name` (with its fingerprints in memory
    /// when `resident`) until the chunks it pins are still held (`read` answers None when
    /// not: the snapshot went stale while it pinned). After a few stale snapshots it reads once
    /// under the writer's lock, where nothing the snapshot names can be released, so a read
    /// always ends even while writers evict as fast as it pins.
    pub(crate) fn read_pinned<T>(
        &self,
        name: &str,
        resident: bool,
        mut read: impl FnMut(&Codebook, &Snapshot) -> Result<Option<T>>,
    ) -> Result<T> {
        for _ in 0..STALE_ATTEMPTS {
            let cb = self.codebook(name)?;
            let snapshot = if resident {
                self.read_resident(&cb)?
            } else {
                cb.read()
            };
            if let Some(t) = read(&cb, &snapshot)? {
                return Ok(t);
            }
        }
        let cb = self.codebook(name)?;
        let mut writer = if resident {
            self.write_resident(&cb)?
        } else {
            self.writer(&cb)?
        };
        let snapshot = writer.publish();
        read(&cb, &snapshot)?.ok_or_else(|| {
            Error::Internal(format!(
                "codebook `{name}`: a stored checkpoint is not referenced although its entry is committed"
            ))
        })
    }
}

/// A top-k answer: (index into the seqs, score) in selection order.
pub(crate) type Top = Vec<(usize, f64)>;

/// Override scorings and top-k answers kept per snapshot (a few: dashboards ask the same).
const MEMO_SCORES: usize = 4;
const MEMO_TOPS: usize = 8;
const MEMO_BODIES: usize = 2;

#[derive(Default)]
struct Memo {
    scores: Vec<(LeverageParams, Arc<Vec<f64>>)>,
    tops: Vec<(LeverageParams, usize, Arc<Top>)>,
    /// Rendered `GET .../leverage` answers, by parameters and k.
    bodies: Vec<(LeverageParams, usize, Bytes)>,
}

/// What the writer's engine gives a view: the own scores when it keeps them current, else the
/// engine itself (for its bounds), and its size.
pub(crate) struct Kept {
    pub scores: Option<Vec<f64>>,
    pub engine: Option<Arc<Incremental>>,
    pub engine_bytes: usize,
    /// Shared by every view of the codebook: see [`ScoreView::scores`].
    pub rescoring: Arc<Mutex<()>>,
}

/// The fingerprints of one snapshot (rows in seq order) and what scores them.
pub(crate) struct ScoreView {
    d: usize,
    own: LeverageParams,
    seqs: Arc<Vec<u64>>,
    z: Arc<Vec<Row>>,
    /// Holds every row, when the own scores need its bounds (see `Scores::view`); None
    /// otherwise: override scorings then start from Z.
    engine: Option<Arc<Incremental>>,
    /// Heap bytes of the writer's engine, shared or not (for the memory budget and `/metrics`).
    engine_bytes: usize,
    /// Scores for the codebook's own parameters, computed once (concurrent first readers wait
    /// for the one computing them instead of repeating the work).
    own_scores: OnceLock<std::result::Result<Arc<Vec<f64>>, MathError>>,
    memo: Mutex<Memo>,
    rescoring: Arc<Mutex<()>>,
    /// Held while the own parameters' body is rendered (see [`ScoreView::rendered`]).
    rendering: Mutex<()>,
}

impl ScoreView {
    /// A view of rows `z` (seqs `seqs`) with what the writer's engine gives it.
    pub fn new(
        d: usize,
        own: LeverageParams,
        seqs: Arc<Vec<u64>>,
        z: Arc<Vec<Row>>,
        kept: Kept,
    ) -> ScoreView {
        let own_scores = OnceLock::new();
        if let Some(s) = kept.scores {
            let _ = own_scores.set(Ok(Arc::new(s)));
        }
        ScoreView {
            d,
            own,
            seqs,
            z,
            engine: kept.engine,
            engine_bytes: kept.engine_bytes,
            own_scores,
            memo: Mutex::default(),
            rescoring: kept.rescoring,
            rendering: Mutex::default(),
        }
    }

    pub fn len(&self) -> usize {
        self.seqs.len()
    }

    pub fn seqs(&self) -> &[u64] {
        &self.seqs
    }

    /// Z as one row-major block, copied (for the scorings and selections that take one).
    pub fn z_block(&self) -> Vec<f32> {
        flatten(&self.z)
    }

    pub fn dim(&self) -> usize {
        self.d
    }

    pub fn fingerprint(&self, seq: u64) -> Option<&[f32]> {
        let i = self.seqs.binary_search(&seq).ok()?;
        Some(&self.z[i])
    }

    /// (fingerprints: Z, seqs and the own scores; engine: P, the Gram and per-row vectors), in
    /// heap bytes. Arithmetic on capacities only, so `/metrics` can ask on every scrape.
    pub fn memory_bytes(&self) -> (usize, usize) {
        let scores = match self.own_scores.get() {
            Some(Ok(s)) => 8 * s.capacity(),
            _ => 0,
        };
        let bodies: usize = self.memo().bodies.iter().map(|b| b.2.len()).sum();
        (
            (4 * self.d + ROW_OVERHEAD) * self.z.len() + 8 * self.seqs.capacity() + scores + bodies,
            self.engine_bytes,
        )
    }

    /// Whether the scores for the codebook's own parameters were computed already.
    #[cfg(test)]
    pub fn scores_ready(&self) -> bool {
        self.own_scores.get().is_some()
    }

    /// Whether the engine serves `params`.
    fn kept(&self, params: &LeverageParams) -> bool {
        *params == self.own && !params.center
    }

    /// Scores of every row, in seq order. A scoring of every row (O(n d^2 + d^3) once the
    /// engine is kept) runs one at a time per codebook, whichever snapshots its readers hold:
    /// readers of a codebook that changes faster than it can be rescored queue for a core
    /// instead of taking all of them from its writer.
    pub fn scores(&self, params: &LeverageParams) -> Result<Arc<Vec<f64>>> {
        let n = self.len();
        if self.kept(params) {
            let computed = self.own_scores.get_or_init(|| {
                let _one = lock(&self.rescoring);
                let s = match &self.engine {
                    Some(e) => e.scores(&self.z, n),
                    None => exact_scores(&self.z_block(), n, self.d, params),
                };
                s.map(Arc::new)
            });
            return Ok(computed.clone()?);
        }
        let memoised = || {
            let memo = self.memo();
            memo.scores
                .iter()
                .find(|m| m.0 == *params)
                .map(|m| m.1.clone())
        };
        if let Some(s) = memoised() {
            return Ok(s);
        }
        let _one = lock(&self.rescoring);
        if let Some(s) = memoised() {
            return Ok(s);
        }
        let s = Arc::new(match &self.engine {
            Some(e) if !params.center => e.gram().scores(&self.z_block(), n, params)?,
            _ => exact_scores(&self.z_block(), n, self.d, params)?,
        });
        remember(&mut self.memo().scores, (*params, s.clone()), MEMO_SCORES);
        Ok(s)
    }

    /// The k best rows in selection order (highest score first, equal scores larger seq
    /// first: `GET .../leverage` in api/openapi.yaml) with their scores. With the codebook's
    /// own parameters and no full scores at hand, the engine's bounds spare scoring every row.
    pub fn top(&self, params: &LeverageParams, k: usize) -> Result<Arc<Top>> {
        if let Some(t) = self.memo().tops.iter().find(|m| m.0 == *params && m.1 == k) {
            return Ok(t.2.clone());
        }
        let engine = self.engine.as_ref().filter(|_| self.kept(params));
        let top = match engine {
            Some(e) if self.own_scores.get().is_none() => e.top(&self.z, self.len(), k)?,
            _ => {
                let s = self.scores(params)?;
                top_leverage(&self.seqs, &s, k)?
                    .into_iter()
                    .map(|i| (i, s[i]))
                    .collect()
            }
        };
        let top = Arc::new(top);
        remember(&mut self.memo().tops, (*params, k, top.clone()), MEMO_TOPS);
        Ok(top)
    }

    /// The answer `render` gives for (params, k), rendered once per snapshot: concurrent first
    /// readers of the own parameters wait for the one rendering it instead of repeating the
    /// work (overrides may render twice; their scorings are memoised and serialised anyway).
    pub fn rendered(
        &self,
        params: &LeverageParams,
        k: usize,
        render: impl FnOnce() -> Result<Bytes>,
    ) -> Result<Bytes> {
        let memoised = || {
            let memo = self.memo();
            let hit = memo.bodies.iter().find(|m| m.0 == *params && m.1 == k);
            hit.map(|m| m.2.clone())
        };
        if let Some(b) = memoised() {
            return Ok(b);
        }
        // Only the own parameters' first readers wait for each other: an override's rendering
        // holds a full rescoring (which queues on `rescoring` anyway), and the own body's
        // readers must not wait behind it.
        let _one = self.kept(params).then(|| lock(&self.rendering));
        if let Some(b) = memoised() {
            return Ok(b);
        }
        let body = render()?;
        remember(
            &mut self.memo().bodies,
            (*params, k, body.clone()),
            MEMO_BODIES,
        );
        Ok(body)
    }

    fn memo(&self) -> MutexGuard<'_, Memo> {
        lock(&self.memo)
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Adds `item` to a small memo, dropping the oldest beyond `cap`.
fn remember<T>(memo: &mut Vec<T>, item: T, cap: usize) {
    if memo.len() >= cap {
        memo.remove(0);
    }
    memo.push(item);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::leverage::Normalization;

    fn view() -> ScoreView {
        let own = LeverageParams {
            lambda: 1e-2,
            normalization: Normalization::Rows,
            center: false,
            top_k: 2,
        };
        let kept = Kept {
            scores: Some(vec![0.5, 0.25]),
            engine: None,
            engine_bytes: 0,
            rescoring: Arc::default(),
        };
        let z = Arc::new(vec![
            Row::from(vec![1.0f32, 0.0]),
            Row::from(vec![0.0f32, 1.0]),
        ]);
        ScoreView::new(2, own, Arc::new(vec![3, 7]), z, kept)
    }

    #[test]
    fn a_body_is_rendered_once_per_parameters_and_k_and_counted_in_memory() {
        let v = view();
        let own = v.own;
        let calls = std::cell::Cell::new(0);
        let render = |tag: &'static str| {
            calls.set(calls.get() + 1);
            Ok(Bytes::from(tag))
        };
        let before = v.memory_bytes().0;
        assert_eq!(v.rendered(&own, 5, || render("a")).unwrap(), "a");
        assert_eq!(v.rendered(&own, 5, || render("b")).unwrap(), "a");
        assert_eq!(calls.get(), 1);
        assert_eq!(v.memory_bytes().0, before + 1);
        // Another k, or other parameters, is another body.
        assert_eq!(v.rendered(&own, 4, || render("c")).unwrap(), "c");
        let other = LeverageParams { lambda: 0.5, ..own };
        assert_eq!(v.rendered(&other, 5, || render("d")).unwrap(), "d");
        assert_eq!(calls.get(), 3);
        // The memo keeps the newest MEMO_BODIES: the first is rendered again.
        assert_eq!(v.rendered(&own, 5, || render("e")).unwrap(), "e");
        // A failed rendering is not kept.
        let failed = v.rendered(&own, 9, || Err(Error::Internal("no".into())));
        assert!(failed.is_err());
        assert_eq!(v.rendered(&own, 9, || render("f")).unwrap(), "f");
    }
}
