//! `/leverage`, `/select`, `/merge` and `/merged`: queries over a codebook's fingerprints and
//! the streamed merged checkpoint.

use std::collections::HashMap;

use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::codebooks::parse_json;
use super::entries::query_u64;
use super::stream::blocking_body;
use super::{ApiError, AppState};
use crate::codebook::config::WeightsKind;
use crate::codebook::merge::MergeRequest;
use crate::codebook::query::{LeverageOverrides, SelectRequest, WeightsSpec};
use crate::math::leverage::Normalization;

fn invalid(key: &str, v: &str, what: &str) -> ApiError {
    ApiError::unprocessable(
        "invalid_parameter",
        format!("`{key}` must be {what}, got `{v}`"),
    )
}

fn query_f64(q: &HashMap<String, String>, key: &str) -> Result<Option<f64>, ApiError> {
    q.get(key)
        .map(|v| v.parse::<f64>().map_err(|_| invalid(key, v, "a number")))
        .transpose()
}

fn query_bool(q: &HashMap<String, String>, key: &str) -> Result<Option<bool>, ApiError> {
    q.get(key)
        .map(|v| match v.as_str() {
            "true" | "1" => Ok(true),
            "false" | "0" => Ok(false),
            _ => Err(invalid(key, v, "true or false")),
        })
        .transpose()
}

fn query_normalization(q: &HashMap<String, String>) -> Result<Option<Normalization>, ApiError> {
    q.get("normalization")
        .map(|v| match v.as_str() {
            "rows" => Ok(Normalization::Rows),
            "top_k" => Ok(Normalization::TopK),
            _ => Err(invalid("normalization", v, "rows or top_k")),
        })
        .transpose()
}

fn query_k(q: &HashMap<String, String>) -> Result<Option<usize>, ApiError> {
    Ok(query_u64(q, "k")?.map(|k| k as usize))
}

pub async fn get_leverage(
    State(app): State<AppState>,
    Path(name): Path<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    let o = LeverageOverrides {
        lambda: query_f64(&q, "lambda")?,
        normalization: query_normalization(&q)?,
        center: query_bool(&q, "center")?,
    };
    let k = query_k(&q)?;
    let svc = app.svc.clone();
    let report = super::blocking(move || svc.leverage(&name, &o, k)).await??;
    Ok(Json(report).into_response())
}

pub async fn select(
    State(app): State<AppState>,
    Path(name): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let req: SelectRequest = parse_json(&body, "invalid_parameter")?;
    let svc = app.svc.clone();
    let selected = super::blocking(move || svc.select(&name, &req)).await??;
    Ok(Json(serde_json::json!({ "selected": selected })).into_response())
}

pub async fn merge(
    State(app): State<AppState>,
    Path(name): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let req: MergeRequest = parse_json(&body, "invalid_parameter")?;
    run_merge(app, name, req).await
}

fn list<T: std::str::FromStr>(key: &str, v: &str, what: &str) -> Result<Vec<T>, ApiError> {
    v.split(',')
        .filter(|s| !s.is_empty())
        .map(|s| s.trim().parse::<T>().map_err(|_| invalid(key, v, what)))
        .collect()
}

/// `GET .../merged?strategy=&k=&method=…`: the same merge from query parameters; lists
/// (`seqs`, `weights`, `tensors`) are comma-separated.
pub async fn merged(
    State(app): State<AppState>,
    Path(name): Path<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    const KNOWN: &[&str] = &[
        "strategy",
        "k",
        "seed",
        "seqs",
        "weights",
        "lambda",
        "normalization",
        "center",
        "method",
        "renormalize",
        "density",
        "scale",
        "trim",
        "tensors",
    ];
    if let Some(unknown) = q.keys().find(|k| !KNOWN.contains(&k.as_str())) {
        return Err(ApiError::unprocessable(
            "invalid_parameter",
            format!(
                "unknown query parameter `{unknown}`; known: {}",
                KNOWN.join(", ")
            ),
        ));
    }
    let weights = match q.get("weights").map(String::as_str) {
        None => None,
        Some("leverage") => Some(WeightsSpec::Kind(WeightsKind::Leverage)),
        Some("uniform") => Some(WeightsSpec::Kind(WeightsKind::Uniform)),
        Some(v) => Some(WeightsSpec::List(list(
            "weights",
            v,
            "leverage, uniform or a comma-separated list of numbers",
        )?)),
    };
    let req = MergeRequest {
        strategy: q.get("strategy").cloned(),
        k: query_k(&q)?,
        seed: query_u64(&q, "seed")?,
        seqs: q
            .get("seqs")
            .map(|v| list("seqs", v, "a comma-separated list of seqs"))
            .transpose()?,
        weights,
        lambda: query_f64(&q, "lambda")?,
        normalization: query_normalization(&q)?,
        center: query_bool(&q, "center")?,
        method: q.get("method").cloned(),
        renormalize: query_bool(&q, "renormalize")?,
        density: query_f64(&q, "density")?,
        scale: query_f64(&q, "scale")?,
        trim: q.get("trim").cloned(),
        tensors: q.get("tensors").map(|v| {
            v.split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect()
        }),
    };
    run_merge(app, name, req).await
}

async fn run_merge(app: AppState, name: String, req: MergeRequest) -> Result<Response, ApiError> {
    let svc = app.svc.clone();
    let job = super::blocking(move || svc.plan_merge(&name, &req)).await??;
    let seqs: Vec<String> = job.selected.iter().map(|s| s.seq.to_string()).collect();
    let weights: Vec<String> = job.selected.iter().map(|s| s.weight.to_string()).collect();
    let len = job.content_length;
    let method = job.method_name.as_str();
    let metrics = app.metrics.clone();
    let body = blocking_body(
        std::time::Duration::from_secs(app.limits.stall_timeout_s),
        move |emit| {
            let mut sent = 0u64;
            let mut counting = |b: Bytes| {
                sent += b.len() as u64;
                emit(b)
            };
            let start = std::time::Instant::now();
            let r = job.run(&mut counting).map_err(|e| e.to_string());
            metrics.add_merge(sent, start.elapsed().as_secs_f64());
            r
        },
    );
    let mut resp = body.into_response();
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    h.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_static("attachment; filename=\"merged.safetensors\""),
    );
    h.insert(
        "x-codemerge-selected",
        HeaderValue::from_str(&seqs.join(",")).map_err(|_| ApiError::bad_request("bad header"))?,
    );
    h.insert(
        "x-codemerge-weights",
        HeaderValue::from_str(&weights.join(","))
            .map_err(|_| ApiError::bad_request("bad header"))?,
    );
    h.insert("x-codemerge-method", HeaderValue::from_static(method));
    Ok(resp)
}
