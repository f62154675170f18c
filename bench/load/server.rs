//! The server under load: the given `codemerge` binary serving on 127.0.0.1:0 from a temporary
//! data directory (or a given one, kept), with its per-request log off so that only its
//! warnings reach the terminal; killed when dropped.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Warnings only, and the one info line that says where the server listens (target
/// `codemerge`; the request log is `codemerge::http`).
const LOG_FILTER: &str = "warn,codemerge=info,codemerge::http=warn";

/// Where the server keeps its data: removed at the end, or the caller's.
enum DataDir {
    Temporary(tempfile::TempDir),
    Kept(PathBuf),
}

pub struct Server {
    child: Child,
    data_dir: DataDir,
    /// `http://127.0.0.1:PORT`
    pub base: String,
}

impl Server {
    /// Serves from `data_dir` (kept afterwards), or from a temporary directory.
    pub fn start(bin: &str, data_dir: Option<PathBuf>) -> Server {
        let data_dir = match data_dir {
            Some(dir) => DataDir::Kept(dir),
            None => DataDir::Temporary(tempfile::tempdir().unwrap()),
        };
        let mut child = Command::new(bin)
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir.path())
            .args(["--max-concurrent-uploads", "128"])
            .env("CODEMERGE_LOG", LOG_FILTER)
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("the server starts");
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let (Some(t), Some(rest)) = (&tx, line.split("listen=").nth(1)) {
                    let _ = t.send(rest.split_whitespace().next().unwrap_or("").to_string());
                    tx = None;
                } else if tx.is_none() {
                    eprintln!("server: {line}");
                }
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server reports its address");
        Server {
            child,
            data_dir,
            base: format!("http://{addr}"),
        }
    }

    /// The URL of codebook `name`.
    pub fn codebook(&self, name: &str) -> String {
        format!("{}/v1/codebooks/{name}", self.base)
    }

    pub fn data_dir(&self) -> &Path {
        self.data_dir.path()
    }
}

impl DataDir {
    fn path(&self) -> &Path {
        match self {
            DataDir::Temporary(t) => t.path(),
            DataDir::Kept(p) => p,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
