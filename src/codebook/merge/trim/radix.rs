//! The exact radix passes, for the cuts the band pass did not find: each pass narrows every
//! open cut by one digit of its key; a counting pass follows where equal keys straddle a cut.

use std::collections::HashMap;

use super::{parallel, Deltas, EqualCounts, Layout};
use crate::codebook::merge::MergeJob;
use crate::codebook::Result;
use crate::math::merge::{TrimCut, TrimFinder, TrimPass, TrimShare, TRIM_BUCKETS};

impl MergeJob {
    /// The exact radix passes for the cuts still None, then the counting pass for those whose
    /// equal keys straddle the cut.
    pub(super) fn radix_cuts(
        &self,
        l: &Layout,
        share: TrimShare,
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
                None => TrimFinder::new(l.groups[f / k].0, l.groups[f / k].1, share).map(Some),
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
}
