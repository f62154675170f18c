//! SCE's variance cut in one pass, as `ties`'s trim finds its cuts (`trim::band`, with
//! `math::merge::TrimBand`): a sample of about 1 in 128 elements (runs of 256, read with
//! `ChunkStore::read_ranges`) estimates the share of non-zero variances and places a band of
//! keys around the cut; one pass counts the non-zero keys and those above the band and keeps
//! the keys inside it; the cut is then selected among them in memory, for the count kept that
//! the pass counted. A band that misses its cut (a sample unlike the rest, or a count kept
//! other than the sample's estimate by more than the band's margin), that the sample decides
//! alone (it sees nothing or everything kept) or whose keys outgrow
//! `Limits::trim_memory_bytes` leaves the tensor to the radix passes, which give the same cut:
//! the output never depends on the sample.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};

use super::{BandEqual, Tensors};
use crate::codebook::merge::trim::parallel;
use crate::codebook::merge::MergeJob;
use crate::codebook::{Error, Result};
use crate::math::merge::{sce_band_cut, sce_keys, sce_share, TrimBand, TrimCut, TrimPlan};
use crate::math::rng::Rng;

/// Tensors of at most this many elements need no sample: their band holds every key.
const WHOLE: u64 = 1 << 16;
/// One element in this many is sampled, in runs of [`SAMPLE_RUN`] elements.
const SAMPLE_EVERY: u64 = 128;
const SAMPLE_RUN: u64 = 256;

/// Bytes the band keeps per key.
const KEY_BYTES: u64 = std::mem::size_of::<i64>() as u64;

/// What the band pass found in one tensor: its non-zero keys, those above the band, and per
/// chunk the keys inside it in flat order.
#[derive(Default)]
struct Found {
    nonzero: u64,
    above: u64,
    kept: HashMap<usize, Vec<i64>>,
}

impl MergeJob {
    /// The cuts one band pass finds, with each of their chunks' count of keys equal to the
    /// cut; tensors left out are for the radix passes.
    pub(super) fn sce_band_cuts(
        &self,
        units: &[(usize, usize)],
        tensors: &Tensors,
        select_topk: f64,
        threads: usize,
    ) -> Result<(HashMap<usize, TrimCut>, BandEqual)> {
        let budget = self.svc.limits.trim_memory_bytes / KEY_BYTES;
        let mut starts = HashMap::new();
        for &t in tensors.keys() {
            starts.insert(t, self.chunk_starts(t)?);
        }
        let mut samples = self.sce_samples(units, tensors, &starts, threads)?;
        let mut bands = HashMap::new();
        let mut expected = 0.0;
        for (&t, &(numel, _)) in tensors {
            let mut sample = samples.remove(&t);
            let nonzero = match &sample {
                Some(s) if !s.is_empty() => {
                    let share = s.iter().filter(|&&k| k != 0).count() as f64 / s.len() as f64;
                    (share * numel as f64).round() as u64
                }
                _ => numel,
            };
            let share = sce_share(nonzero, select_topk);
            let plan = TrimBand::plan(numel, share, sample.as_deref_mut())
                .map_err(|e| Error::Internal(format!("sce band: {e}")))?;
            if let TrimPlan::Band(band) = plan {
                let keys = band.share(sample.as_deref()) * numel as f64;
                if expected + keys <= budget as f64 {
                    expected += keys;
                    bands.insert(t, band);
                }
            }
        }
        let found = self.sce_band_pass(units, &bands, threads, budget)?;
        let mut cuts = HashMap::new();
        let mut equal = BandEqual::new();
        for (&t, band) in &bands {
            let Some(found) = found.as_ref().and_then(|f| f.get(&t)) else {
                continue;
            };
            if let Some((cut, counts)) = resolve(band, found, &starts[&t], select_topk) {
                cuts.insert(t, cut);
                equal.insert(t, counts);
            }
        }
        let band_cuts = cuts.len() as u64;
        self.svc.trim_cuts.band.fetch_add(band_cuts, Relaxed);
        let missed = tensors.len() as u64 - band_cuts;
        self.svc.trim_cuts.passes.fetch_add(missed, Relaxed);
        Ok((cuts, equal))
    }

    /// A sample of each tensor's variance keys (None for one of at most [`WHOLE`] elements):
    /// a run of [`SAMPLE_RUN`] elements at a pseudo-random place in each stretch of
    /// `SAMPLE_EVERY` runs of each merged chunk; a copied chunk adds its share of zeros.
    fn sce_samples(
        &self,
        units: &[(usize, usize)],
        tensors: &Tensors,
        starts: &HashMap<usize, Vec<u64>>,
        threads: usize,
    ) -> Result<HashMap<usize, Vec<i64>>> {
        let chunks = self.svc.chunks();
        let sampled: Vec<(usize, usize)> = units
            .iter()
            .copied()
            .filter(|(t, _)| tensors[t].0 > WHOLE)
            .collect();
        let parts = parallel(threads, sampled.len(), HashMap::new, |acc, u| {
            let (t, j) = sampled[u];
            let (dtype, base) = self.float_and_base(t)?;
            let size = dtype.size() as u64;
            let n = starts[&t][j + 1] - starts[&t][j];
            let stretch = SAMPLE_EVERY * SAMPLE_RUN;
            let mut rng = Rng::new(0x5CE0 + ((t as u64) << 20) + j as u64);
            let runs: Vec<(u64, usize)> = (0..n.div_ceil(stretch))
                .map(|r| {
                    let first = r * stretch;
                    let room = (n - first).min(stretch);
                    let len = room.min(SAMPLE_RUN);
                    let at = first + rng.below(room - len + 1);
                    (at * size, (len * size) as usize)
                })
                .collect();
            let b = chunks.read_ranges(&base[j], &runs)?;
            let ins = self.plan[t]
                .chunks
                .iter()
                .map(|c| chunks.read_ranges(&c[j], &runs))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let ins: Vec<&[u8]> = ins.iter().map(|x| &x[..]).collect();
            let keys: &mut Vec<i64> = acc.entry(t).or_default();
            sce_keys(dtype, &ins, &b, keys)
                .map_err(|e| Error::Internal(format!("an sce sample: {e}")))
        })?;
        let mut samples: HashMap<usize, Vec<i64>> = HashMap::new();
        for part in parts {
            for (t, keys) in part {
                samples.entry(t).or_default().extend(keys);
            }
        }
        for (&t, &(numel, ref merged)) in tensors.iter().filter(|(_, v)| v.0 > WHOLE) {
            let read: u64 = merged
                .iter()
                .map(|&j| starts[&t][j + 1] - starts[&t][j])
                .sum();
            let zeros = ((numel - read) / SAMPLE_EVERY) as usize;
            let keys = samples.entry(t).or_default();
            keys.resize(keys.len() + zeros, 0);
        }
        Ok(samples)
    }

    /// The band pass over every merged chunk of the tensors with a band; None for a tensor
    /// whose keys outgrew the budget.
    fn sce_band_pass(
        &self,
        units: &[(usize, usize)],
        bands: &HashMap<usize, TrimBand>,
        threads: usize,
        budget: u64,
    ) -> Result<Option<HashMap<usize, Found>>> {
        let todo: Vec<(usize, usize)> = units
            .iter()
            .copied()
            .filter(|(t, _)| bands.contains_key(t))
            .collect();
        if todo.is_empty() {
            return Ok(None);
        }
        let used = AtomicUsize::new(0);
        let over: HashMap<usize, AtomicBool> =
            bands.keys().map(|&t| (t, AtomicBool::new(false))).collect();
        let parts = parallel(threads, todo.len(), HashMap::new, |acc, u| {
            let (t, j) = todo[u];
            let band = &bands[&t];
            let (mut keys, mut list) = (Vec::new(), Vec::new());
            let (mut nonzero, mut above) = (0u64, 0u64);
            self.each_piece(t, j, &mut |dtype, ins, b| {
                keys.clear();
                sce_keys(dtype, ins, b, &mut keys)?;
                nonzero += keys.iter().filter(|&&k| k != 0).count() as u64;
                if !over[&t].load(Relaxed) {
                    let had = list.len();
                    above += band.collect_keys(&keys, &mut list);
                    let grown = list.len() - had;
                    if (used.fetch_add(grown, Relaxed) + grown) as u64 > budget {
                        over[&t].store(true, Relaxed);
                    }
                }
                Ok(())
            })?;
            let found: &mut Found = acc.entry(t).or_default();
            found.nonzero += nonzero;
            found.above += above;
            found.kept.insert(j, list);
            Ok(())
        })?;
        let mut per: HashMap<usize, Found> = HashMap::new();
        for part in parts {
            for (t, found) in part {
                let sum = per.entry(t).or_default();
                sum.nonzero += found.nonzero;
                sum.above += found.above;
                sum.kept.extend(found.kept); // one thread per chunk
            }
        }
        per.retain(|t, _| !over[t].load(Relaxed));
        Ok(Some(per))
    }
}

/// The cut of a tensor from its band pass, and each chunk's count of keys equal to it (the
/// chunks not read, copies of the base's, hold zeros); None when the band missed.
fn resolve(
    band: &TrimBand,
    found: &Found,
    starts: &[u64],
    select_topk: f64,
) -> Option<(TrimCut, Vec<u64>)> {
    let lists: Vec<(&[i64], u64)> = (0..starts.len() - 1)
        .map(|j| match found.kept.get(&j) {
            Some(keys) => (&keys[..], 0),
            None if band.holds_zero() => (&[][..], starts[j + 1] - starts[j]),
            None => (&[][..], 0),
        })
        .collect();
    sce_band_cut(band, (found.nonzero, select_topk), found.above, &lists)
}
