//! Leverage reports and selections: which entries, in which order, with which weights (the
//! ridge leverage selection of the CodeMerge paper, arXiv 2505.16524, and the other strategies
//! of `POST .../select` in api/openapi.yaml). Pure maths lives in `math`; this file maps
//! requests onto it.

use bytes::Bytes;
use serde::{Deserialize, Serialize};

use super::config::{validate_lambda, CodebookConfig, WeightsKind};
use super::snapshot::{ScoreView, Snapshot};
use super::{Error, Result, Service};
use crate::math::leverage::{LeverageParams, Normalization};
use crate::math::select;

/// Overrides of the codebook's leverage parameters (a request may take a slower path).
#[derive(Clone, Debug, Default, Deserialize)]
pub struct LeverageOverrides {
    pub lambda: Option<f64>,
    pub normalization: Option<Normalization>,
    pub center: Option<bool>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum WeightsSpec {
    Kind(WeightsKind),
    List(Vec<f64>),
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectRequest {
    pub strategy: Option<String>,
    pub k: Option<usize>,
    pub seed: Option<u64>,
    pub seqs: Option<Vec<u64>>,
    pub weights: Option<WeightsSpec>,
    pub lambda: Option<f64>,
    pub normalization: Option<Normalization>,
    pub center: Option<bool>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Selected {
    pub seq: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    pub weight: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SeqScore {
    pub seq: u64,
    pub score: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LeverageReport {
    pub n: usize,
    pub lambda: f64,
    pub normalization: Normalization,
    pub center: bool,
    pub scores: Vec<SeqScore>,
    pub top_k: Vec<Selected>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Strategy {
    Leverage,
    Recent,
    Random,
    KmeansPp,
    Explicit,
}

impl Strategy {
    pub fn parse(s: &str) -> Result<Strategy> {
        Ok(match s {
            "leverage" => Strategy::Leverage,
            "recent" => Strategy::Recent,
            "random" => Strategy::Random,
            // `+` means a space in a query string, so `kmeans++` may arrive as `kmeans  `.
            "kmeans++" | "kmeanspp" | "kmeans  " => Strategy::KmeansPp,
            "explicit" => Strategy::Explicit,
            other => {
                return Err(Error::UnsupportedStrategy(format!(
                    "unknown strategy `{other}`; use leverage, recent, random, kmeans++ (or kmeanspp) or explicit"
                )))
            }
        })
    }
}

/// The codebook's leverage parameters with a request's overrides. (A request's k changes how
/// many are selected, not c: `GET .../leverage` in api/openapi.yaml.)
fn params_with(config: &CodebookConfig, o: &LeverageOverrides) -> Result<LeverageParams> {
    let mut p = config.leverage_params();
    if let Some(l) = o.lambda {
        validate_lambda(l).map_err(Error::InvalidParameter)?;
        p.lambda = l;
    }
    if let Some(n) = o.normalization {
        p.normalization = n;
    }
    if let Some(c) = o.center {
        p.center = c;
    }
    Ok(p)
}

fn check_k(k: usize) -> Result<usize> {
    if k == 0 {
        return Err(Error::InvalidParameter("k must be at least 1".into()));
    }
    Ok(k)
}

/// The top-k selection with its weights: with the codebook's own parameters, the engine's
/// fast path.
fn leverage_top(
    view: &ScoreView,
    params: &LeverageParams,
    k: usize,
    weights: WeightsKind,
) -> Result<Vec<Selected>> {
    let top = view.top(params, k)?;
    let picked: Vec<f64> = top.iter().map(|&(_, s)| s).collect();
    let w = match weights {
        WeightsKind::Leverage => select::leverage_weights(&picked),
        WeightsKind::Uniform => select::uniform_weights(top.len()),
    };
    Ok(top
        .iter()
        .zip(w)
        .map(|(&(i, s), w)| Selected {
            seq: view.seqs()[i],
            score: Some(s),
            weight: w,
        })
        .collect())
}

fn leverage_report(
    view: &ScoreView,
    params: &LeverageParams,
    k: usize,
    weights: WeightsKind,
) -> Result<LeverageReport> {
    let scores = view.scores(params)?;
    let top_k = leverage_top(view, params, k, weights)?;
    Ok(LeverageReport {
        n: view.len(),
        lambda: params.lambda,
        normalization: params.normalization,
        center: params.center,
        scores: view
            .seqs()
            .iter()
            .zip(scores.iter())
            .map(|(&seq, &score)| SeqScore { seq, score })
            .collect(),
        top_k,
    })
}

impl Service {
    /// `GET .../leverage` as its JSON body, rendered once per snapshot (see
    /// `ScoreView::rendered`).
    pub fn leverage_json(
        &self,
        name: &str,
        o: &LeverageOverrides,
        k: Option<usize>,
    ) -> Result<Bytes> {
        let snapshot = self.read_resident(&*self.codebook(name)?)?;
        let config = &snapshot.record.config;
        let params = params_with(config, o)?;
        let k = check_k(k.unwrap_or(config.top_k))?;
        let view = snapshot.scores()?;
        view.rendered(&params, k, || {
            let report = leverage_report(view, &params, k, config.weights)?;
            let body = serde_json::to_vec(&report)
                .map_err(|e| Error::Internal(format!("rendering the leverage report: {e}")))?;
            Ok(Bytes::from(body))
        })
    }

    pub fn select(&self, name: &str, req: &SelectRequest) -> Result<Vec<Selected>> {
        let snapshot = self.read_resident(&*self.codebook(name)?)?;
        select_in(&snapshot, req)
    }
}

/// Resolves a selection against one snapshot of a codebook.
pub(crate) fn select_in(snapshot: &Snapshot, req: &SelectRequest) -> Result<Vec<Selected>> {
    let strategy = Strategy::parse(req.strategy.as_deref().unwrap_or("leverage"))?;
    if strategy != Strategy::Explicit
        && (req.seqs.is_some() || matches!(req.weights, Some(WeightsSpec::List(_))))
    {
        return Err(Error::InvalidParameter(
            "`seqs` and a list of `weights` go with strategy `explicit`".into(),
        ));
    }
    let view = snapshot.scores()?;
    let config = &snapshot.record.config;
    if view.len() == 0 {
        return Err(Error::Empty(snapshot.record.name.clone()));
    }
    let k = check_k(req.k.unwrap_or(config.top_k))?;
    let seed = req.seed.unwrap_or(0);
    let seqs = view.seqs();
    Ok(match strategy {
        Strategy::Leverage => requested_leverage_top(view, config, req, k)?,
        Strategy::Recent => uniform(seqs, select::recent(seqs, k)?),
        Strategy::Random => uniform(seqs, select::random(seqs, k, seed)?),
        Strategy::KmeansPp => {
            let (z, d) = (view.z_block(), view.dim());
            uniform(seqs, select::kmeans_pp(&z, d, seqs, k, seed)?)
        }
        Strategy::Explicit => explicit(snapshot, req)?,
    })
}

/// The rows `idx` (into `seqs`) with equal weights and no score.
fn uniform(seqs: &[u64], idx: Vec<usize>) -> Vec<Selected> {
    let w = select::uniform_weights(idx.len());
    idx.into_iter()
        .zip(w)
        .map(|(i, w)| Selected {
            seq: seqs[i],
            score: None,
            weight: w,
        })
        .collect()
}

/// Strategy `leverage` with the request's overrides and `weights` kind.
fn requested_leverage_top(
    view: &ScoreView,
    config: &CodebookConfig,
    req: &SelectRequest,
    k: usize,
) -> Result<Vec<Selected>> {
    let o = LeverageOverrides {
        lambda: req.lambda,
        normalization: req.normalization,
        center: req.center,
    };
    let params = params_with(config, &o)?;
    let weights = match &req.weights {
        Some(WeightsSpec::Kind(w)) => *w,
        _ => config.weights,
    };
    leverage_top(view, &params, k, weights)
}

/// Strategy `explicit`: the request's seqs, in its order, each once, with its weights
/// (normalised) or equal ones.
fn explicit(snapshot: &Snapshot, req: &SelectRequest) -> Result<Vec<Selected>> {
    let list = req.seqs.clone().unwrap_or_default();
    if list.is_empty() {
        return Err(Error::InvalidParameter(
            "strategy `explicit` needs a non-empty `seqs` list".into(),
        ));
    }
    let mut seen = std::collections::HashSet::new();
    for s in &list {
        snapshot.entry(*s)?;
        if !seen.insert(*s) {
            return Err(Error::InvalidParameter(format!(
                "seq {s} appears twice in `seqs`"
            )));
        }
    }
    let w = explicit_weights(req.weights.as_ref(), list.len())?;
    Ok(list
        .into_iter()
        .zip(w)
        .map(|(seq, weight)| Selected {
            seq,
            score: None,
            weight,
        })
        .collect())
}

/// The weights of an explicit selection of `n` seqs: a list of one per seq, normalised, or
/// equal weights.
fn explicit_weights(weights: Option<&WeightsSpec>, n: usize) -> Result<Vec<f64>> {
    match weights {
        Some(WeightsSpec::List(w)) => {
            if w.len() != n {
                return Err(Error::InvalidParameter(format!(
                    "`weights` has {} values for {n} seqs; give one weight per seq",
                    w.len(),
                )));
            }
            // Client values: whatever the maths refuses in them is a 422.
            select::normalize_weights(w).map_err(|e| Error::InvalidParameter(e.to_string()))
        }
        Some(WeightsSpec::Kind(WeightsKind::Leverage)) => Err(Error::InvalidParameter(
            "with strategy `explicit`, `weights` is a list of numbers".into(),
        )),
        _ => Ok(select::uniform_weights(n)),
    }
}
