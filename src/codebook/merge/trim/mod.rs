//! Where `ties` trimming cuts (density < 1): one cut per checkpoint and group (a tensor, or the
//! whole model with `trim: model`), found with passes over the stored chunks in bounded memory
//! before the merge pass runs. The maths is in `math::merge`; this runs it over the store.
//!
//! Most cuts take one pass (`band`, with `math::merge::TrimBand`): a sample of about 1 in 128
//! elements (read with `ChunkStore::read_ranges`, a few small reads per chunk) places a band
//! around each cut, one pass keeps the keys inside the band, and the cut is selected among
//! them in memory. A band that misses its cut, or whose keys would take more than
//! `Limits::trim_memory_bytes` in all, falls back to the exact radix passes (`radix`, with
//! `math::merge::TrimFinder`: three for 32-bit keys, six for F64) and, when equal keys
//! straddle the cut, a counting pass. Both ways give the same cut, so the output never
//! depends on the sample; the metrics count which way each cut took.
//!
//! The caller has asked the store for every chunk of the batch beforehand (the sample touches
//! them all; read whole and in order, cold ones come faster than by its small reads), so the
//! passes here ask for nothing more.
//!
//! These passes read without verifying hashes: the merge pass reads the same bytes and
//! verifies them before any of its output is sent, so a corrupted chunk still fails the merge.
//! A chunk equal to the base's has δ = 0 throughout and is counted, not read.

use std::collections::HashMap;
use std::ops::Range;

use super::{piece_bytes, MergeJob, Piece, TrimScope};
use crate::codebook::{Error, Result};
use crate::math::dtype::FloatDtype;
use crate::math::merge::{key_bits, TrimCut, TrimShare, TrimState};
use crate::math::MathError;
use crate::store::{Check, ChunkReader};

mod band;
mod radix;

/// The float chunks ("units") of one trimming batch, in flat order, each in a group with its
/// own cut per input: its tensor, or the whole model. Finder `g * k + i` is input i's cut in
/// group g.
struct Layout {
    /// (tensor, chunk) of each unit, and its element count.
    units: Vec<(usize, usize)>,
    numel: Vec<u64>,
    group_of: Vec<usize>,
    /// Each group's key width, element count, and units.
    groups: Vec<(u32, u64, Range<usize>)>,
}

/// How many keys equal to its input's cut each (unit, input) holds.
type EqualCounts = HashMap<(usize, usize), u64>;

impl MergeJob {
    /// The trim states of every merged piece among `pieces`, one per input, with the cut of
    /// each input (keeping its `share`) taken over its group in flat order.
    pub(super) fn trim_states(
        &self,
        pieces: &[Piece],
        share: TrimShare,
        threads: usize,
    ) -> Result<HashMap<(usize, usize), Vec<TrimState>>> {
        let layout = self.layout(pieces)?;
        let k = self.selected.len();
        let mut cuts: Vec<Option<TrimCut>> = vec![None; layout.groups.len() * k];
        let mut equal = EqualCounts::new();
        self.band_cuts(&layout, share, threads, &mut cuts, &mut equal)?;
        self.radix_cuts(&layout, share, threads, &mut cuts, &mut equal)?;
        let mut before = vec![0u64; cuts.len()];
        let mut states = HashMap::with_capacity(layout.units.len());
        for (u, &unit) in layout.units.iter().enumerate() {
            let g = layout.group_of[u];
            let mut per = Vec::with_capacity(k);
            for i in 0..k {
                let f = g * k + i;
                let cut =
                    cuts[f].ok_or_else(|| Error::Internal("a trim cut was not found".into()))?;
                per.push(cut.state(before[f]));
                before[f] += equal.get(&(u, i)).copied().unwrap_or(0);
            }
            states.insert(unit, per);
        }
        Ok(states)
    }

    /// The float chunks that count, in flat order; copies of the base count as zeros.
    fn layout(&self, pieces: &[Piece]) -> Result<Layout> {
        let units: Vec<(usize, usize)> = pieces
            .iter()
            .filter_map(|p| match *p {
                Piece::Merge { tensor, j } => Some((tensor, j)),
                Piece::Copy { tensor, j } if self.plan[tensor].float.is_some() => Some((tensor, j)),
                Piece::Copy { .. } => None,
            })
            .collect();
        let mut l = Layout {
            numel: Vec::with_capacity(units.len()),
            group_of: Vec::with_capacity(units.len()),
            groups: Vec::new(),
            units,
        };
        for (u, &(t, j)) in l.units.iter().enumerate() {
            let dtype = self.plan[t].float.expect("float units");
            let new_group = match self.trim {
                TrimScope::Model => u == 0,
                TrimScope::Tensor => u == 0 || l.units[u - 1].0 != t,
            };
            if new_group {
                // Model: one width for all (checked when the merge was planned).
                l.groups.push((key_bits(dtype), 0, u..u));
            }
            let n = self.svc.chunks().len(&self.plan[t].chunks[0][j])? / dtype.size() as u64;
            let group = l.groups.last_mut().expect("a group");
            group.1 += n;
            group.2.end = u + 1;
            l.group_of.push(l.groups.len() - 1);
            l.numel.push(n);
        }
        Ok(l)
    }

    /// A float tensor's dtype and the base's chunks of it.
    pub(super) fn float_and_base(
        &self,
        t: usize,
    ) -> Result<(FloatDtype, &[crate::store::ChunkId])> {
        let plan = &self.plan[t];
        let dtype = plan.float.expect("trim units are float");
        let base = plan
            .base
            .as_deref()
            .ok_or_else(|| Error::Internal("ties without base chunks".into()))?;
        Ok((dtype, base))
    }

    fn trim_error(&self, t: usize, e: MathError) -> Error {
        Error::Internal(format!("a pass over tensor `{}`: {e}", self.plan[t].name))
    }

    /// Feeds chunk `j` (of `numel` elements) of tensor `t` of each input in `which`, with the
    /// base's, to `f` piece by piece (the base's piece read once for all); an input whose chunk
    /// is the base's has δ = 0 throughout and is not read: `f` gets `numel` instead.
    pub(super) fn each_delta(
        &self,
        t: usize,
        j: usize,
        numel: u64,
        which: &[usize],
        f: &mut DeltaSink,
    ) -> Result<()> {
        let plan = &self.plan[t];
        let (dtype, base) = self.float_and_base(t)?;
        let chunks = self.svc.chunks();
        let mut read = Vec::with_capacity(which.len());
        for &i in which {
            if plan.chunks[i][j] == base[j] {
                f(i, Deltas::Zeros(numel)).map_err(|e| self.trim_error(t, e))?;
            } else {
                read.push((
                    i,
                    ChunkReader::open(chunks, &plan.chunks[i][j], Check::None)?,
                ));
            }
        }
        if read.is_empty() {
            return Ok(());
        }
        let mut b = ChunkReader::open(chunks, &base[j], Check::None)?;
        let len = b.len();
        let piece = piece_bytes(read.len()).min(len).max(1);
        for off in (0..len).step_by(piece) {
            let n = piece.min(len - off);
            let bp = b.piece(n)?;
            for (i, x) in read.iter_mut() {
                f(*i, Deltas::Piece(dtype, x.piece(n)?, bp)).map_err(|e| self.trim_error(t, e))?;
            }
        }
        Ok(())
    }
}

/// What [`MergeJob::each_delta`] feeds for one input.
pub(super) enum Deltas<'a> {
    /// A piece of the input's chunk and the same piece of the base's.
    Piece(FloatDtype, &'a [u8], &'a [u8]),
    /// A chunk equal to the base's: this many elements with δ = 0.
    Zeros(u64),
}

/// The callback of [`MergeJob::each_delta`]: input index and what it feeds.
pub(super) type DeltaSink<'a> = dyn FnMut(usize, Deltas) -> std::result::Result<(), MathError> + 'a;

/// Folds items 0..n into one accumulator per thread (threads take the next item as they free
/// up); returns the accumulators.
pub(super) fn parallel<A: Send>(
    threads: usize,
    n: usize,
    init: impl Fn() -> A + Sync,
    step: impl Fn(&mut A, usize) -> Result<()> + Sync,
) -> Result<Vec<A>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads.min(n).max(1))
            .map(|_| {
                scope.spawn(|| {
                    let mut acc = init();
                    loop {
                        let item = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if item >= n {
                            return Ok(acc);
                        }
                        if let Err(e) = step(&mut acc, item) {
                            // The others stop at their next item.
                            next.store(n, std::sync::atomic::Ordering::Relaxed);
                            return Err(e);
                        }
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::Internal("a merge thread panicked".into())))
            })
            .collect()
    })
}
