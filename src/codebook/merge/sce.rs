//! SCE (`sce`; the maths in `math::merge`'s `sce`): its request parameter, and the passes
//! before the output pass, per merged tensor of a batch, all parallel over its chunks:
//!
//! 1. with `select_topk` < 1, the variance cut: most tensors take one band pass (`band`: a
//!    sample places a band of keys around the cut, the pass counts the non-zero variances and
//!    keeps the keys inside the band, the cut is selected among them); the others (a band
//!    that missed, or outgrew `--trim-memory-bytes`) a count of the non-zero variances, then
//!    the radix passes of `ties`'s trim (`math::merge::TrimFinder`, fed the variance keys:
//!    three for F32/F16/BF16, six for F64) and, when equal keys straddle the cut, a counting
//!    pass. Both give each chunk the same cut state;
//! 2. each input's sum of selected δ², from which the tensor's weights follow (per chunk,
//!    the chunks' sums added in chunk order, whatever thread made them).
//!
//! Every pass reads the K inputs and the base; a chunk equal to the base's in every input has
//! variance 0 throughout (never selected) and δ = 0, so it is counted, not read, and the
//! output pass copies it. Memory per thread: a 16 KiB histogram per tensor of the batch and
//! the keys of one piece (at most 1 MiB); the band pass's keys, at most `--trim-memory-bytes`
//! in all. The passes read without verifying hashes, as the
//! other first passes do (the merge pass verifies the same bytes before any output is sent).
//!
//! Decisions where mergekit has no counterpart: the selection picks the inputs, but SCE
//! weighs them itself, so an explicit `weights` list is refused (the selection's weights are
//! still recorded in `codemerge.weights`); mergekit's `int8_mask` (a memory saving of its
//! own) has no counterpart.

use std::collections::{BTreeMap, HashMap};

mod band;

use super::{MergeJob, MergeRequest, Piece};
use crate::codebook::query::WeightsSpec;
use crate::codebook::{Error, Result};
use crate::math::dtype::FloatDtype;
use crate::math::merge::{
    check_select_topk, key_bits, sce_keys, sce_share, sce_squares, sce_weights, Method, TrimCut,
    TrimFinder, TrimState, TRIM_BUCKETS,
};
use crate::math::MathError;

/// What the output pass of one tensor needs: the weights and each chunk's cut state.
pub(super) struct SceTensor {
    pub weights: Vec<f64>,
    /// Per chunk of the tensor, in order.
    pub states: Vec<TrimState>,
}

/// `sce` with the request's `select_topk` (default 1, as mergekit), checked; any other
/// method parameter is a 422.
pub(super) fn resolve(req: &MergeRequest) -> Result<Method> {
    let given = [
        ("renormalize", req.renormalize.is_some()),
        ("normalize", req.normalize.is_some()),
        ("density", req.density.is_some()),
        ("scale", req.scale.is_some()),
        ("rescale", req.rescale.is_some()),
        ("gamma", req.gamma.is_some()),
        ("epsilon", req.epsilon.is_some()),
        ("trim", req.trim.is_some()),
        ("t", req.t.is_some()),
        ("use_base", req.use_base.is_some()),
        ("max_iter", req.max_iter.is_some()),
        ("tol", req.tol.is_some()),
        ("filter_wise", req.filter_wise.is_some()),
        ("nuslerp_flatten", req.nuslerp_flatten.is_some()),
        ("nuslerp_row_wise", req.nuslerp_row_wise.is_some()),
    ];
    if let Some((name, _)) = given.iter().find(|(_, set)| *set) {
        return Err(Error::InvalidParameter(format!(
            "method sce has no parameter `{name}`; its one parameter is `select_topk` (in (0, \
             1], default 1)"
        )));
    }
    if let Some(WeightsSpec::List(_)) = req.weights {
        return Err(Error::InvalidParameter(
            "method sce weighs the selected entries by their own squared deltas, so it takes \
             no `weights` list; leave `weights` out (or merge with another method)"
                .into(),
        ));
    }
    let select_topk = req.select_topk.unwrap_or(1.0);
    check_select_topk(select_topk).map_err(|e| Error::InvalidParameter(e.to_string()))?;
    Ok(Method::Sce { select_topk })
}

/// A 422 for `select_topk` on a method other than sce.
pub(super) fn check_absent(req: &MergeRequest, method: &str) -> Result<()> {
    match req.select_topk {
        None => Ok(()),
        Some(_) => Err(Error::InvalidParameter(format!(
            "method {method} has no parameter `select_topk` (it is sce's)"
        ))),
    }
}

/// What [`MergeJob::each_piece`] feeds: the dtype, the inputs' pieces and the base's.
type PieceSink<'a> =
    dyn FnMut(FloatDtype, &[&[u8]], &[u8]) -> std::result::Result<(), MathError> + 'a;

/// Per tensor: the elements, and the merged chunks in order.
type Tensors = BTreeMap<usize, (u64, Vec<usize>)>;

/// Per tensor whose cut the band pass found: each chunk's count of keys equal to it.
type BandEqual = HashMap<usize, Vec<u64>>;

impl MergeJob {
    /// The weights and chunk states of every merged float tensor among `pieces`.
    pub(super) fn sce_tensors(
        &self,
        pieces: &[Piece],
        select_topk: f64,
        threads: usize,
    ) -> Result<HashMap<usize, SceTensor>> {
        let units = Piece::merged(pieces);
        let mut tensors = Tensors::new();
        for &(t, j) in &units {
            let numel = self.plan[t].shape.iter().product::<u64>();
            tensors.entry(t).or_insert((numel, Vec::new())).1.push(j);
        }
        let (cuts, equal) = if select_topk < 1.0 {
            self.sce_cuts(&units, &tensors, select_topk, threads)?
        } else {
            let all = tensors.keys().map(|&t| (t, TrimCut::all())).collect();
            (all, HashMap::new())
        };
        let states = self.sce_states(&units, &cuts, equal, threads)?;
        // Each chunk's sums, added in chunk order: f64 sums in an order that does not depend
        // on which thread took which chunk, so the weights (and the bytes) are the same on
        // every run.
        let per_thread = super::trim::parallel(threads, units.len(), Vec::new, |acc, u| {
            let (t, j) = units[u];
            let mut squares = vec![0.0; self.selected.len()];
            let mut state = states[&t][j].clone();
            self.each_piece(t, j, &mut |dtype, ins, b| {
                sce_squares(dtype, ins, b, &mut state, &mut squares)
            })?;
            acc.push(((t, j), squares));
            Ok(())
        })?;
        let mut parts: Vec<((usize, usize), Vec<f64>)> = per_thread.into_iter().flatten().collect();
        parts.sort_by_key(|(unit, _)| *unit);
        let mut squares: HashMap<usize, Vec<f64>> = HashMap::new();
        for ((t, _), s) in parts {
            let total = squares.entry(t).or_insert_with(|| vec![0.0; s.len()]);
            total.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
        }
        Ok(states
            .into_iter()
            .map(|(t, states)| {
                let weights = sce_weights(&squares[&t], tensors[&t].0);
                (t, SceTensor { weights, states })
            })
            .collect())
    }

    /// Each tensor's cut, and for those the band pass found, each chunk's count of keys equal
    /// to the cut; the others' by the radix passes.
    fn sce_cuts(
        &self,
        units: &[(usize, usize)],
        tensors: &Tensors,
        select_topk: f64,
        threads: usize,
    ) -> Result<(HashMap<usize, TrimCut>, BandEqual)> {
        let (mut cuts, equal) = self.sce_band_cuts(units, tensors, select_topk, threads)?;
        let rest: Tensors = tensors
            .iter()
            .filter(|(t, _)| !cuts.contains_key(t))
            .map(|(&t, v)| (t, v.clone()))
            .collect();
        if !rest.is_empty() {
            let rest_units: Vec<(usize, usize)> = units
                .iter()
                .copied()
                .filter(|(t, _)| rest.contains_key(t))
                .collect();
            cuts.extend(self.sce_radix_cuts(&rest_units, &rest, select_topk, threads)?);
        }
        Ok((cuts, equal))
    }

    /// Each tensor's cut by the exact passes: the count of non-zero variances, then the radix
    /// passes.
    fn sce_radix_cuts(
        &self,
        units: &[(usize, usize)],
        tensors: &Tensors,
        select_topk: f64,
        threads: usize,
    ) -> Result<HashMap<usize, TrimCut>> {
        let per_thread = super::trim::parallel(threads, units.len(), HashMap::new, |acc, u| {
            let (t, j) = units[u];
            let mut keys = Vec::new();
            self.each_piece(t, j, &mut |dtype, ins, b| {
                keys.clear();
                sce_keys(dtype, ins, b, &mut keys)?;
                *acc.entry(t).or_insert(0u64) += keys.iter().filter(|&&k| k != 0).count() as u64;
                Ok(())
            })
        })?;
        let mut nonzero: HashMap<usize, u64> = HashMap::new();
        for (t, n) in per_thread.into_iter().flatten() {
            *nonzero.entry(t).or_default() += n;
        }
        let mut finders = HashMap::new();
        for (&t, &(numel, _)) in tensors {
            let dtype = self.plan[t].float.expect("merged tensors are float");
            let share = sce_share(nonzero.get(&t).copied().unwrap_or(0), select_topk);
            finders.insert(t, TrimFinder::new(key_bits(dtype), numel, share)?);
        }
        while finders.values().any(TrimFinder::pass_needed) {
            self.sce_radix_pass(units, tensors, &mut finders, threads)?;
        }
        finders
            .into_iter()
            .map(|(t, f)| Ok((t, f.finish()?)))
            .collect()
    }

    /// One radix pass of every finder that needs one; the chunks not read (equal to the
    /// base's) are zeros.
    fn sce_radix_pass(
        &self,
        units: &[(usize, usize)],
        tensors: &Tensors,
        finders: &mut HashMap<usize, TrimFinder>,
        threads: usize,
    ) -> Result<()> {
        let mut passes = HashMap::new();
        for (&t, f) in finders.iter().filter(|(_, f)| f.pass_needed()) {
            passes.insert(t, f.pass()?);
        }
        let todo: Vec<(usize, usize)> = units
            .iter()
            .copied()
            .filter(|(t, _)| passes.contains_key(t))
            .collect();
        let per_thread = super::trim::parallel(threads, todo.len(), HashMap::new, |acc, u| {
            let (t, j) = todo[u];
            let (hist, seen) = acc
                .entry(t)
                .or_insert_with(|| (vec![0u64; TRIM_BUCKETS], 0u64));
            let mut keys = Vec::new();
            self.each_piece(t, j, &mut |dtype, ins, b| {
                keys.clear();
                sce_keys(dtype, ins, b, &mut keys)?;
                *seen += passes[&t].histogram_keys(&keys, hist)?;
                Ok(())
            })
        })?;
        let mut total: HashMap<usize, (Vec<u64>, u64)> = passes
            .keys()
            .map(|&t| (t, (vec![0u64; TRIM_BUCKETS], 0u64)))
            .collect();
        for (t, (hist, seen)) in per_thread.into_iter().flatten() {
            let sum = total.get_mut(&t).expect("a pending tensor");
            sum.0.iter_mut().zip(&hist).for_each(|(a, b)| *a += b);
            sum.1 += seen;
        }
        for (t, (mut hist, seen)) in total {
            let numel = tensors[&t].0;
            passes[&t].zeros(numel - seen, &mut hist);
            let f = finders.get_mut(&t).expect("a pending finder");
            f.add(&hist, numel)?;
            f.end_pass()?;
        }
        Ok(())
    }

    /// Each tensor's chunk states, with a counting pass over the tensors whose cut splits
    /// equal keys.
    fn sce_states(
        &self,
        units: &[(usize, usize)],
        cuts: &HashMap<usize, TrimCut>,
        band_equal: BandEqual,
        threads: usize,
    ) -> Result<HashMap<usize, Vec<TrimState>>> {
        let todo: Vec<(usize, usize)> = units
            .iter()
            .copied()
            .filter(|(t, _)| cuts[t].needs_equal_counts() && !band_equal.contains_key(t))
            .collect();
        let per_thread = super::trim::parallel(threads, todo.len(), HashMap::new, |acc, u| {
            let (t, j) = todo[u];
            let threshold = cuts[&t].threshold();
            let mut keys = Vec::new();
            let mut equal = 0u64;
            self.each_piece(t, j, &mut |dtype, ins, b| {
                keys.clear();
                sce_keys(dtype, ins, b, &mut keys)?;
                equal += keys.iter().filter(|&&k| k == threshold).count() as u64;
                Ok(())
            })?;
            acc.insert((t, j), equal);
            Ok(())
        })?;
        let mut equal: HashMap<(usize, usize), u64> = per_thread.into_iter().flatten().collect();
        for (t, counts) in band_equal {
            equal.extend(counts.into_iter().enumerate().map(|(j, n)| ((t, j), n)));
        }
        Ok(cuts
            .iter()
            .map(|(&t, cut)| {
                let mut before = 0u64;
                let states = (0..self.plan[t].chunks[0].len())
                    .map(|j| {
                        let s = cut.state(before);
                        before += equal.get(&(t, j)).copied().unwrap_or(0);
                        s
                    })
                    .collect();
                (t, states)
            })
            .collect())
    }

    /// Feeds chunk `j` of tensor `t` (every input's and the base's) to `f` piece by piece.
    pub(super) fn each_piece(&self, t: usize, j: usize, f: &mut PieceSink) -> Result<()> {
        self.each_chunk_piece(t, j, true, &mut |dtype, ins, b| {
            f(dtype, ins, b.ok_or(MathError::MissingBase)?)
        })
    }
}
