//! Prometheus text metrics and the per-request middleware (request id, span, log line,
//! counters). Kept by hand (a few counters and one histogram family) rather than with a
//! metrics crate; everything is rendered at scrape time from atomics and two small maps.
//! The merge cache's hits and misses are counted by the cache itself and appended by the
//! `/metrics` handler.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

use super::error::ErrorDetail;
use super::AppState;
use crate::codebook::{CodebookView, MemoryView};

/// The request id header: taken from the request when it is a sensible token, else generated;
/// always echoed in the response.
pub const REQUEST_ID: &str = "x-request-id";

/// Upper bounds of the latency buckets, in seconds (`+Inf` is implied). From a cached JSON
/// answer (about 1 ms) to a multi-GB upload or merge (tens of seconds).
const LATENCY_BUCKETS_S: [f64; 14] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// (method, route, status).
type RequestKey = (String, String, u16);
/// (method, route).
type RouteKey = (String, String);

#[derive(Default)]
struct Histogram {
    /// Per bucket, not cumulative; the last slot is `+Inf`.
    counts: [u64; LATENCY_BUCKETS_S.len() + 1],
    sum_s: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, secs: f64) {
        let i = LATENCY_BUCKETS_S
            .iter()
            .position(|&b| secs <= b)
            .unwrap_or(LATENCY_BUCKETS_S.len());
        self.counts[i] += 1;
        self.sum_s += secs;
        self.count += 1;
    }
}

#[derive(Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<RequestKey, u64>>,
    latency: Mutex<BTreeMap<RouteKey, Histogram>>,
    uploaded_bytes: AtomicU64,
    stored_bytes: AtomicU64,
    dedup_saved_bytes: AtomicU64,
    merged_bytes: AtomicU64,
    merge_ns: AtomicU64,
    merges: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Writes the `# HELP` and `# TYPE` lines of one family.
fn family(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

impl Metrics {
    /// Checkpoint bytes received by an upload (entry or base), whether it commits or not.
    pub fn add_uploaded_bytes(&self, n: u64) {
        self.uploaded_bytes.fetch_add(n, Ordering::Relaxed);
    }

    /// A committed upload of `logical_bytes` that stored `new_bytes` not stored before.
    pub fn add_committed_upload(&self, logical_bytes: u64, new_bytes: u64) {
        self.stored_bytes.fetch_add(new_bytes, Ordering::Relaxed);
        // The new bytes include the upload's own manifest, so a tiny all-new upload can store
        // more than its logical size: nothing was saved then.
        self.dedup_saved_bytes
            .fetch_add(logical_bytes.saturating_sub(new_bytes), Ordering::Relaxed);
    }

    /// A merge stream that sent `bytes` in `secs` of producing them (finished or cut off).
    pub fn add_merge(&self, bytes: u64, secs: f64) {
        self.merged_bytes.fetch_add(bytes, Ordering::Relaxed);
        self.merge_ns
            .fetch_add((secs * 1e9) as u64, Ordering::Relaxed);
        self.merges.fetch_add(1, Ordering::Relaxed);
    }

    fn observe(&self, method: String, route: String, status: u16, secs: f64) {
        *lock(&self.requests)
            .entry((method.clone(), route.clone(), status))
            .or_insert(0) += 1;
        lock(&self.latency)
            .entry((method, route))
            .or_default()
            .observe(secs);
    }

    /// The Prometheus text of every family: requests, the server's counters, per codebook.
    pub fn render(
        &self,
        codebooks: &[CodebookView],
        memory: &[MemoryView],
        server: &ServerCounters,
    ) -> String {
        let mut out = String::new();
        self.render_requests(&mut out);
        self.render_counters(&mut out);
        render_codebooks(&mut out, codebooks, memory);
        server.render(&mut out);
        out
    }

    fn render_requests(&self, out: &mut String) {
        family(
            out,
            "codemerge_http_requests_total",
            "counter",
            "HTTP requests by method, route template and status.",
        );
        for ((m, r, s), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                out,
                "codemerge_http_requests_total{{method=\"{m}\",route=\"{r}\",status=\"{s}\"}} {n}"
            );
        }
        family(
            out,
            "codemerge_http_request_duration_seconds",
            "histogram",
            "Time from a request's arrival to its response headers, by method and route template (a streamed body continues after).",
        );
        for ((m, r), h) in lock(&self.latency).iter() {
            let labels = format!("method=\"{m}\",route=\"{r}\"");
            let mut cumulative = 0;
            for (i, n) in h.counts.iter().enumerate() {
                cumulative += n;
                let le = LATENCY_BUCKETS_S
                    .get(i)
                    .map_or("+Inf".to_string(), f64::to_string);
                let _ = writeln!(
                    out,
                    "codemerge_http_request_duration_seconds_bucket{{{labels},le=\"{le}\"}} {cumulative}"
                );
            }
            let _ = writeln!(
                out,
                "codemerge_http_request_duration_seconds_sum{{{labels}}} {}\ncodemerge_http_request_duration_seconds_count{{{labels}}} {}",
                h.sum_s, h.count
            );
        }
    }

    fn render_counters(&self, out: &mut String) {
        let counters: [(&str, &str, &AtomicU64); 5] = [
            ("codemerge_uploaded_bytes_total", "Checkpoint bytes received by entry and base uploads, committed or not.", &self.uploaded_bytes),
            ("codemerge_stored_bytes_total", "Bytes of chunks committed uploads stored for the first time (deduplication is global).", &self.stored_bytes),
            ("codemerge_dedup_saved_bytes_total", "Logical bytes of committed uploads that were already stored and so took no new space.", &self.dedup_saved_bytes),
            ("codemerge_merged_bytes_total", "Bytes of merged checkpoints sent.", &self.merged_bytes),
            ("codemerge_merges_total", "Merged checkpoints streamed (finished or cut off by the client).", &self.merges),
        ];
        for (name, help, v) in counters {
            family(out, name, "counter", help);
            let _ = writeln!(out, "{name} {}", v.load(Ordering::Relaxed));
        }
        family(
            out,
            "codemerge_merge_seconds_total",
            "counter",
            "Seconds spent producing merged checkpoints; merged bytes over this is the merge throughput.",
        );
        let _ = writeln!(
            out,
            "codemerge_merge_seconds_total {}",
            self.merge_ns.load(Ordering::Relaxed) as f64 / 1e9
        );
    }
}

fn render_codebooks(out: &mut String, codebooks: &[CodebookView], memory: &[MemoryView]) {
    type Gauge = fn(&CodebookView) -> u64;
    let gauges: [(&str, &str, Gauge); 4] = [
        ("codemerge_codebook_entries", "Entries per codebook.", |c| {
            c.stats.entries
        }),
        (
            "codemerge_codebook_stored_bytes",
            "Bytes of distinct chunks per codebook.",
            |c| c.stats.stored_bytes,
        ),
        (
            "codemerge_codebook_logical_bytes",
            "Bytes of checkpoints as served, per codebook.",
            |c| c.stats.logical_bytes,
        ),
        (
            "codemerge_codebook_saved_bytes",
            "Logical bytes minus stored bytes, per codebook: what deduplication and compression save.",
            |c| c.stats.saved_bytes,
        ),
    ];
    for (name, help, get) in gauges {
        family(out, name, "gauge", help);
        for c in codebooks {
            let _ = writeln!(out, "{name}{{codebook=\"{}\"}} {}", c.name, get(c));
        }
    }
    family(
            out,
            "codemerge_codebook_memory_bytes",
            "gauge",
            "Heap bytes held by a codebook's in-memory state: fingerprints (with seqs and cached scores), the leverage engine, the projection.",
        );
    for m in memory {
        for (part, v) in [
            ("fingerprints", m.fingerprint_bytes),
            ("engine", m.engine_bytes),
            ("projection", m.projection_bytes),
        ] {
            let _ = writeln!(
                out,
                "codemerge_codebook_memory_bytes{{codebook=\"{}\",part=\"{part}\"}} {v}",
                m.name
            );
        }
    }
}

/// Counters the service keeps itself: merge cache (hits, misses), `ties` trim cuts (found by
/// a band pass, by radix passes) and chunk checks on read (by BLAKE3, by CRC).
pub struct ServerCounters {
    pub merge_cache: (u64, u64),
    pub trim_cuts: (u64, u64),
    pub chunk_checks: (u64, u64),
}

impl ServerCounters {
    fn render(&self, out: &mut String) {
        let (hits, misses) = self.merge_cache;
        family(
            out,
            "codemerge_merge_cache_hits_total",
            "counter",
            "Merges answered from the cache of recent outputs.",
        );
        let _ = writeln!(out, "codemerge_merge_cache_hits_total {hits}");
        family(
            out,
            "codemerge_merge_cache_misses_total",
            "counter",
            "Merges computed.",
        );
        let _ = writeln!(out, "codemerge_merge_cache_misses_total {misses}");
        let (band, passes) = self.trim_cuts;
        family(out, "codemerge_trim_cuts_total", "counter", "ties trim cuts and SCE variance cuts found, by one band pass or by radix passes (a band that missed or outgrew --trim-memory-bytes).");
        let _ = writeln!(out, "codemerge_trim_cuts_total{{way=\"band\"}} {band}");
        let _ = writeln!(out, "codemerge_trim_cuts_total{{way=\"passes\"}} {passes}");
        let (hashed, crc) = self.chunk_checks;
        family(out, "codemerge_chunk_checks_total", "counter", "Chunks checked on read: by BLAKE3 against their name (a first read, or a CRC that differed), or by a CRC32C (of their last check, for a read past --verify-window-seconds; taken by the upload that wrote them into files, for their first read).");
        let _ = writeln!(
            out,
            "codemerge_chunk_checks_total{{way=\"blake3\"}} {hashed}"
        );
        let _ = writeln!(out, "codemerge_chunk_checks_total{{way=\"crc32c\"}} {crc}");
    }
}

/// The client's `X-Request-Id` when it is 1 to 128 characters of `[A-Za-z0-9._:-]` (anything
/// else could forge log lines or bloat them), else a fresh random one.
fn request_id(headers: &HeaderMap) -> String {
    headers
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| {
            (1..=128).contains(&v.len())
                && v.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"._:-".contains(&b))
        })
        .map(str::to_string)
        .unwrap_or_else(|| format!("{:032x}", rand::random::<u128>()))
}

/// Middleware, outermost: gives the request an id and a span carrying it (so every log line of
/// the request has it), logs one line when the response is ready (and, before it, the inside
/// detail an error answer carries), echoes the id, and counts the request under its route template (never the raw path, which would make one series per
/// codebook and seq). Logs no header values (tokens) and no bodies.
pub async fn record(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().as_str().to_string();
    let id = request_id(req.headers());
    let span = tracing::info_span!("request", request_id = %id);
    let start = Instant::now();
    let mut resp = next.run(req).instrument(span.clone()).await;
    let secs = start.elapsed().as_secs_f64();
    let status = resp.status().as_u16();
    span.in_scope(|| {
        let error = resp.extensions().get::<ErrorDetail>();
        if let Some(ErrorDetail { code, detail: Some(detail) }) = error {
            // The one place an error's inside detail is logged (see `http::error`).
            tracing::error!(error.code = code, error.detail = %detail, "request failed");
        }
        let code = error.map(|e| e.code);
        tracing::info!(http.method = %method, http.route = %route, http.status = status, error.code = code, duration_ms = secs * 1e3, "request");
    });
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert(REQUEST_ID, v);
    }
    app.metrics.observe(method, route, status, secs);
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_end_with_inf() {
        let m = Metrics::default();
        for s in [0.0005, 0.003, 0.003, 100.0] {
            m.observe("GET".into(), "/x".into(), 200, s);
        }
        let text = m.render(
            &[],
            &[],
            &ServerCounters {
                merge_cache: (0, 0),
                trim_cuts: (0, 0),
                chunk_checks: (0, 0),
            },
        );
        let series = |le: &str| {
            let key = format!(
                "codemerge_http_request_duration_seconds_bucket{{method=\"GET\",route=\"/x\",le=\"{le}\"}} "
            );
            text.lines()
                .find_map(|l| l.strip_prefix(&key))
                .unwrap_or_else(|| panic!("no bucket {le} in {text}"))
                .to_string()
        };
        assert_eq!(series("0.001"), "1");
        assert_eq!(series("0.0025"), "1");
        assert_eq!(series("0.005"), "3");
        assert_eq!(series("30"), "3");
        assert_eq!(series("+Inf"), "4");
        assert!(text.contains(
            "codemerge_http_request_duration_seconds_count{method=\"GET\",route=\"/x\"} 4\n"
        ));
    }

    #[test]
    fn a_request_id_is_taken_only_when_it_is_a_plain_token() {
        let mut h = HeaderMap::new();
        h.insert(REQUEST_ID, HeaderValue::from_static("job-7.step:12"));
        assert_eq!(request_id(&h), "job-7.step:12");
        h.insert(REQUEST_ID, HeaderValue::from_static("a b\" x=1"));
        let generated = request_id(&h);
        assert_eq!(generated.len(), 32);
        assert!(generated.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_ne!(request_id(&HeaderMap::new()), generated);
    }
}
