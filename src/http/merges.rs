//! `/leverage`, `/select`, `/merge` and `/merged`: queries over a codebook's fingerprints and
//! the streamed merged checkpoint.

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Deserializer};

use super::extract::{de, CodebookPath, JsonBody, JsonCode, Path, Query};
use super::stream::safetensors_response;
use super::{call, ApiError, AppState};
use crate::codebook::config::Normalization;
use crate::codebook::config::WeightsKind;
use crate::codebook::merge::MergeRequest;
use crate::codebook::query::{LeverageOverrides, SelectRequest, WeightsSpec};

impl JsonCode for SelectRequest {
    const CODE: &'static str = "invalid_parameter";
}

impl JsonCode for MergeRequest {
    const CODE: &'static str = "invalid_parameter";
}

/// `GET .../leverage?k=&lambda=&normalization=&center=`; unknown parameters are ignored.
#[derive(Deserialize)]
pub struct LeverageQuery {
    #[serde(default, deserialize_with = "de::int")]
    k: Option<usize>,
    #[serde(default, deserialize_with = "de::number")]
    lambda: Option<f64>,
    #[serde(default, deserialize_with = "normalization")]
    normalization: Option<Normalization>,
    #[serde(default, deserialize_with = "de::boolean")]
    center: Option<bool>,
}

fn normalization<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Normalization>, D::Error> {
    match String::deserialize(d)?.as_str() {
        "rows" => Ok(Some(Normalization::Rows)),
        "top_k" => Ok(Some(Normalization::TopK)),
        other => Err(serde::de::Error::custom(format!(
            "must be rows or top_k, got `{other}`"
        ))),
    }
}

pub async fn get_leverage(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    Query(q): Query<LeverageQuery>,
) -> Result<Response, ApiError> {
    let o = LeverageOverrides {
        lambda: q.lambda,
        normalization: q.normalization,
        center: q.center,
    };
    let body = call(&app, move |svc| svc.leverage_json(&name, &o, q.k)).await?;
    Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response())
}

pub async fn select(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    JsonBody(req): JsonBody<SelectRequest>,
) -> Result<Response, ApiError> {
    let selected = call(&app, move |svc| svc.select(&name, &req)).await?;
    Ok(Json(serde_json::json!({ "selected": selected })).into_response())
}

pub async fn merge(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    JsonBody(req): JsonBody<MergeRequest>,
) -> Result<Response, ApiError> {
    run_merge(app, name, req).await
}

/// `GET .../merged?strategy=&k=&method=…`: the fields of a merge request as query parameters;
/// lists (`seqs`, `weights`, `tensors`) are comma-separated. Unknown parameters are refused: a
/// typo would otherwise change the merge silently.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MergedQuery {
    strategy: Option<String>,
    #[serde(default, deserialize_with = "de::int")]
    k: Option<usize>,
    #[serde(default, deserialize_with = "de::int")]
    seed: Option<u64>,
    #[serde(default, deserialize_with = "de::seqs")]
    seqs: Option<Vec<u64>>,
    #[serde(default, deserialize_with = "weights")]
    weights: Option<WeightsSpec>,
    #[serde(default, deserialize_with = "de::number")]
    lambda: Option<f64>,
    #[serde(default, deserialize_with = "normalization")]
    normalization: Option<Normalization>,
    #[serde(default, deserialize_with = "de::boolean")]
    center: Option<bool>,
    method: Option<String>,
    #[serde(default, deserialize_with = "de::boolean")]
    renormalize: Option<bool>,
    #[serde(default, deserialize_with = "de::boolean")]
    normalize: Option<bool>,
    #[serde(default, deserialize_with = "de::number")]
    density: Option<f64>,
    #[serde(default, deserialize_with = "de::boolean")]
    rescale: Option<bool>,
    #[serde(default, deserialize_with = "de::number")]
    scale: Option<f64>,
    #[serde(default, deserialize_with = "de::number")]
    gamma: Option<f64>,
    #[serde(default, deserialize_with = "de::number")]
    epsilon: Option<f64>,
    trim: Option<String>,
    #[serde(default, deserialize_with = "de::names")]
    tensors: Option<Vec<String>>,
    #[serde(default, deserialize_with = "de::number")]
    t: Option<f64>,
    #[serde(default, deserialize_with = "de::boolean")]
    use_base: Option<bool>,
    #[serde(default, deserialize_with = "de::int")]
    max_iter: Option<u32>,
    #[serde(default, deserialize_with = "de::number")]
    tol: Option<f64>,
    #[serde(default, deserialize_with = "de::boolean")]
    filter_wise: Option<bool>,
    #[serde(default, deserialize_with = "de::boolean")]
    nuslerp_flatten: Option<bool>,
    #[serde(default, deserialize_with = "de::boolean")]
    nuslerp_row_wise: Option<bool>,
    #[serde(default, deserialize_with = "de::number")]
    select_topk: Option<f64>,
}

/// `leverage`, `uniform`, or a comma-separated list of numbers.
fn weights<'de, D: Deserializer<'de>>(d: D) -> Result<Option<WeightsSpec>, D::Error> {
    let text = String::deserialize(d)?;
    Ok(Some(match text.as_str() {
        "leverage" => WeightsSpec::Kind(WeightsKind::Leverage),
        "uniform" => WeightsSpec::Kind(WeightsKind::Uniform),
        _ => WeightsSpec::List(
            de::list(
                &text,
                "leverage, uniform or a comma-separated list of numbers",
            )
            .map_err(serde::de::Error::custom)?,
        ),
    }))
}

impl From<MergedQuery> for MergeRequest {
    fn from(q: MergedQuery) -> MergeRequest {
        MergeRequest {
            strategy: q.strategy,
            k: q.k,
            seed: q.seed,
            seqs: q.seqs,
            weights: q.weights,
            lambda: q.lambda,
            normalization: q.normalization,
            center: q.center,
            method: q.method,
            renormalize: q.renormalize,
            normalize: q.normalize,
            density: q.density,
            rescale: q.rescale,
            scale: q.scale,
            gamma: q.gamma,
            epsilon: q.epsilon,
            trim: q.trim,
            tensors: q.tensors,
            t: q.t,
            use_base: q.use_base,
            max_iter: q.max_iter,
            tol: q.tol,
            filter_wise: q.filter_wise,
            nuslerp_flatten: q.nuslerp_flatten,
            nuslerp_row_wise: q.nuslerp_row_wise,
            select_topk: q.select_topk,
        }
    }
}

pub async fn merged(
    State(app): State<AppState>,
    Path(CodebookPath { name }): Path<CodebookPath>,
    Query(q): Query<MergedQuery>,
) -> Result<Response, ApiError> {
    run_merge(app, name, q.into()).await
}

/// Plans the merge (a 4xx before the answer starts if anything is wrong), then streams it;
/// the selection is also in the `X-Codemerge-*` headers.
async fn run_merge(app: AppState, name: String, req: MergeRequest) -> Result<Response, ApiError> {
    let job = call(&app, move |svc| svc.plan_merge(&name, &req)).await?;
    let seqs: Vec<String> = job.selected.iter().map(|s| s.seq.to_string()).collect();
    let weights: Vec<String> = job.selected.iter().map(|s| s.weight.to_string()).collect();
    let method = job.method_name.as_str();
    let metrics = app.metrics.clone();
    let mut resp = safetensors_response(
        job.content_length,
        "merged.safetensors",
        app.stall(),
        move |emit| {
            let mut sent = 0u64;
            let mut counting = |b: Bytes| {
                sent += b.len() as u64;
                emit(b)
            };
            let start = std::time::Instant::now();
            let r = job.run(&mut counting);
            metrics.add_merge(sent, start.elapsed().as_secs_f64());
            r
        },
    );
    let h = resp.headers_mut();
    // Seqs and weights are digits, dots, signs and commas: always a valid header value.
    let header = |v: Vec<String>| {
        HeaderValue::from_str(&v.join(","))
            .map_err(|e| ApiError::internal(format!("a selection header: {e}")))
    };
    h.insert("x-codemerge-selected", header(seqs)?);
    h.insert("x-codemerge-weights", header(weights)?);
    h.insert("x-codemerge-method", HeaderValue::from_static(method));
    Ok(resp)
}
