//! Prometheus text metrics: requests by route and status, their total latency, merged bytes,
//! and per-codebook gauges. Kept by hand (a few counters) rather than with a metrics crate.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

use super::AppState;
use crate::codebook::CodebookView;

/// (method, route, status).
type RequestKey = (String, String, u16);

#[derive(Default)]
pub struct Metrics {
    /// → (count, total seconds).
    requests: Mutex<BTreeMap<RequestKey, (u64, f64)>>,
    merged_bytes: AtomicU64,
}

impl Metrics {
    pub fn add_merged_bytes(&self, n: u64) {
        self.merged_bytes.fetch_add(n, Ordering::Relaxed);
    }

    pub fn render(&self, codebooks: &[CodebookView]) -> String {
        let mut out = String::new();
        out.push_str("# HELP codemerge_http_requests_total HTTP requests by route and status.\n# TYPE codemerge_http_requests_total counter\n");
        let reqs = self.requests.lock().unwrap_or_else(|p| p.into_inner());
        for ((m, r, s), (n, _)) in reqs.iter() {
            let _ = writeln!(
                out,
                "codemerge_http_requests_total{{method=\"{m}\",route=\"{r}\",status=\"{s}\"}} {n}"
            );
        }
        out.push_str("# HELP codemerge_http_request_seconds_sum Total time spent answering, by route and status.\n# TYPE codemerge_http_request_seconds_sum counter\n");
        for ((m, r, s), (_, t)) in reqs.iter() {
            let _ = writeln!(out, "codemerge_http_request_seconds_sum{{method=\"{m}\",route=\"{r}\",status=\"{s}\"}} {t}");
        }
        drop(reqs);
        let _ = writeln!(
            out,
            "# HELP codemerge_merged_bytes_total Bytes of merged checkpoints sent.\n# TYPE codemerge_merged_bytes_total counter\ncodemerge_merged_bytes_total {}",
            self.merged_bytes.load(Ordering::Relaxed)
        );
        out.push_str("# HELP codemerge_codebook_entries Entries per codebook.\n# TYPE codemerge_codebook_entries gauge\n");
        for c in codebooks {
            let _ = writeln!(
                out,
                "codemerge_codebook_entries{{codebook=\"{}\"}} {}",
                c.name, c.stats.entries
            );
        }
        out.push_str("# HELP codemerge_codebook_stored_bytes Bytes of distinct chunks per codebook.\n# TYPE codemerge_codebook_stored_bytes gauge\n");
        for c in codebooks {
            let _ = writeln!(
                out,
                "codemerge_codebook_stored_bytes{{codebook=\"{}\"}} {}",
                c.name, c.stats.stored_bytes
            );
        }
        out.push_str("# HELP codemerge_codebook_logical_bytes Bytes of checkpoints as served, per codebook.\n# TYPE codemerge_codebook_logical_bytes gauge\n");
        for c in codebooks {
            let _ = writeln!(
                out,
                "codemerge_codebook_logical_bytes{{codebook=\"{}\"}} {}",
                c.name, c.stats.logical_bytes
            );
        }
        out
    }
}

/// Middleware: counts every request under its route template (never the raw path, which would
/// make one series per codebook and seq).
pub async fn record(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().as_str().to_string();
    let start = Instant::now();
    let resp = next.run(req).await;
    let secs = start.elapsed().as_secs_f64();
    let status = resp.status().as_u16();
    tracing::debug!(http.method = %method, http.route = %route, http.status = status, duration_ms = secs * 1e3, "request");
    let mut reqs = app
        .metrics
        .requests
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    let e = reqs.entry((method, route, status)).or_insert((0, 0.0));
    e.0 += 1;
    e.1 += secs;
    resp
}
