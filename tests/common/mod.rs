//! Test support: runs the real `codemerge` binary on an ephemeral loopback port with its own
//! data directory, and builds safetensors files and multipart uploads.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use reqwest::multipart::{Form, Part};

pub struct Server {
    child: Child,
    pub base: String,
    pub data_dir: PathBuf,
    pub log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Server {
    /// Starts `codemerge serve` on 127.0.0.1:0 and waits for its "serving" log line.
    pub fn start(data_dir: &Path) -> Server {
        Server::start_with(data_dir, &[])
    }

    pub fn start_with(data_dir: &Path, extra: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_codemerge"))
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .env(
                "CODEMERGE_LOG",
                std::env::var("CODEMERGE_TEST_LOG").unwrap_or("info".into()),
            )
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the codemerge binary starts");
        let stderr = child.stderr.take().expect("stderr is piped");
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let log2 = log.clone();
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let (Some(t), Some(rest)) = (&tx, line.split("listen=").nth(1)) {
                    let addr = rest.split_whitespace().next().unwrap_or("").to_string();
                    let _ = t.send(addr);
                    tx = None;
                }
                log2.lock().unwrap().push(line);
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(60))
            .unwrap_or_else(|_| {
                let _ = child.kill();
                panic!(
                    "codemerge did not report its address; log: {:?}",
                    log.lock().unwrap()
                );
            });
        Server {
            child,
            base: format!("http://{addr}"),
            data_dir: data_dir.to_path_buf(),
            log,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// SIGKILL: no shutdown code runs.
    pub fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM and wait for a clean exit.
    pub fn stop(mut self) -> std::process::ExitStatus {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        self.child.wait().expect("the server exits")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn client() -> reqwest::Client {
    reqwest::Client::builder().no_proxy().build().unwrap()
}

/// A tensor for [`safetensors_file`]: name, dtype, shape, little-endian bytes.
pub struct T {
    pub name: String,
    pub dtype: safetensors::Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

pub fn f32_tensor(name: &str, values: &[f32]) -> T {
    T {
        name: name.into(),
        dtype: safetensors::Dtype::F32,
        shape: vec![values.len()],
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

pub fn i64_tensor(name: &str, values: &[i64]) -> T {
    T {
        name: name.into(),
        dtype: safetensors::Dtype::I64,
        shape: vec![values.len()],
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// Serialises with the reference crate.
pub fn safetensors_file(tensors: &[T]) -> Vec<u8> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|t| {
            (
                t.name.clone(),
                safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, None).unwrap()
}

/// Reads an F32 tensor of a safetensors file with the reference crate.
pub fn read_f32(file: &[u8], name: &str) -> Vec<f32> {
    let st = safetensors::SafeTensors::deserialize(file).expect("a valid safetensors file");
    let t = st.tensor(name).expect("the tensor is there");
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

pub fn entry_form(fingerprint: &[f32], checkpoint: Vec<u8>) -> Form {
    Form::new()
        .text("fingerprint", serde_json::to_string(fingerprint).unwrap())
        .part(
            "checkpoint",
            Part::bytes(checkpoint)
                .file_name("ckpt.safetensors")
                .mime_str("application/octet-stream")
                .unwrap(),
        )
}

pub async fn create(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    config: serde_json::Value,
) -> serde_json::Value {
    let r = c
        .put(s.url(&format!("/v1/codebooks/{name}")))
        .json(&config)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "create {name}: {}", r.status());
    r.json().await.unwrap()
}

pub async fn upload(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    form: Form,
) -> (u16, serde_json::Value) {
    let r = c
        .post(s.url(&format!("/v1/codebooks/{name}/entries")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(serde_json::Value::Null))
}

pub async fn get_json(c: &reqwest::Client, s: &Server, path: &str) -> (u16, serde_json::Value) {
    let r = c.get(s.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(serde_json::Value::Null))
}

/// POSTs a merge request and returns the answer's headers and body; the merge must succeed.
pub async fn merge_bytes(
    c: &reqwest::Client,
    s: &Server,
    name: &str,
    req: serde_json::Value,
) -> (reqwest::header::HeaderMap, Vec<u8>) {
    let r = c
        .post(s.url(&format!("/v1/codebooks/{name}/merge")))
        .json(&req)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "merge {req}");
    let headers = r.headers().clone();
    (headers, r.bytes().await.unwrap().to_vec())
}

/// GETs `path`, which must answer 200, and returns the body.
pub async fn get_bytes(c: &reqwest::Client, s: &Server, path: &str) -> Vec<u8> {
    let r = c.get(s.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "GET {path}");
    r.bytes().await.unwrap().to_vec()
}

/// The `/metrics` text.
pub async fn scrape(c: &reqwest::Client, s: &Server) -> String {
    let r = c.get(s.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    r.text().await.unwrap()
}

/// The value of one series (`name{labels}` exactly as rendered), or None.
pub fn series(text: &str, key: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse().ok())
}

/// One series' value, scraped now; panics if it is not there.
pub async fn metric(c: &reqwest::Client, s: &Server, key: &str) -> f64 {
    let text = scrape(c, s).await;
    series(&text, key).unwrap_or_else(|| panic!("no series `{key}` in:\n{text}"))
}

/// Every chunk file in the data directory (for "nothing stored changed" and orphan checks).
pub fn chunk_files(data_dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let root = data_dir.join("chunks");
    for d in std::fs::read_dir(&root).into_iter().flatten().flatten() {
        if d.file_name() == "tmp" {
            continue;
        }
        for f in std::fs::read_dir(d.path()).into_iter().flatten().flatten() {
            out.push(f.path());
        }
    }
    out.sort();
    out
}

/// Chunks written by uploads in progress (staged, not yet published).
pub fn staged_files(data_dir: &Path) -> usize {
    std::fs::read_dir(data_dir.join("chunks").join("tmp")).map_or(0, |d| d.count())
}

/// The spec's worked-example checkpoints (§3.6) and base, one tensor `w`, plus an integer
/// tensor `steps` that is copied, never merged.
pub const W: [[f32; 6]; 3] = [
    [1.0, -1.0, 1.0, 0.5, 2.0, -1.5],
    [0.0, -0.25, 1.5, -0.5, 2.0, -0.5],
    [0.75, 0.5, 0.5, 0.25, 2.0, -2.0],
];
pub const BASE: [f32; 6] = [0.5, -0.5, 1.0, 0.0, 2.0, -1.0];
pub const FP: [[f32; 3]; 5] = [
    [1.0, 0.0, 2.0],
    [0.0, 1.0, 1.0],
    [2.0, 1.0, 0.0],
    [1.0, 1.0, 1.0],
    [3.0, 0.0, 1.0],
];

pub fn example_checkpoint(i: usize) -> Vec<u8> {
    safetensors_file(&[
        f32_tensor("w", &W[i % 3]),
        i64_tensor("steps", &[i as i64, 7]),
    ])
}

pub fn assert_close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "lengths differ: {got:?} vs {want:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= tol,
            "element {i}: got {g}, want {w} (all: {got:?})"
        );
    }
}

/// Sends the head of a multipart entry upload (fingerprint `fp`, then `checkpoint`) and the
/// first `cut` bytes of its body on a raw socket, and returns the socket: an upload in
/// progress for as long as the socket is held.
pub fn partial_upload(
    s: &Server,
    name: &str,
    fp: &str,
    checkpoint: &[u8],
    cut: usize,
) -> std::net::TcpStream {
    use std::io::Write;
    let boundary = "XcodemergeX";
    let mut body = Vec::new();
    body.extend_from_slice(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"fingerprint\"\r\n\r\n{fp}\r\n"
        )
        .as_bytes(),
    );
    body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"checkpoint\"; filename=\"c\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
    body.extend_from_slice(checkpoint);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    let addr = s.base.trim_start_matches("http://");
    let mut sock = std::net::TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /v1/codebooks/{name}/entries HTTP/1.1\r\nHost: {addr}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    sock.write_all(head.as_bytes()).unwrap();
    sock.write_all(&body[..cut.min(body.len())]).unwrap();
    sock.flush().unwrap();
    sock
}

/// Polls `cond` every 20 ms until it holds or `timeout` passes; returns whether it held. For
/// server-side effects nothing can be awaited on (a cleanup after a disconnect).
pub async fn eventually(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if std::time::Instant::now() > deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
