//! The real `codemerge` binary as a test runs it: started on 127.0.0.1:0 with its own data
//! directory, its log kept, killed or stopped on purpose or when dropped; and what it leaves
//! on disk (chunk files, staged uploads).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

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
        Server::start_env(data_dir, extra, &[])
    }

    /// [`Server::start_with`] with environment variables (the AWS settings of an S3 server).
    pub fn start_env(data_dir: &Path, extra: &[&str], env: &[(&str, String)]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_codemerge"))
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .envs(env.iter().map(|(k, v)| (k, v)))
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

/// The multipart body of an entry upload (fingerprint `fp`, then `checkpoint`), with
/// boundary [`BOUNDARY`].
pub fn entry_body(fp: &str, checkpoint: &[u8]) -> Vec<u8> {
    let boundary = BOUNDARY;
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
    body
}

pub const BOUNDARY: &str = "XcodemergeX";

/// Sends the head of a multipart entry upload ([`entry_body`]) and the first `cut` bytes of its
/// body on a raw socket, and returns the socket: an upload in progress for as long as the
/// socket is held.
pub fn partial_upload(
    s: &Server,
    name: &str,
    fp: &str,
    checkpoint: &[u8],
    cut: usize,
) -> std::net::TcpStream {
    use std::io::Write;
    let body = entry_body(fp, checkpoint);
    let addr = s.base.trim_start_matches("http://");
    let mut sock = std::net::TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /v1/codebooks/{name}/entries HTTP/1.1\r\nHost: {addr}\r\nContent-Type: multipart/form-data; boundary={BOUNDARY}\r\nContent-Length: {}\r\n\r\n",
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
    eventually_async(timeout, || std::future::ready(cond())).await
}

/// [`eventually`] with a condition that must itself await (a request, a query).
pub async fn eventually_async<F: std::future::Future<Output = bool>>(
    timeout: Duration,
    mut cond: impl FnMut() -> F,
) -> bool {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if cond().await {
            return true;
        }
        if std::time::Instant::now() > deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Runs `serve` on `dir` with `args` and `env`, which must refuse to start; returns what it
/// printed.
pub fn refused_to_serve(dir: &std::path::Path, args: &[&str], env: &[(&str, String)]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir)
        .args(args)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .output()
        .unwrap();
    assert!(!out.status.success(), "serve must refuse {args:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `codemerge move` of `dir` with `args` and `env`: whether it succeeded, and what it printed.
pub fn run_move(dir: &Path, args: &[&str], env: &[(&str, String)]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["move", "--data-dir"])
        .arg(dir)
        .args(args)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}
