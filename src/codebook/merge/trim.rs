//! Where `ties` trimming cuts (density < 1): one cut per checkpoint and group (a tensor, or the
//! whole model with `trim: model`), found with passes over the stored chunks in bounded memory
//! before the merge pass runs. The maths is in `math::merge`; this runs it over the store.
//!
//! Most cuts take one pass ([`TrimBand`]): a sample of about 1 in [`SAMPLE_EVERY`] elements
//! (read with `ChunkStore::read_ranges`, a few small reads per chunk) places a band around
//! each cut, one pass keeps the keys inside the band, and the cut is selected among them in
//! memory. A band that misses its cut, or whose keys would take more than
//! `Limits::trim_memory_bytes` in all, falls back to the exact radix passes ([`TrimFinder`],
//! three for 32-bit keys, six for F64) and, when equal keys straddle the cut, a counting pass.
//! Both ways give the same cut, so the output never depends on the sample; the metrics count
//! which way each cut took.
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
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};

use super::{piece_bytes, MergeJob, Piece, TrimScope};
use crate::codebook::{Error, Result};
use crate::math::dtype::FloatDtype;
use crate::math::merge::{
    key_bits, trim_keys, TrimBand, TrimCut, TrimFinder, TrimPass, TrimPlan, TrimState, TRIM_BUCKETS,
};
use crate::math::rng::Rng;
use crate::math::MathError;
use crate::store::{Check, ChunkReader};

/// Groups of at most this many elements need no sample: their band holds every key.
const TRIM_WHOLE: u64 = 1 << 16;
/// One element in this many is sampled (at least [`SAMPLE_MIN`] per group): the sample costs
/// under 1% of a pass, and the band then holds about 10 / sqrt(numel / 128) of the elements.
const SAMPLE_EVERY: u64 = 128;
const SAMPLE_MIN: u64 = 1 << 14;
/// Keys at most in one cut's sample (8 MiB): a larger sample narrows the band less and less.
const SAMPLE_MAX: u64 = 1 << 20;
/// Elements per sampled run (1 KiB of F32): one small read each from the input and the base.
const SAMPLE_RUN: u64 = 256;

/// Bytes the band keeps per key.
const KEY_BYTES: usize = std::mem::size_of::<i64>();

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

/// The keys a band pass kept inside each band per (unit, input), with the zeros of chunks
/// equal to the base's that the band holds but that were not listed.
type Kept = HashMap<(usize, usize), (Vec<i64>, u64)>;

/// What the band pass found, per finder: keys above the band, and whether it outgrew the
/// budget (and stopped collecting); per (unit, input): the keys inside the band.
struct BandKeys {
    above: HashMap<usize, u64>,
    kept: Kept,
    over: Vec<AtomicBool>,
}

impl MergeJob {
    /// The trim states of every merged piece among `pieces`, one per input, with the cut of
    /// each input taken over its group in flat order.
    pub(super) fn trim_states(
        &self,
        pieces: &[Piece],
        density: f64,
        threads: usize,
    ) -> Result<HashMap<(usize, usize), Vec<TrimState>>> {
        let layout = self.layout(pieces)?;
        let k = self.selected.len();
        let mut cuts: Vec<Option<TrimCut>> = vec![None; layout.groups.len() * k];
        let mut equal = EqualCounts::new();
        self.band_cuts(&layout, density, threads, &mut cuts, &mut equal)?;
        self.radix_cuts(&layout, density, threads, &mut cuts, &mut equal)?;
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

    /// The cuts one [`TrimBand`] pass finds (and those density alone decides); the others
    /// stay None.
    fn band_cuts(
        &self,
        l: &Layout,
        density: f64,
        threads: usize,
        cuts: &mut [Option<TrimCut>],
        equal: &mut EqualCounts,
    ) -> Result<()> {
        let budget = self.svc.limits.trim_memory_bytes / KEY_BYTES as u64;
        let bands = self.plan_bands(l, density, threads, budget, cuts)?;
        if bands.iter().all(Option::is_none) {
            return Ok(());
        }
        let keys = self.collect_bands(l, &bands, threads, budget)?;
        self.resolve_bands(l, &bands, &keys, cuts, equal);
        Ok(())
    }

    /// Places a band around each cut the sample cannot decide alone (the ones it can go to
    /// `cuts`). Bands whose keys the sample says would not fit in the budget (with the ones
    /// before them) go straight to the radix passes: None.
    fn plan_bands(
        &self,
        l: &Layout,
        density: f64,
        threads: usize,
        budget: u64,
        cuts: &mut [Option<TrimCut>],
    ) -> Result<Vec<Option<TrimBand>>> {
        let k = self.selected.len();
        let mut bands: Vec<Option<TrimBand>> = vec![None; cuts.len()];
        let mut expected = 0.0;
        for (f, mut sample) in self.samples(l, threads, budget)?.into_iter().enumerate() {
            let numel = l.groups[f / k].1;
            match TrimBand::plan(numel, density, sample.as_deref_mut())? {
                TrimPlan::Cut(cut) => cuts[f] = Some(cut),
                TrimPlan::Band(band) => {
                    let keys = band.share(sample.as_deref()) * numel as f64;
                    if expected + keys <= budget as f64 {
                        expected += keys;
                        bands[f] = Some(band);
                    } else {
                        self.svc.trim_cuts.passes.fetch_add(1, Relaxed);
                    }
                }
            }
        }
        Ok(bands)
    }

    /// The band pass: the keys above each band and those inside it, per (unit, input). A band
    /// whose keys still outgrow the budget stops collecting and is marked `over`.
    fn collect_bands(
        &self,
        l: &Layout,
        bands: &[Option<TrimBand>],
        threads: usize,
        budget: u64,
    ) -> Result<BandKeys> {
        let k = self.selected.len();
        let used = AtomicUsize::new(0);
        let over: Vec<AtomicBool> = bands.iter().map(|_| AtomicBool::new(false)).collect();
        // Each thread: keys above each band, and the keys inside it per (unit, input) with the
        // unlisted zeros of chunks equal to the base's.
        type Acc = (HashMap<usize, u64>, Kept);
        let parts = parallel(threads, l.units.len(), Acc::default, |(above, kept), u| {
            let g = l.group_of[u];
            let which: Vec<usize> = (0..k)
                .filter(|&i| bands[g * k + i].is_some() && !over[g * k + i].load(Relaxed))
                .collect();
            let (t, j) = l.units[u];
            self.each_delta(t, j, l.numel[u], &which, &mut |i, deltas| {
                let f = g * k + i;
                if over[f].load(Relaxed) {
                    return Ok(());
                }
                let band = bands[f].as_ref().expect("inputs in `which` have a band");
                let (list, zeros) = kept.entry((u, i)).or_default();
                match deltas {
                    Deltas::Piece(dtype, x, b) => {
                        let had = list.len();
                        *above.entry(f).or_default() += band.collect(dtype, x, b, list)?;
                        let grown = list.len() - had;
                        if grown > 0 && (used.fetch_add(grown, Relaxed) + grown) as u64 > budget {
                            over[f].store(true, Relaxed);
                        }
                    }
                    Deltas::Zeros(n) if band.holds_zero() => *zeros += n,
                    Deltas::Zeros(_) => {}
                }
                Ok(())
            })
        })?;
        let mut keys = BandKeys {
            above: HashMap::new(),
            kept: HashMap::new(),
            over,
        };
        for (a, part) in parts {
            for (f, n) in a {
                *keys.above.entry(f).or_default() += n;
            }
            keys.kept.extend(part); // one thread per unit
        }
        Ok(keys)
    }

    /// Selects each band's cut among its keys (into `cuts`, with the equal counts it found);
    /// a band that missed its cut or outgrew the budget leaves it None for the radix passes.
    fn resolve_bands(
        &self,
        l: &Layout,
        bands: &[Option<TrimBand>],
        keys: &BandKeys,
        cuts: &mut [Option<TrimCut>],
        equal: &mut EqualCounts,
    ) {
        let k = self.selected.len();
        for (f, band) in bands.iter().enumerate() {
            let Some(band) = band else { continue };
            let (g, i) = (f / k, f % k);
            let over = keys.over[f].load(Relaxed);
            let resolved = if over {
                None
            } else {
                let units = l.groups[g].2.clone();
                let chunks: Vec<(&[i64], u64)> = units
                    .clone()
                    .map(|u| {
                        keys.kept
                            .get(&(u, i))
                            .map_or((&[][..], 0), |(v, z)| (&v[..], *z))
                    })
                    .collect();
                band.resolve(keys.above.get(&f).copied().unwrap_or(0), &chunks)
                    .map(|(cut, counts)| (cut, units.zip(counts)))
            };
            let way = match resolved {
                Some((cut, counts)) => {
                    cuts[f] = Some(cut);
                    equal.extend(counts.map(|(u, n)| ((u, i), n)));
                    &self.svc.trim_cuts.band
                }
                None => {
                    let t = l.units[l.groups[g].2.start].0;
                    tracing::debug!(
                        tensor = %self.plan[t].name,
                        input = i,
                        outgrew = over,
                        "trim band missed its cut; radix passes instead"
                    );
                    &self.svc.trim_cuts.passes
                }
            };
            way.fetch_add(1, Relaxed);
        }
    }

    /// A sample of each finder's keys, or None for a group of at most [`TRIM_WHOLE`] elements
    /// (held whole by its band). Runs of [`SAMPLE_RUN`] elements, one in each stretch of the
    /// group at a pseudo-random place (so they do not line up with rows), read on their own.
    fn samples(&self, l: &Layout, threads: usize, budget: u64) -> Result<Vec<Option<Vec<i64>>>> {
        let k = self.selected.len();
        let runs = sample_runs(l, k, budget);
        let chunks = self.svc.chunks();
        let parts = parallel(
            threads,
            l.units.len(),
            HashMap::<usize, Vec<i64>>::new,
            |acc, u| {
                if runs[u].is_empty() {
                    return Ok(());
                }
                let (t, j) = l.units[u];
                let plan = &self.plan[t];
                let (dtype, base) = self.float_and_base(t)?;
                let size = dtype.size() as u64;
                let bytes: Vec<(u64, usize)> = runs[u]
                    .iter()
                    .map(|&(at, n)| (at * size, (n * size) as usize))
                    .collect();
                let b = chunks.read_ranges(&base[j], &bytes)?;
                let g = l.group_of[u];
                for i in 0..k {
                    let keys = acc.entry(g * k + i).or_default();
                    if plan.chunks[i][j] == base[j] {
                        keys.resize(keys.len() + b.len() / size as usize, 0);
                    } else {
                        let x = chunks.read_ranges(&plan.chunks[i][j], &bytes)?;
                        trim_keys(dtype, &x, &b, keys).map_err(|e| self.trim_error(t, e))?;
                    }
                }
                Ok(())
            },
        )?;
        let mut samples: Vec<Option<Vec<i64>>> = (0..l.groups.len() * k)
            .map(|f| (l.groups[f / k].1 > TRIM_WHOLE).then(Vec::new))
            .collect();
        for part in parts {
            for (f, keys) in part {
                samples[f].get_or_insert_with(Vec::new).extend(keys);
            }
        }
        Ok(samples)
    }

    /// The exact radix passes for the cuts still None, then the counting pass for those whose
    /// equal keys straddle the cut.
    fn radix_cuts(
        &self,
        l: &Layout,
        density: f64,
        threads: usize,
        cuts: &mut [Option<TrimCut>],
        equal: &mut EqualCounts,
    ) -> Result<()> {
        let k = self.selected.len();
        let mut finders = cuts
            .iter()
            .enumerate()
            .map(|(f, cut)| match cut {
                Some(_) => Ok(None),
                None => TrimFinder::new(l.groups[f / k].0, l.groups[f / k].1, density).map(Some),
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let found: Vec<usize> = (0..finders.len())
            .filter(|&f| finders[f].is_some())
            .collect();
        if found.is_empty() {
            return Ok(());
        }
        while finders.iter().flatten().any(|f| f.pass_needed()) {
            let passes: Vec<Option<TrimPass>> = finders
                .iter()
                .map(|f| f.as_ref().and_then(|f| f.pass().ok()))
                .collect();
            let mut totals = self.histograms(l, &passes, threads)?;
            for (f, finder) in finders.iter_mut().enumerate() {
                let Some(finder) = finder.as_mut().filter(|f| f.pass_needed()) else {
                    continue;
                };
                let total = totals.remove(&f).unwrap_or_else(|| vec![0; TRIM_BUCKETS]);
                finder.add(&total, l.groups[f / k].1)?;
                finder.end_pass()?;
            }
        }
        for (f, finder) in finders.into_iter().enumerate() {
            if let Some(finder) = finder {
                cuts[f] = Some(finder.finish()?);
            }
        }
        // Equal keys straddling a cut: how many each chunk holds decides its state.
        let counting: Vec<usize> = found
            .into_iter()
            .filter(|&f| cuts[f].is_some_and(|c| c.needs_equal_counts()))
            .collect();
        if !counting.is_empty() {
            self.count_equal(l, threads, cuts, &counting, equal)?;
        }
        Ok(())
    }

    /// One radix pass: the histogram of each finder that has a pass, summed over its group.
    fn histograms(
        &self,
        l: &Layout,
        passes: &[Option<TrimPass>],
        threads: usize,
    ) -> Result<HashMap<usize, Vec<u64>>> {
        let k = self.selected.len();
        // Each thread: one histogram per (group, input) it meets (at most TRIM_BATCH x K).
        let hists = parallel(
            threads,
            l.units.len(),
            HashMap::<usize, Vec<u64>>::new,
            |acc, u| {
                let g = l.group_of[u];
                let which: Vec<usize> = (0..k).filter(|&i| passes[g * k + i].is_some()).collect();
                let (t, j) = l.units[u];
                self.each_delta(t, j, l.numel[u], &which, &mut |i, deltas| {
                    let f = g * k + i;
                    let pass = passes[f].as_ref().expect("inputs in `which` have a pass");
                    let hist = acc.entry(f).or_insert_with(|| vec![0; TRIM_BUCKETS]);
                    match deltas {
                        Deltas::Piece(dtype, x, b) => pass.histogram(dtype, x, b, hist).map(|_| ()),
                        Deltas::Zeros(n) => {
                            pass.zeros(n, hist);
                            Ok(())
                        }
                    }
                })
            },
        )?;
        let mut totals: HashMap<usize, Vec<u64>> = HashMap::new();
        for (f, h) in hists.into_iter().flatten() {
            match totals.get_mut(&f) {
                Some(total) => total.iter_mut().zip(&h).for_each(|(t, x)| *t += x),
                None => {
                    totals.insert(f, h);
                }
            }
        }
        Ok(totals)
    }

    /// The counting pass: how many keys equal to its cut each (unit, input) of the finders in
    /// `counting` holds.
    fn count_equal(
        &self,
        l: &Layout,
        threads: usize,
        cuts: &[Option<TrimCut>],
        counting: &[usize],
        equal: &mut EqualCounts,
    ) -> Result<()> {
        let k = self.selected.len();
        let per = parallel(
            threads,
            l.units.len(),
            Vec::<((usize, usize), u64)>::new,
            |acc, u| {
                let g = l.group_of[u];
                let which: Vec<usize> =
                    (0..k).filter(|i| counting.contains(&(g * k + i))).collect();
                if which.is_empty() {
                    return Ok(());
                }
                let (t, j) = l.units[u];
                let mut n = vec![0u64; k];
                self.each_delta(t, j, l.numel[u], &which, &mut |i, deltas| {
                    let cut = cuts[g * k + i].as_ref().expect("counted cuts are found");
                    match deltas {
                        Deltas::Piece(dtype, x, b) => n[i] += cut.count_equal(dtype, x, b)?,
                        Deltas::Zeros(z) if cut.threshold() == 0 => n[i] += z,
                        Deltas::Zeros(_) => {}
                    }
                    Ok(())
                })?;
                acc.extend(which.iter().map(|&i| ((u, i), n[i])));
                Ok(())
            },
        )?;
        equal.extend(per.into_iter().flatten());
        Ok(())
    }

    /// A float tensor's dtype and the base's chunks of it.
    fn float_and_base(&self, t: usize) -> Result<(FloatDtype, &[crate::store::ChunkId])> {
        let plan = &self.plan[t];
        let dtype = plan.float.expect("trim units are float");
        let base = plan
            .base
            .as_deref()
            .ok_or_else(|| Error::Internal("ties without base chunks".into()))?;
        Ok((dtype, base))
    }

    fn trim_error(&self, t: usize, e: MathError) -> Error {
        Error::Internal(format!("trimming tensor `{}`: {e}", self.plan[t].name))
    }

    /// Feeds chunk `j` (of `numel` elements) of tensor `t` of each input in `which`, with the
    /// base's, to `f` piece by piece (the base's piece read once for all); an input whose chunk
    /// is the base's has δ = 0 throughout and is not read: `f` gets `numel` instead.
    fn each_delta(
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

/// Where the sample of each unit is read: per unit, the (first element, elements) of its runs.
/// The samples are held together: at most [`SAMPLE_MAX`] keys each, and half the budget over
/// all of them.
fn sample_runs(l: &Layout, k: usize, budget: u64) -> Vec<Vec<(u64, u64)>> {
    let sampled = l.groups.iter().filter(|g| g.1 > TRIM_WHOLE).count() as u64 * k as u64;
    let cap = (budget / 2 / sampled.max(1)).clamp(SAMPLE_RUN, SAMPLE_MAX);
    let mut runs: Vec<Vec<(u64, u64)>> = vec![Vec::new(); l.units.len()];
    for (g, (_, n, units)) in l.groups.iter().enumerate() {
        if *n <= TRIM_WHOLE {
            continue;
        }
        let count = (n / SAMPLE_EVERY)
            .max(SAMPLE_MIN)
            .min(cap)
            .div_ceil(SAMPLE_RUN);
        let stride = n / count; // >= 4 runs' length, as n > TRIM_WHOLE
        let mut rng = Rng::new(0x7217 + g as u64);
        let (mut u, mut first) = (units.start, 0u64); // a unit and its first element
        for r in 0..count {
            let mut at = r * stride + rng.below(stride - SAMPLE_RUN + 1);
            let end = at + SAMPLE_RUN;
            while at < end {
                while first + l.numel[u] <= at {
                    first += l.numel[u];
                    u += 1;
                }
                let take = end.min(first + l.numel[u]) - at;
                runs[u].push((at - first, take));
                at += take;
            }
        }
    }
    runs
}

/// What [`MergeJob::each_delta`] feeds for one input.
enum Deltas<'a> {
    /// A piece of the input's chunk and the same piece of the base's.
    Piece(FloatDtype, &'a [u8], &'a [u8]),
    /// A chunk equal to the base's: this many elements with δ = 0.
    Zeros(u64),
}

/// The callback of [`MergeJob::each_delta`]: input index and what it feeds.
type DeltaSink<'a> = dyn FnMut(usize, Deltas) -> std::result::Result<(), MathError> + 'a;

/// Folds items 0..n into one accumulator per thread (threads take the next item as they free
/// up); returns the accumulators.
fn parallel<A: Send>(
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
