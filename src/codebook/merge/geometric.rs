//! The geometric merges (`slerp`, `nuslerp`, `multislerp`, `karcher`, `model_stock`; the maths
//! in `math::merge`'s `geometric`): their request parameters, how many inputs each takes, the
//! metadata they record, and the first pass, which sums each merged tensor's Gram matrix (its
//! vectors' norms and dot products) exactly over its chunks, so that the output pass can
//! write each chunk as a fixed combination of the inputs' chunks.
//!
//! Decisions where mergekit's configuration has no counterpart here:
//! - mergekit uses a base for `nuslerp` and `multislerp` when its config names one; here a
//!   request says `use_base: true` (default false), since the codebook's base is always there.
//! - `karcher` takes the selected entries only (mergekit also takes the base model as an input
//!   when one is configured) and weighs them by the selection's weights (mergekit: equally;
//!   uniform weights are its result). `model_stock` averages with the selection's weights
//!   (mergekit: the plain mean).
//! - `multislerp`'s `normalize` is mergekit's `normalize_weights` (default true); false uses an
//!   explicit `weights` list as sent.
//! - mergekit's `nuslerp_row_wise` (nuslerp along dim 0, per column) acts only with
//!   `nuslerp_flatten: false`: mergekit flattens first and ignores it otherwise. Here
//!   `nuslerp_row_wise: true` without `nuslerp_flatten: false` is a 422 that says so, rather
//!   than a flag that silently does nothing.
//! - `filter_wise` (model_stock), `nuslerp_flatten: false` (nuslerp per row) and
//!   `nuslerp_row_wise` (nuslerp per column) keep K(K + 1)/2 f64 sums per vector (row of the
//!   last dimension, or column along dim 0) through their first pass, so a tensor with more
//!   than [`MAX_ROW_SUMS`] of them is refused (422, naming it: leave it out with `tensors`),
//!   and such a merge runs its passes one tensor at a time: the tensor's sums (at most
//!   16 MiB) and its chunks' partial sums, a window of chunks at a time (at most
//!   [`MAX_PART_SUMS`] in use, and up to twice that allocated, since a part grows piece by
//!   piece; a chunk's part has a slot per vector it touches, so a column merge's parts hold up
//!   to every column each).
//!
//! Memory: the pass keeps, per tensor of a batch (16) and thread, K(K + 1)/2 exact sums of
//! 1 KiB (K + 1 choose 2 for slerp), so a geometric merge takes at most 32 entries (528 KiB per
//! tensor and thread).
//!
//! The pass reads without verifying hashes, as the other first passes do (the merge pass
//! verifies the same bytes before any output is sent). A tensor whose chunks are the same in
//! every input (and the base, where the method reads it) is copied, not computed: every one
//! of these methods returns such an input unchanged; a single shared chunk of an otherwise
//! changed tensor is not copied, since the combination of equal chunks is not that chunk.

use std::collections::hash_map::{Entry, HashMap};

use super::{MergeJob, MergeRequest, Piece};
use crate::codebook::config::MethodName;
use crate::codebook::{Error, Result};
use crate::math::merge::{
    Coefficients, Geometric, Gram, Lines, Method, RowChunk, RowCoefficients, RowGram,
};

/// The geometric method `m` with the request's parameters, checked.
pub(super) fn resolve(req: &MergeRequest, m: MethodName) -> Result<Method> {
    check_parameters(req, m)?;
    let use_base = req.use_base.unwrap_or(false);
    let g = match m {
        MethodName::Slerp => {
            let t = req.t.ok_or_else(|| {
                Error::InvalidParameter(
                    "slerp needs `t`, the interpolation factor from the base (0) to the entry \
                     (1), e.g. \"t\": 0.5"
                        .into(),
                )
            })?;
            if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
                return Err(Error::InvalidParameter(format!(
                    "invalid t = {t}: t must be in [0, 1] (0 is the base, 1 the entry)"
                )));
            }
            Geometric::Slerp { t }
        }
        MethodName::Nuslerp => match (req.nuslerp_flatten, req.nuslerp_row_wise) {
            (Some(false), Some(true)) => Geometric::NuslerpColumns { on_base: use_base },
            (Some(false), _) => Geometric::NuslerpRows { on_base: use_base },
            (_, Some(true)) => {
                return Err(Error::InvalidParameter(
                    "nuslerp_row_wise interpolates along dim 0 only with \"nuslerp_flatten\": \
                     false (mergekit flattens the tensor first and ignores it otherwise): add \
                     \"nuslerp_flatten\": false for a slerp per column, or leave \
                     nuslerp_row_wise out for the flattened nuslerp"
                        .into(),
                ))
            }
            _ => Geometric::Nuslerp { on_base: use_base },
        },
        MethodName::Multislerp => Geometric::Multislerp {
            on_base: use_base,
            normalize: req.normalize.unwrap_or(true),
        },
        MethodName::Karcher => {
            let (max_iter, tol) = (req.max_iter.unwrap_or(10), req.tol.unwrap_or(1e-5));
            crate::math::merge::check_karcher(max_iter, tol)
                .map_err(|e| Error::InvalidParameter(e.to_string()))?;
            Geometric::Karcher { max_iter, tol }
        }
        MethodName::ModelStock if req.filter_wise == Some(true) => Geometric::ModelStockRows,
        MethodName::ModelStock => Geometric::ModelStock,
        other => {
            return Err(Error::Internal(format!(
                "{} is not a geometric merge",
                other.as_str()
            )))
        }
    };
    Ok(Method::Geometric(g))
}

/// A 422 for a geometric method's parameter on a method that is not geometric.
pub(super) fn check_absent(req: &MergeRequest, m: MethodName) -> Result<()> {
    let given = [
        ("t", req.t.is_some()),
        ("use_base", req.use_base.is_some()),
        ("max_iter", req.max_iter.is_some()),
        ("tol", req.tol.is_some()),
        ("filter_wise", req.filter_wise.is_some()),
        ("nuslerp_flatten", req.nuslerp_flatten.is_some()),
        ("nuslerp_row_wise", req.nuslerp_row_wise.is_some()),
    ];
    match given.iter().find(|(_, set)| *set) {
        None => Ok(()),
        Some((name, _)) => Err(Error::InvalidParameter(format!(
            "method {} has no parameter `{name}` (`t` is slerp's, `use_base` nuslerp's and \
             multislerp's, `max_iter` and `tol` karcher's, `filter_wise` model_stock's, \
             `nuslerp_flatten` and `nuslerp_row_wise` nuslerp's)",
            m.as_str()
        ))),
    }
}

/// A 422 for a parameter that the geometric method `m` does not have.
fn check_parameters(req: &MergeRequest, m: MethodName) -> Result<()> {
    use MethodName::*;
    let given: [(&str, bool, &[MethodName]); 13] = [
        ("t", req.t.is_some(), &[Slerp]),
        ("use_base", req.use_base.is_some(), &[Nuslerp, Multislerp]),
        ("normalize", req.normalize.is_some(), &[Multislerp]),
        ("max_iter", req.max_iter.is_some(), &[Karcher]),
        ("tol", req.tol.is_some(), &[Karcher]),
        ("filter_wise", req.filter_wise.is_some(), &[ModelStock]),
        ("nuslerp_flatten", req.nuslerp_flatten.is_some(), &[Nuslerp]),
        (
            "nuslerp_row_wise",
            req.nuslerp_row_wise.is_some(),
            &[Nuslerp],
        ),
        ("renormalize", req.renormalize.is_some(), &[]),
        ("density", req.density.is_some(), &[]),
        ("scale", req.scale.is_some(), &[]),
        ("rescale", req.rescale.is_some(), &[]),
        ("trim", req.trim.is_some(), &[]),
    ];
    let Some((name, _, _)) = given.iter().find(|(_, set, of)| *set && !of.contains(&m)) else {
        return Ok(());
    };
    Err(Error::InvalidParameter(format!(
        "method {} has no parameter `{name}`; its parameters are {}",
        m.as_str(),
        parameters_of(m)
    )))
}

/// What a geometric method takes, for messages.
fn parameters_of(m: MethodName) -> &'static str {
    match m {
        MethodName::Slerp => "`t` (required, in [0, 1])",
        MethodName::Nuslerp => {
            "`use_base` (false), `nuslerp_flatten` (true) and `nuslerp_row_wise` (false)"
        }
        MethodName::Multislerp => "`use_base` (false) and `normalize` (true)",
        MethodName::Karcher => "`max_iter` (10) and `tol` (1e-5)",
        MethodName::ModelStock => "`filter_wise` (false)",
        _ => "none",
    }
}

/// The most per-vector sums (K(K + 1)/2 per row or column) a per-row merge keeps for one
/// tensor: 16 MiB of f64.
pub const MAX_ROW_SUMS: u64 = 1 << 21;

/// The most partial sums a per-row merge's first pass holds at once (32 MiB of f64): the
/// chunks' parts of one window, added in chunk order before the next window is read.
pub const MAX_PART_SUMS: u64 = 1 << 22;

/// A 422 when a tensor of `plan` has more vectors than the per-row merge `g` of `k` entries
/// keeps sums for.
pub(super) fn check_row_sums(plan: &[super::TensorPlan], g: &Geometric, k: usize) -> Result<()> {
    let pairs = (k * (k + 1) / 2) as u64;
    for t in plan.iter().filter(|t| t.float.is_some()) {
        let numel: u64 = t.shape.iter().product();
        let lines = g.lines(&t.shape);
        let n = lines.count(numel);
        if n * pairs > MAX_ROW_SUMS {
            let what = match lines {
                Lines::Rows(_) => "rows of the last dimension",
                Lines::Columns(_) => "columns along dim 0 (nuslerp_row_wise)",
            };
            return Err(Error::InvalidParameter(format!(
                "a per-row merge (model_stock with filter_wise, nuslerp with nuslerp_flatten \
                 false, per column with nuslerp_row_wise) keeps {pairs} sums per vector, at \
                 most {MAX_ROW_SUMS} per tensor; tensor `{}` (shape {:?}) has {n} {what}: \
                 leave it out with `tensors`, select fewer entries, or merge per tensor",
                t.name, t.shape
            )));
        }
    }
    Ok(())
}

/// What the output pass of a per-row merge needs for one tensor.
pub(super) struct RowsTensor {
    coefficients: RowCoefficients,
    lines: Lines,
    /// The flat index of each chunk's first element, and the tensor's element count last.
    starts: Vec<u64>,
}

impl RowsTensor {
    /// The state of the piece `offset` elements into chunk `j`.
    pub(super) fn chunk(&self, j: usize, offset: usize) -> RowChunk<'_> {
        RowChunk {
            coefficients: &self.coefficients,
            lines: self.lines,
            first: self.starts[j] + offset as u64,
        }
    }
}

/// The most entries a geometric merge takes: its first pass keeps K(K + 1)/2 exact sums of
/// 1 KiB per tensor and thread, and costs as many additions per element.
pub const MAX_GEOMETRIC_INPUTS: usize = 32;

/// A 422 unless the selection has as many entries as the method takes.
pub(super) fn check_inputs(m: MethodName, k: usize) -> Result<()> {
    let (ok, takes) = match m {
        MethodName::Slerp => (k == 1, "exactly 1 entry (merged with the codebook's base)"),
        MethodName::Nuslerp => (k == 2, "exactly 2 entries"),
        MethodName::ModelStock => (
            (2..=MAX_GEOMETRIC_INPUTS).contains(&k),
            "2 to 32 entries (and the codebook's base)",
        ),
        _ if m.is_geometric() => (k <= MAX_GEOMETRIC_INPUTS, "at most 32 entries"),
        _ => (true, ""),
    };
    if ok {
        return Ok(());
    }
    Err(Error::InvalidParameter(format!(
        "{} takes {takes}, and the selection has {k}; select with `k` or explicit `seqs`, \
         e.g. {{\"strategy\": \"explicit\", \"seqs\": [...]}}",
        m.as_str()
    )))
}

/// The `codemerge.*` keys of a geometric merge's parameters (JSON text).
pub(super) fn metadata_keys(g: &Geometric) -> Vec<(&'static str, String)> {
    let json = |v: serde_json::Value| v.to_string();
    match *g {
        Geometric::Slerp { t } => vec![("t", json(t.into()))],
        Geometric::Nuslerp { on_base } => vec![
            ("use_base", json(on_base.into())),
            ("nuslerp_flatten", json(true.into())),
        ],
        Geometric::Multislerp { on_base, normalize } => vec![
            ("use_base", json(on_base.into())),
            ("normalize", json(normalize.into())),
        ],
        Geometric::Karcher { max_iter, tol } => vec![
            ("max_iter", json(max_iter.into())),
            ("tol", json(tol.into())),
        ],
        Geometric::ModelStock => vec![("filter_wise", json(false.into()))],
        Geometric::ModelStockRows => vec![("filter_wise", json(true.into()))],
        Geometric::NuslerpRows { on_base } => vec![
            ("use_base", json(on_base.into())),
            ("nuslerp_flatten", json(false.into())),
        ],
        Geometric::NuslerpColumns { on_base } => vec![
            ("use_base", json(on_base.into())),
            ("nuslerp_flatten", json(false.into())),
            ("nuslerp_row_wise", json(true.into())),
        ],
    }
}

impl MergeJob {
    /// Whether tensor `ti` is the same chunks in every input (and the base's, where the
    /// method reads it): a geometric merge copies it.
    pub(super) fn tensor_unchanged(&self, ti: usize) -> bool {
        let t = &self.plan[ti];
        let first = &t.chunks[0];
        t.chunks.iter().all(|c| c == first)
            && (!self.method.needs_base() || t.base.as_ref() == Some(first))
    }

    /// The coefficients of every merged float tensor among `pieces`, from its Gram matrix
    /// summed over its chunks by `threads` threads.
    pub(super) fn geometric_coefficients(
        &self,
        pieces: &[Piece],
        g: &Geometric,
        threads: usize,
    ) -> Result<HashMap<usize, Coefficients>> {
        let units = Piece::merged(pieces);
        let k = self.selected.len();
        let space = g.space();
        let per_thread = super::trim::parallel(threads, units.len(), HashMap::new, |acc, u| {
            let (t, j) = units[u];
            let gram = acc.entry(t).or_insert_with(|| Gram::new(space, k));
            self.feed_gram(t, j, gram)
        })?;
        let mut total: HashMap<usize, Gram> = HashMap::new();
        for (t, gram) in per_thread.into_iter().flatten() {
            match total.entry(t) {
                Entry::Occupied(mut sum) => sum.get_mut().absorb(&gram),
                Entry::Vacant(slot) => {
                    slot.insert(gram);
                }
            }
        }
        let weights: Vec<f64> = self.selected.iter().map(|s| s.weight).collect();
        total
            .into_iter()
            .map(|(t, gram)| {
                let c = g.coefficients(&gram.matrix(), &weights).map_err(|e| {
                    Error::Internal(format!("merging tensor `{}`: {e}", self.plan[t].name))
                })?;
                Ok((t, c))
            })
            .collect()
    }

    /// Every vector's coefficients of each merged float tensor among `pieces` (a per-row
    /// method): the chunks' sums made in parallel, a window of chunks at a time, then added in
    /// chunk order.
    pub(super) fn row_coefficients(
        &self,
        pieces: &[Piece],
        g: &Geometric,
        threads: usize,
    ) -> Result<HashMap<usize, RowsTensor>> {
        let units = Piece::merged(pieces);
        let k = self.selected.len();
        let pairs = (k * (k + 1) / 2) as u64;
        let mut tensors = HashMap::new();
        // The most sums a chunk's part holds: a slot per vector it touches.
        let mut part_sums = 1;
        for &(t, _) in &units {
            if let Entry::Vacant(slot) = tensors.entry(t) {
                let lines = g.lines(&self.plan[t].shape);
                let starts = self.chunk_starts(t)?;
                let chunk = starts.windows(2).map(|s| s[1] - s[0]).max().unwrap_or(0);
                let numel = starts.last().copied().unwrap_or(0);
                part_sums = part_sums.max(lines.count(numel).min(chunk + 1) * pairs);
                slot.insert((lines, starts));
            }
        }
        let window = (MAX_PART_SUMS / part_sums).max(1) as usize;
        let mut totals: HashMap<usize, Vec<f64>> = HashMap::new();
        for units in units.chunks(window) {
            let per_thread = super::trim::parallel(threads, units.len(), Vec::new, |acc, u| {
                let (t, j) = units[u];
                let (lines, starts) = &tensors[&t];
                let mut rows = RowGram::new(g.space(), k, *lines, starts[j]);
                let base = self.method.needs_base();
                self.each_chunk_piece(t, j, base, &mut |dtype, ins, b| rows.feed(dtype, ins, b))?;
                acc.push(((t, j), rows));
                Ok(())
            })?;
            let mut parts: Vec<((usize, usize), RowGram)> =
                per_thread.into_iter().flatten().collect();
            parts.sort_by_key(|(unit, _)| *unit);
            for ((t, _), part) in &parts {
                let (lines, starts) = &tensors[t];
                let n = lines.count(starts.last().copied().unwrap_or(0)) as usize;
                let total = totals
                    .entry(*t)
                    .or_insert_with(|| vec![0.0; n * k * (k + 1) / 2]);
                part.add_to(total);
            }
        }
        let weights: Vec<f64> = self.selected.iter().map(|s| s.weight).collect();
        totals
            .into_iter()
            .map(|(t, total)| {
                let coefficients = g.row_coefficients(&total, &weights).map_err(|e| {
                    Error::Internal(format!("merging tensor `{}`: {e}", self.plan[t].name))
                })?;
                let (lines, starts) = tensors.remove(&t).expect("a planned tensor");
                Ok((
                    t,
                    RowsTensor {
                        coefficients,
                        lines,
                        starts,
                    },
                ))
            })
            .collect()
    }

    /// Adds chunk `j` of tensor `t` (every input's, and the base's where the method reads it)
    /// to `gram`, piece by piece.
    fn feed_gram(&self, t: usize, j: usize, gram: &mut Gram) -> Result<()> {
        let base = self.method.needs_base();
        self.each_chunk_piece(t, j, base, &mut |dtype, ins, b| gram.feed(dtype, ins, b))
    }
}
