//! Merges: a [`MergeRequest`] is planned into a [`MergeJob`] under the codebook's lock
//! (`plan`), which then runs without it, chunk by chunk (`run`): where all inputs share a chunk
//! (a frozen tensor) the chunk is sent as it is and no arithmetic runs; elsewhere the K chunks
//! are read, merged by `math::merge` and sent. Memory is a few chunks, whatever the model size.
//! `ties` and breadcrumbs with density < 1 first find their magnitude cuts (`trim`), the DARE
//! methods with density < 1 their masks' rescaling (`dare`), DELLA its ranks and rescaling
//! (`della`), SCE its variance cut and weights (`sce`); output buffers are reused (`buffers`). The
//! methods are those of the CodeMerge paper ("CodeMerge: Codebook-Guided Model Merging for
//! Robust Test-Time Adaptation in Autonomous Driving", arXiv 2505.16524), mergekit's TIES and
//! its task-vector family; api/openapi.yaml says what a request may set.

use std::collections::HashMap;
use std::sync::Arc;

use serde::Deserialize;

use super::config::{MethodName, WeightsKind};
use super::query::{SelectRequest, Selected, WeightsSpec};
use super::{Error, Pins, Result, Service};
use crate::math::dtype::FloatDtype;
use crate::math::leverage::Normalization;
use crate::math::merge::{Coefficients, Method, TrimState};
use crate::store::ChunkId;

mod buffers;
mod dare;
mod della;
mod geometric;
mod pieces;
mod plan;
mod run;
mod sce;
mod trim;

use buffers::Buffers;

/// A selection (the fields of [`SelectRequest`], repeated: serde's `flatten` cannot be combined
/// with `deny_unknown_fields`, and a typo must be a 422, not silently ignored) plus the method.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MergeRequest {
    pub strategy: Option<String>,
    pub k: Option<usize>,
    pub seed: Option<u64>,
    pub seqs: Option<Vec<u64>>,
    pub weights: Option<WeightsSpec>,
    pub lambda: Option<f64>,
    pub normalization: Option<Normalization>,
    pub center: Option<bool>,
    pub method: Option<String>,
    pub renormalize: Option<bool>,
    pub normalize: Option<bool>,
    pub density: Option<f64>,
    pub rescale: Option<bool>,
    pub scale: Option<f64>,
    pub gamma: Option<f64>,
    pub epsilon: Option<f64>,
    pub trim: Option<String>,
    pub tensors: Option<Vec<String>>,
    // The geometric merges' (`geometric`).
    pub t: Option<f64>,
    pub use_base: Option<bool>,
    pub max_iter: Option<u32>,
    pub tol: Option<f64>,
    pub filter_wise: Option<bool>,
    pub nuslerp_flatten: Option<bool>,
    pub nuslerp_row_wise: Option<bool>,
    /// SCE's (`sce`).
    pub select_topk: Option<f64>,
}

/// Where `ties` trims (request field `trim`): the floor(density * numel) largest |δ| of each
/// tensor (`tensor`, the default: mergekit's way), or of the checkpoint's merged float tensors
/// taken together (`model`: the TIES reference code's way, which flattens the model first).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrimScope {
    Tensor,
    Model,
}

impl TrimScope {
    pub fn as_str(self) -> &'static str {
        match self {
            TrimScope::Tensor => "tensor",
            TrimScope::Model => "model",
        }
    }

    fn parse(s: Option<&str>) -> Result<TrimScope> {
        match s {
            None | Some("tensor") => Ok(TrimScope::Tensor),
            Some("model") => Ok(TrimScope::Model),
            Some(other) => Err(Error::InvalidParameter(format!(
                "unknown trim `{other}`; use \"tensor\" (per tensor, the default) or \"model\" \
                 (one cut over all merged float tensors)"
            ))),
        }
    }
}

impl MergeRequest {
    /// The selection part, with the codebook's `weights` kind for a leverage selection that
    /// names none.
    fn selection(&self, default_weights: WeightsKind) -> SelectRequest {
        let mut sel = SelectRequest {
            strategy: self.strategy.clone(),
            k: self.k,
            seed: self.seed,
            seqs: self.seqs.clone(),
            weights: self.weights.clone(),
            lambda: self.lambda,
            normalization: self.normalization,
            center: self.center,
        };
        if sel.weights.is_none() && sel.strategy.as_deref().unwrap_or("leverage") == "leverage" {
            sel.weights = Some(WeightsSpec::Kind(default_weights));
        }
        sel
    }
}

/// The density of a `ties` method that trims (density < 1); None for every other method.
fn trim_density(method: &Method) -> Option<f64> {
    match *method {
        Method::Ties { density, .. } if density < 1.0 => Some(density),
        _ => None,
    }
}

/// What the passes before a batch's merge found, per merged chunk or tensor.
#[derive(Default)]
struct Prepared {
    /// The methods with magnitude cuts (`ties`, breadcrumbs) with density < 1: each (tensor,
    /// chunk)'s trim states, one per input and cut.
    trims: HashMap<(usize, usize), Vec<TrimState>>,
    /// The DARE methods with density < 1: per tensor.
    dare: HashMap<usize, dare::DareTensor>,
    /// The DELLA methods with density < 1: per tensor.
    della: HashMap<usize, della::DellaTensor>,
    /// The geometric methods: per tensor.
    geometric: HashMap<usize, Coefficients>,
    /// Filter-wise `model_stock`: per tensor.
    rows: HashMap<usize, geometric::RowsTensor>,
    /// SCE: per tensor.
    sce: HashMap<usize, sce::SceTensor>,
}

/// One output tensor: its header fields and, per input, the chunks it is merged from.
struct TensorPlan {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    float: Option<FloatDtype>,
    /// Per selected input, in selection order.
    chunks: Vec<Vec<ChunkId>>,
    base: Option<Vec<ChunkId>>,
}

/// A planned merge, ready to run (see `run`); holds pins on every chunk it will read.
pub struct MergeJob {
    svc: Arc<Service>,
    /// What determines the output: the inputs' chunks in selection order, weights, method and
    /// its parameters, the base's chunks, and the output header.
    cache_key: String,
    /// A complete earlier output for the same key.
    cached: Option<std::fs::File>,
    _pins: Pins,
    pub selected: Vec<Selected>,
    pub method_name: MethodName,
    method: Method,
    trim: TrimScope,
    prefix: Vec<u8>,
    plan: Vec<TensorPlan>,
    pub content_length: u64,
    /// Output chunk buffers, reused once sent.
    buffers: Arc<Buffers>,
}

/// One output chunk, in output order.
#[derive(Clone, Copy, Debug)]
enum Piece {
    /// The first input's chunk is the output: a copied dtype, or every input is the same
    /// chunk (the bit-identical rule; for ties also the base's), so no arithmetic runs.
    Copy { tensor: usize, j: usize },
    /// Chunk `j` of float tensor `tensor` is merged.
    Merge { tensor: usize, j: usize },
}

impl Piece {
    /// The (tensor, chunk) of each merged piece among `pieces`, in order: what a first pass
    /// over a batch (DARE's and DELLA's norms, the geometric Gram sums) reads.
    fn merged(pieces: &[Piece]) -> Vec<(usize, usize)> {
        let merged = pieces.iter().filter_map(|p| match *p {
            Piece::Merge { tensor, j } => Some((tensor, j)),
            Piece::Copy { .. } => None,
        });
        merged.collect()
    }
}

/// Bytes of each input read at a time while merging a chunk: K + 1 pieces and the kernel's
/// blocks stay in the core's L2 cache, and the reads do not grow with K.
fn piece_bytes(inputs: usize) -> usize {
    let per = (1usize << 20) / (inputs + 1);
    // A multiple of 8 keeps every dtype's elements whole.
    per.clamp(16 << 10, 128 << 10) & !7
}
