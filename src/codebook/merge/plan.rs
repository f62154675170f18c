//! Planning a merge: the method and its parameters (the request's, else the codebook's), the
//! selection, the inputs' manifests and pins on every chunk they name, all from one snapshot of
//! the codebook; then the tensors to merge, the output header and the key of the merge cache.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use super::{geometric, sce, trim_density, MergeJob, MergeRequest, TensorPlan, TrimScope};
use crate::codebook::config::{validate_density, validate_scale, CodebookConfig, MethodName};
use crate::codebook::glob::glob_match;
use crate::codebook::query::{select_in, Selected, WeightsSpec};
use crate::codebook::records::{Manifest, Schema};
use crate::codebook::snapshot::Snapshot;
use crate::codebook::{Codebook, Error, Pins, Result, Service};
use crate::math::dtype::FloatDtype;
use crate::math::merge::{
    check_della, key_bits, DellaGroups, Geometric, Method, Sparsify, TaskVector, DARE_MASK,
    DELLA_MASK, DELLA_SLAB_MAX,
};
use crate::safetensors::build_header;
use crate::store::ChunkId;

/// Largest input header whose `__metadata__` a merged file carries (see
/// `Service::carried_metadata`).
const CARRIED_HEADER_BYTES: u64 = 1 << 20;
/// Largest `__metadata__` (keys and values) a merged file carries from its first input.
const CARRIED_METADATA_BYTES: usize = 64 << 10;

/// What a merge reads, gathered from one snapshot and pinned.
struct Inputs {
    selected: Vec<Selected>,
    /// The selected entries' manifests, in selection order.
    manifests: Vec<Manifest>,
    /// The base's manifest, for the methods on deltas only.
    base: Option<Manifest>,
    schema: Arc<Schema>,
    pins: Pins,
}

impl Service {
    pub fn plan_merge(self: &Arc<Self>, name: &str, req: &MergeRequest) -> Result<MergeJob> {
        let (method_name, method, trim, inputs) =
            self.read_pinned(name, true, |cb, snapshot| {
                let (method_name, method) = resolve_method(req, &snapshot.record.config)?;
                let trim = TrimScope::parse(req.trim.as_deref())?;
                if method.needs_base() && snapshot.record.base.is_none() {
                    return Err(Error::BaseRequired {
                        method: method_name.as_str(),
                        codebook: name.to_string(),
                    });
                }
                let inputs = self.gather(cb, snapshot, req, &method)?;
                if let Some(i) = &inputs {
                    geometric::check_inputs(method_name, i.selected.len())?;
                }
                Ok(inputs.map(|i| (method_name, method, trim, i)))
            })?;

        let patterns = req.tensors.as_deref().unwrap_or_default();
        let (plan, copied) = tensor_plan(&inputs, patterns)?;
        if method.della().is_some() {
            check_della_slabs(&plan)?;
        }
        if let Method::Geometric(g) = &method {
            if g.per_row() {
                geometric::check_row_sums(&plan, g, inputs.selected.len())?;
            }
        }
        if trim == TrimScope::Model && trim_density(&method).is_some() {
            check_one_key_width(&plan)?;
        }
        let source = self.carried_metadata(inputs.manifests.first())?;
        let meta = output_metadata(
            source,
            &inputs.selected,
            method_name,
            &method,
            trim,
            &copied,
        );
        let (prefix, content_length) = output_header(&meta, &plan)?;
        let cache_key = cache_key(&inputs, &method, trim, &prefix);
        let cached = self.cache.get(&cache_key);
        Ok(MergeJob {
            cache_key,
            cached,
            svc: self.clone(),
            _pins: inputs.pins,
            selected: inputs.selected,
            method_name,
            method,
            trim,
            prefix,
            plan,
            content_length,
            buffers: Default::default(),
        })
    }

    /// The first input's `__metadata__` that the merged file carries: all of it when its
    /// header is at most [`CARRIED_HEADER_BYTES`] and the metadata's text at most
    /// [`CARRIED_METADATA_BYTES`], else none, so that an upload with a huge header makes no
    /// merge re-read it nor pushes the merged header past its limit.
    pub(crate) fn carried_metadata(
        &self,
        first: Option<&Manifest>,
    ) -> Result<BTreeMap<String, String>> {
        let Some(m) = first else {
            return Ok(BTreeMap::new());
        };
        let Some(meta) = self.file_metadata(m, CARRIED_HEADER_BYTES)? else {
            return Ok(BTreeMap::new());
        };
        let text: usize = meta.iter().map(|(k, v)| k.len() + v.len()).sum();
        Ok(if text <= CARRIED_METADATA_BYTES {
            meta
        } else {
            BTreeMap::new()
        })
    }

    /// From one snapshot: the selection, the manifests it names (and the base's, for the
    /// methods on deltas),
    /// the schema, and a pin on every chunk the merge may read, so that a delete or an eviction
    /// committed meanwhile does not take a file out from under the stream. None when one of
    /// them was released before it was pinned (the snapshot went stale).
    fn gather(
        self: &Arc<Self>,
        cb: &Codebook,
        snapshot: &Snapshot,
        req: &MergeRequest,
        method: &Method,
    ) -> Result<Option<Inputs>> {
        let selection = req.selection(snapshot.record.config.weights);
        let mut selected = select_in(snapshot, &selection)?;
        if weights_as_sent(method) {
            if let Some(WeightsSpec::List(sent)) = &req.weights {
                // The selection checked them (one per seq, finite, >= 0, not all 0).
                for (s, &w) in selected.iter_mut().zip(sent) {
                    s.weight = w;
                }
            }
        }
        let mut manifests = Vec::with_capacity(selected.len());
        let mut pins = self.pins();
        for s in &selected {
            let id = snapshot.entry(s.seq)?.manifest;
            let held = || {
                let n = cb.read();
                !n.uncertain && n.entries.get(&s.seq).map(|e| e.manifest) == Some(id)
            };
            let Some((manifest, held)) = self.pinned_manifest(id, held)? else {
                return Ok(None);
            };
            pins.absorb(held);
            manifests.push(manifest);
        }
        let base = match snapshot.record.base {
            Some(id) if method.needs_base() => {
                let held = || {
                    let n = cb.read();
                    !n.uncertain && n.record.base == Some(id)
                };
                let Some((manifest, held)) = self.pinned_manifest(id, held)? else {
                    return Ok(None);
                };
                pins.absorb(held);
                Some(manifest)
            }
            _ => None,
        };
        let schema = snapshot
            .schema
            .clone()
            .ok_or_else(|| Error::Empty(snapshot.record.name.clone()))?;
        Ok(Some(Inputs {
            selected,
            manifests,
            base,
            schema,
            pins,
        }))
    }
}

/// The method and its parameters: the request's, else the codebook's, checked. The codebook's
/// `renormalize` (its own, or its preset's) is a setting of the codebook's `method`: a request
/// that names another method gets that method's default unless it says `renormalize` itself,
/// since the two methods' defaults differ (false for the paper's rule, true for mergekit's TIES).
/// Each method takes only its own parameters among `renormalize`, `normalize` and `rescale`.
fn resolve_method(req: &MergeRequest, c: &CodebookConfig) -> Result<(MethodName, Method)> {
    let method_name = match &req.method {
        None => c.method,
        Some(m) => MethodName::parse(m).ok_or_else(|| {
            let names: Vec<&str> = MethodName::ALL.iter().map(|m| m.as_str()).collect();
            Error::UnsupportedMethod(format!("unknown method `{m}`; use {}", names.join(", ")))
        })?,
    };
    if method_name == MethodName::Sce {
        return Ok((method_name, sce::resolve(req)?));
    }
    sce::check_absent(req, method_name.as_str())?;
    if method_name.is_geometric() {
        return Ok((method_name, geometric::resolve(req, method_name)?));
    }
    geometric::check_absent(req, method_name)?;
    check_parameters_of(req, method_name)?;
    let density = req.density.unwrap_or(c.density);
    validate_density(density).map_err(Error::InvalidParameter)?;
    let scale = req.scale.unwrap_or(c.scale);
    validate_scale(scale).map_err(Error::InvalidParameter)?;
    let renormalize = || {
        let codebooks = c.renormalize.filter(|_| method_name == c.method);
        req.renormalize
            .or(codebooks)
            .unwrap_or(method_name.default_renormalize())
    };
    let (dare, crumbs, della) = sparsifications(req, method_name, density)?;
    let task = |sparsify, consensus| {
        Method::TaskVector(TaskVector {
            sparsify,
            consensus,
            scale,
            normalize: req.normalize.unwrap_or(method_name.default_normalize()),
        })
    };
    let method = match method_name {
        MethodName::SignConsistent => Method::SignConsistent {
            renormalize: renormalize(),
        },
        MethodName::Linear => Method::Linear,
        MethodName::Ties => Method::Ties {
            density,
            scale,
            renormalize: renormalize(),
        },
        MethodName::TaskArithmetic => task(Sparsify::None, false),
        MethodName::DareLinear => task(dare, false),
        MethodName::DareTies => task(dare, true),
        MethodName::Breadcrumbs => task(crumbs, false),
        MethodName::BreadcrumbsTies => task(crumbs, true),
        MethodName::Della => task(della, true),
        MethodName::DellaLinear => task(della, false),
        MethodName::Slerp
        | MethodName::Nuslerp
        | MethodName::Multislerp
        | MethodName::Karcher
        | MethodName::ModelStock
        | MethodName::Sce => unreachable!("resolved above"),
    };
    Ok((method_name, method))
}

/// The sparsification of each task-vector method, from the request's parameters (checked) and
/// the defaults: DARE's, breadcrumbs', DELLA's.
fn sparsifications(
    req: &MergeRequest,
    method_name: MethodName,
    density: f64,
) -> Result<(Sparsify, Sparsify, Sparsify)> {
    let (rescale, seed) = (
        req.rescale.unwrap_or(method_name.default_rescale()),
        req.seed.unwrap_or(0),
    );
    let dare = Sparsify::Dare {
        density,
        rescale,
        seed,
    };
    let gamma = req.gamma.unwrap_or(DEFAULT_GAMMA);
    if !(0.0..=1.0).contains(&gamma) {
        return Err(Error::InvalidParameter(format!(
            "gamma must be in [0, 1] (the share of largest |delta| breadcrumbs drops), got {gamma}"
        )));
    }
    let crumbs = Sparsify::Breadcrumbs { density, gamma };
    let epsilon = req.epsilon.unwrap_or(DEFAULT_EPSILON);
    if method_name.is_della() {
        check_della(density, epsilon).map_err(|_| {
            Error::InvalidParameter(format!(
                "epsilon must be >= 0 with density - epsilon > 0 and density + epsilon < 1 \
                 (got density {density}, epsilon {epsilon}); lower epsilon or move density"
            ))
        })?;
    }
    let della = Sparsify::Della {
        density,
        epsilon,
        rescale,
        seed,
    };
    Ok((dare, crumbs, della))
}

/// mergekit 0.1.5's default `gamma` (breadcrumbs) and `epsilon` (DELLA).
const DEFAULT_GAMMA: f64 = 0.01;
const DEFAULT_EPSILON: f64 = 0.15;

/// A 422 for a parameter the method does not have: `renormalize` belongs to `sign_consistent`
/// and `ties`, `normalize` to the task-vector family (mergekit's name), `rescale` to DARE and
/// DELLA, `gamma` to breadcrumbs, `epsilon` to DELLA, `trim` to `ties`. (mergekit also has
/// `rescale` for breadcrumbs, off by default; codemerge does not offer it.)
fn check_parameters_of(req: &MergeRequest, m: MethodName) -> Result<()> {
    let refused = [
        (
            "renormalize",
            req.renormalize.is_some() && m.is_task_vector(),
        ),
        ("normalize", req.normalize.is_some() && !m.is_task_vector()),
        (
            "rescale",
            req.rescale.is_some() && !(m.is_dare() || m.is_della()),
        ),
        ("gamma", req.gamma.is_some() && !m.is_breadcrumbs()),
        ("epsilon", req.epsilon.is_some() && !m.is_della()),
        ("trim", req.trim.is_some() && m != MethodName::Ties),
    ];
    match refused.iter().find(|(_, r)| *r) {
        None => Ok(()),
        Some((name, _)) => Err(Error::InvalidParameter(format!(
            "method {} has no parameter `{name}` (`renormalize` is for sign_consistent and \
             ties; `normalize` for task_arithmetic, dare_*, breadcrumbs* and della*; `rescale` \
             for dare_linear, dare_ties, della and della_linear; `gamma` for breadcrumbs and \
             breadcrumbs_ties; `epsilon` for della and della_linear; `trim` for ties)",
            m.as_str()
        ))),
    }
}

/// DELLA ranks |δ| in slabs held whole (`math::merge::della`): a tensor whose slab is larger
/// than `DELLA_SLAB_MAX` elements is refused.
fn check_della_slabs(plan: &[TensorPlan]) -> Result<()> {
    for t in plan.iter().filter(|t| t.float.is_some()) {
        let slab = DellaGroups::of_shape(&t.shape).slab();
        if slab > DELLA_SLAB_MAX {
            return Err(Error::InvalidParameter(format!(
                "della ranks |delta| along dim 1 in runs of dims 1.. held whole, at most \
                 {DELLA_SLAB_MAX} elements; tensor `{}` (shape {:?}) has {slab}: leave it out \
                 with `tensors`",
                t.name, t.shape
            )));
        }
    }
    Ok(())
}

/// Whether an explicit list of `weights` is used as sent rather than normalised to sum 1: for
/// the task-vector family without `normalize`, as mergekit takes weights.
fn weights_as_sent(method: &Method) -> bool {
    matches!(method, Method::TaskVector(tv) if !tv.normalize)
        || matches!(
            method,
            Method::Geometric(Geometric::Multislerp {
                normalize: false,
                ..
            })
        )
}

/// The tensors to produce, in the schema's order (those matching `patterns`, when any), with
/// where each input's chunks of them are; and the names of those copied from the first input
/// (not a float dtype).
fn tensor_plan(inputs: &Inputs, patterns: &[String]) -> Result<(Vec<TensorPlan>, Vec<String>)> {
    let input_idx: Vec<_> = inputs.manifests.iter().map(chunks_by_tensor).collect();
    let base_idx = inputs.base.as_ref().map(chunks_by_tensor);
    let mut plan = Vec::new();
    let mut copied = Vec::new();
    for t in &inputs.schema.tensors {
        if !patterns.is_empty() && !patterns.iter().any(|p| glob_match(p, &t.name)) {
            continue;
        }
        let float = FloatDtype::from_safetensors_name(&t.dtype);
        let chunks: Vec<Vec<ChunkId>> = input_idx
            .iter()
            .map(|m| chunks_of(m, &t.name, "manifest"))
            .collect::<Result<_>>()?;
        let base = match (&base_idx, float) {
            (Some(b), Some(_)) => Some(chunks_of(b, &t.name, "base")?),
            _ => None,
        };
        if float.is_none() {
            copied.push(t.name.clone());
        }
        plan.push(TensorPlan {
            name: t.name.clone(),
            dtype: t.dtype.clone(),
            shape: t.shape.clone(),
            float,
            chunks,
            base,
        });
    }
    if plan.is_empty() {
        return Err(Error::InvalidParameter(format!(
            "no tensor matches `tensors` = {patterns:?}"
        )));
    }
    Ok((plan, copied))
}

fn chunks_by_tensor(m: &Manifest) -> HashMap<String, Vec<ChunkId>> {
    m.tensors
        .iter()
        .map(|t| (t.info.name.clone(), t.chunks.clone()))
        .collect()
}

/// The chunks of `tensor` in a stored checkpoint (`what`: its manifest, or the base's).
fn chunks_of(
    index: &HashMap<String, Vec<ChunkId>>,
    tensor: &str,
    what: &str,
) -> Result<Vec<ChunkId>> {
    index
        .get(tensor)
        .cloned()
        .ok_or_else(|| Error::Internal(format!("{what} lacks tensor `{tensor}`")))
}

/// `trim: model` ranks the |δ| of every merged float tensor together, which needs one key
/// width: F64 magnitudes are not compared with F32/F16/BF16 ones.
fn check_one_key_width(plan: &[TensorPlan]) -> Result<()> {
    let mut floats = plan
        .iter()
        .filter_map(|t| t.float.map(|f| (t, key_bits(f))));
    let Some((first, bits)) = floats.next() else {
        return Ok(());
    };
    match floats.find(|(_, b)| *b != bits) {
        None => Ok(()),
        Some((other, _)) => Err(Error::InvalidParameter(format!(
            "trim \"model\" ranks all merged float tensors together, but F64 tensors cannot be \
             ranked with F32/F16/BF16 ones (`{}` is {}, `{}` is {}); use trim \"tensor\" or \
             restrict `tensors` to F64 or to the others",
            first.name, first.dtype, other.name, other.dtype
        ))),
    }
}

/// The merged file's `__metadata__`: the first selected input's (what loaders check, such as
/// transformers' `from_pretrained` with its `format: pt`), less any `codemerge.*` keys it had
/// (an input that is itself a merge), then this merge's `codemerge.*` keys, each JSON text: the
/// selection and weights, every parameter of the method that decided the result
/// (`renormalize` for `sign_consistent`; `renormalize`, `density`, `scale` for `ties`, and
/// `trim` when it trims; `normalize` and `scale` for the task-vector family, with the
/// parameters of its sparsification, [`sparsify_metadata`]), and the tensors copied.
fn output_metadata(
    mut source: BTreeMap<String, String>,
    selected: &[Selected],
    method_name: MethodName,
    method: &Method,
    trim: TrimScope,
    copied: &[String],
) -> BTreeMap<String, String> {
    source.retain(|k, _| !k.starts_with("codemerge."));
    let json = |v: serde_json::Value| v.to_string();
    let seqs: Vec<u64> = selected.iter().map(|s| s.seq).collect();
    let weights: Vec<f64> = selected.iter().map(|s| s.weight).collect();
    let mut keys = vec![
        ("method", method_name.as_str().to_string()),
        ("selected", json(seqs.into())),
        ("weights", json(weights.into())),
        ("copied", json(copied.into())),
    ];
    match *method {
        Method::SignConsistent { renormalize } => {
            keys.push(("renormalize", json(renormalize.into())))
        }
        Method::Linear => {}
        Method::Ties {
            density,
            scale,
            renormalize,
        } => {
            keys.extend([
                ("renormalize", json(renormalize.into())),
                ("density", json(density.into())),
                ("scale", json(scale.into())),
            ]);
            // Where the trim ranks matters only when it trims (as for the cache key).
            if trim_density(method).is_some() {
                keys.push(("trim", trim.as_str().to_string()));
            }
        }
        Method::Geometric(_) => {}
        Method::Sce { select_topk } => keys.push(("select_topk", json(select_topk.into()))),
        Method::TaskVector(tv) => {
            keys.extend([
                ("normalize", json(tv.normalize.into())),
                ("scale", json(tv.scale.into())),
            ]);
            keys.extend(sparsify_metadata(method, &tv.sparsify));
        }
    }
    if let Method::Geometric(g) = method {
        keys.extend(geometric::metadata_keys(g));
    }
    source.extend(keys.into_iter().map(|(k, v)| (format!("codemerge.{k}"), v)));
    source
}

/// The `codemerge.*` keys of a task vector's sparsification: `density` and `rescale` for DARE,
/// `density` and `gamma` for breadcrumbs, `density`, `epsilon` and `rescale` for DELLA; `seed`
/// and `mask` (the mask's version) when DARE or DELLA drops.
fn sparsify_metadata(method: &Method, sparsify: &Sparsify) -> Vec<(&'static str, String)> {
    let json = |v: serde_json::Value| v.to_string();
    let mut keys = Vec::new();
    match *sparsify {
        Sparsify::None => {}
        Sparsify::Dare {
            density, rescale, ..
        } => keys.extend([
            ("density", json(density.into())),
            ("rescale", json(rescale.into())),
        ]),
        Sparsify::Breadcrumbs { density, gamma } => keys.extend([
            ("density", json(density.into())),
            ("gamma", json(gamma.into())),
        ]),
        Sparsify::Della {
            density,
            epsilon,
            rescale,
            ..
        } => keys.extend([
            ("density", json(density.into())),
            ("epsilon", json(epsilon.into())),
            ("rescale", json(rescale.into())),
        ]),
    }
    // The seed and the mask matter only when something is dropped.
    if let Some((_, _, seed)) = method.dare() {
        keys.extend([("seed", json(seed.into())), ("mask", DARE_MASK.to_string())]);
    }
    if let Some(((_, _, seed), _)) = method.della() {
        keys.extend([
            ("seed", json(seed.into())),
            ("mask", DELLA_MASK.to_string()),
        ]);
    }
    keys
}

/// The merged file's first bytes (the header's length and the header with `meta` as its
/// `__metadata__`) and the whole file's length.
fn output_header(meta: &BTreeMap<String, String>, plan: &[TensorPlan]) -> Result<(Vec<u8>, u64)> {
    let layout: Vec<(String, String, Vec<u64>)> = plan
        .iter()
        .map(|t| (t.name.clone(), t.dtype.clone(), t.shape.clone()))
        .collect();
    let (prefix, infos) =
        build_header(&layout, Some(meta)).map_err(|e| Error::Internal(e.to_string()))?;
    let content_length = prefix.len() as u64 + infos.iter().map(|i| i.nbytes()).sum::<u64>();
    Ok((prefix, content_length))
}

/// The merge cache's key: everything that determines the output (the inputs' chunks in
/// selection order with their seqs and weights, the base's chunks, the method with its
/// parameters, the trim scope when it trims, and the output header).
fn cache_key(inputs: &Inputs, method: &Method, trim: TrimScope, prefix: &[u8]) -> String {
    let mut h = blake3::Hasher::new();
    h.update(b"codemerge merge v1\0");
    for (s, m) in inputs.selected.iter().zip(&inputs.manifests) {
        h.update(&s.seq.to_le_bytes());
        h.update(&s.weight.to_bits().to_le_bytes());
        h.update(m.header.0.as_slice());
        hash_chunks(&mut h, m);
    }
    if let Some(b) = &inputs.base {
        hash_chunks(&mut h, b);
    }
    h.update(format!("{method:?}").as_bytes());
    if trim_density(method).is_some() {
        h.update(format!("{trim:?}").as_bytes());
    }
    h.update(prefix);
    h.finalize().to_hex().to_string()
}

fn hash_chunks(h: &mut blake3::Hasher, m: &Manifest) {
    for t in &m.tensors {
        for c in &t.chunks {
            h.update(&c.0);
        }
    }
}
