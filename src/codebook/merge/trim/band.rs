//! The band pass: a sample places a band around each cut, one pass keeps the keys inside the
//! band, and the cut is selected among them in memory (see the module doc of `trim`).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};

use super::{parallel, Deltas, EqualCounts, Layout};
use crate::codebook::merge::MergeJob;
use crate::codebook::Result;
use crate::math::merge::{trim_keys, TrimBand, TrimCut, TrimPlan, TrimShare};
use crate::math::rng::Rng;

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
    /// The cuts one [`TrimBand`] pass finds (and those the share alone decides); the others
    /// stay None.
    pub(super) fn band_cuts(
        &self,
        l: &Layout,
        share: TrimShare,
        threads: usize,
        cuts: &mut [Option<TrimCut>],
        equal: &mut EqualCounts,
    ) -> Result<()> {
        let budget = self.svc.limits.trim_memory_bytes / KEY_BYTES as u64;
        let bands = self.plan_bands(l, share, threads, budget, cuts)?;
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
        share: TrimShare,
        threads: usize,
        budget: u64,
        cuts: &mut [Option<TrimCut>],
    ) -> Result<Vec<Option<TrimBand>>> {
        let k = self.selected.len();
        let mut bands: Vec<Option<TrimBand>> = vec![None; cuts.len()];
        let mut expected = 0.0;
        for (f, mut sample) in self.samples(l, threads, budget)?.into_iter().enumerate() {
            let numel = l.groups[f / k].1;
            match TrimBand::plan(numel, share, sample.as_deref_mut())? {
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
