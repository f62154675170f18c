//! The HTTP side of the CLI: one client for a server URL and token, the mapping of every
//! failure to a fixed exit code, and streamed uploads and downloads (a checkpoint is never held
//! in memory whole: files go out as a stream of 1 MiB reads and come back chunk by chunk).
//! Local files are looked at, opened or created before their request is sent, so a file
//! problem is a usage error (exit 2) found before the server sees anything, never a failure of
//! the request.

use std::path::{Path, PathBuf};
use std::time::Duration;

use bytes::Bytes;
use reqwest::header::HeaderMap;
use reqwest::{Method, RequestBuilder, Response};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::progress::Progress;

/// Exit codes, fixed: scripts rely on them (documented in `--help` and the README).
pub const EXIT_OK: i32 = 0;
pub const EXIT_CLIENT_ERROR: i32 = 1;
pub const EXIT_USAGE: i32 = 2;
pub const EXIT_SERVER: i32 = 3;

const READ_BYTES: usize = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad arguments or a local file that cannot be read, parsed or written.
    #[error("{0}")]
    Usage(String),
    /// The server refused the request (4xx): its error code and message.
    #[error("{code}: {message} (HTTP {status})")]
    Refused {
        status: u16,
        code: String,
        message: String,
    },
    /// The server failed (5xx or an unexpected answer) or could not be reached.
    #[error("{0}")]
    Server(String),
}

impl CliError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Usage(_) => EXIT_USAGE,
            CliError::Refused { .. } => EXIT_CLIENT_ERROR,
            CliError::Server(_) => EXIT_SERVER,
        }
    }
}

pub type Result<T> = std::result::Result<T, CliError>;

pub fn usage(msg: impl Into<String>) -> CliError {
    CliError::Usage(msg.into())
}

pub struct Client {
    base: String,
    token: Option<String>,
    http: reqwest::Client,
}

impl Client {
    pub fn new(url: &str, token: Option<String>) -> Result<Client> {
        let base = url.trim_end_matches('/').to_string();
        // Built without TLS (lean reqwest features): refuse https:// plainly rather than fail
        // later with a transport error that reads like an unreachable server.
        if !base.starts_with("http://") {
            return Err(usage(format!(
                "--url must start with http:// (got `{url}`); this client speaks plain HTTP, so reach a TLS server through a local proxy or tunnel"
            )));
        }
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .build()
            .map_err(|e| CliError::Server(format!("cannot set up the HTTP client: {e}")))?;
        Ok(Client { base, token, http })
    }

    pub fn request(&self, method: Method, path: &str) -> RequestBuilder {
        let r = self.http.request(method, format!("{}{path}", self.base));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// Sends, and turns transport failures and non-2xx answers into [`CliError`].
    pub async fn send(&self, r: RequestBuilder) -> Result<Response> {
        let resp = r.send().await.map_err(|e| self.transport(e))?;
        if resp.status().is_success() {
            return Ok(resp);
        }
        Err(refusal(resp).await)
    }

    pub async fn json(&self, r: RequestBuilder) -> Result<serde_json::Value> {
        read_json(self.send(r).await?).await
    }

    pub async fn get_json(&self, path: &str) -> Result<serde_json::Value> {
        self.json(self.request(Method::GET, path)).await
    }

    pub fn transport(&self, e: reqwest::Error) -> CliError {
        if e.is_connect() || e.is_timeout() {
            CliError::Server(format!(
                "cannot reach the server at {} ({}); is `codemerge serve` running there? (--url / CODEMERGE_URL)",
                self.base,
                root_cause(&e)
            ))
        } else {
            CliError::Server(format!(
                "the request to {} failed: {}",
                self.base,
                root_cause(&e)
            ))
        }
    }

    /// Sends `r` and streams the body of its successful answer into `out`, through
    /// `out.partial`: created before the request is sent, so an output that cannot be written
    /// fails before the server does any work, and renamed when complete, so a cut-off transfer
    /// never leaves a file that looks whole. Nothing is left behind on a failure.
    pub async fn download(&self, r: RequestBuilder, out: &Path) -> Result<Downloaded> {
        let partial = partial_path(out);
        let file = create_partial(out, &partial).await?;
        let result = async {
            let resp = self.send(r).await?;
            let headers = resp.headers().clone();
            let bytes = write_body(resp, file, &partial).await?;
            tokio::fs::rename(&partial, out).await.map_err(|e| {
                usage(format!(
                    "cannot move the download to {}: {e}",
                    out.display()
                ))
            })?;
            Ok(Downloaded { headers, bytes })
        }
        .await;
        if result.is_err() {
            let _ = tokio::fs::remove_file(&partial).await;
        }
        result
    }
}

/// What a download wrote: the answer's headers and the bytes written.
pub struct Downloaded {
    pub headers: HeaderMap,
    pub bytes: u64,
}

/// The `.partial` file of a download to `out`; `out` itself must not be a directory.
async fn create_partial(out: &Path, partial: &Path) -> Result<tokio::fs::File> {
    if tokio::fs::metadata(out).await.is_ok_and(|m| m.is_dir()) {
        return Err(usage(format!(
            "{} is a directory; the output (-o) is a file path",
            out.display()
        )));
    }
    tokio::fs::File::create(partial)
        .await
        .map_err(|e| usage(format!("cannot create {}: {e}", partial.display())))
}

/// Writes the body of `resp` into `file` chunk by chunk; a body shorter than its
/// Content-Length is a transfer cut off. Returns the bytes written.
async fn write_body(mut resp: Response, mut file: tokio::fs::File, partial: &Path) -> Result<u64> {
    let expected = resp.content_length();
    let cannot_write =
        |e: std::io::Error| usage(format!("cannot write {}: {e}", partial.display()));
    let mut progress = Progress::new("downloading", expected);
    let mut written = 0u64;
    let copied = async {
        while let Some(chunk) = resp.chunk().await.map_err(|e| {
            CliError::Server(format!(
                "the download was cut off after {written} bytes: {}",
                root_cause(&e)
            ))
        })? {
            file.write_all(&chunk).await.map_err(cannot_write)?;
            written += chunk.len() as u64;
            progress.add(chunk.len());
        }
        file.flush().await.map_err(cannot_write)
    }
    .await;
    progress.finish();
    copied?;
    match expected {
        Some(n) if n != written => Err(CliError::Server(format!(
            "the server announced {n} bytes but sent {written}"
        ))),
        _ => Ok(written),
    }
}

/// Where output `out` is written until it is complete: `out.partial` beside it.
pub fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    out.with_file_name(name)
}

/// The innermost error's text: reqwest's own top level only says "error sending request".
fn root_cause(e: &(dyn std::error::Error + 'static)) -> String {
    let mut cur = e;
    while let Some(next) = cur.source() {
        cur = next;
    }
    cur.to_string()
}

/// The body of a successful answer as JSON.
pub async fn read_json(resp: Response) -> Result<serde_json::Value> {
    resp.json()
        .await
        .map_err(|e| CliError::Server(format!("the server's answer is not JSON: {e}")))
}

/// A non-2xx answer as an error, with the server's code and message when it sent the standard
/// error body.
async fn refusal(resp: Response) -> CliError {
    let status = resp.status();
    let text = resp.text().await.unwrap_or_default();
    let parsed: Option<(String, String)> = serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| {
            let e = v.get("error")?;
            Some((
                e.get("code")?.as_str()?.to_string(),
                e.get("message")?.as_str()?.to_string(),
            ))
        });
    let (code, message) = parsed.unwrap_or_else(|| {
        (
            status
                .canonical_reason()
                .unwrap_or("error")
                .to_lowercase()
                .replace(' ', "_"),
            text.trim().chars().take(500).collect(),
        )
    });
    if status.is_client_error() {
        CliError::Refused {
            status: status.as_u16(),
            code,
            message,
        }
    } else if status.is_server_error() {
        CliError::Server(format!(
            "the server failed: {code}: {message} (HTTP {status})"
        ))
    } else {
        CliError::Server(format!("unexpected answer HTTP {status}: {message}"))
    }
}

/// The checkpoint file at `path` as a streamed request body, read 1 MiB at a time, with its
/// length. It is looked at and opened here, before any request is made, so a path that is
/// missing, unreadable or not a regular file is a usage error, not a failed upload.
pub async fn file_body(path: &Path, takes: &str) -> Result<(reqwest::Body, u64)> {
    let cannot_read = |e: std::io::Error| usage(format!("cannot read {}: {e}", path.display()));
    let meta = tokio::fs::metadata(path).await.map_err(cannot_read)?;
    if !meta.is_file() {
        let what = if meta.is_dir() {
            "a directory"
        } else {
            "not a regular file"
        };
        return Err(usage(format!("{} is {what}; {takes}", path.display())));
    }
    let file = tokio::fs::File::open(path).await.map_err(cannot_read)?;
    let len = meta.len();
    let progress = Progress::new("uploading", Some(len));
    let stream = futures_util::stream::unfold(
        (file, progress, false),
        |(mut file, mut progress, done)| async move {
            if done {
                return None;
            }
            let mut buf = vec![0u8; READ_BYTES];
            match file.read(&mut buf).await {
                Ok(0) => {
                    progress.finish();
                    None
                }
                Ok(n) => {
                    buf.truncate(n);
                    progress.add(n);
                    Some((Ok(Bytes::from(buf)), (file, progress, false)))
                }
                Err(e) => Some((Err(e), (file, progress, true))),
            }
        },
    );
    Ok((reqwest::Body::wrap_stream(stream), len))
}
