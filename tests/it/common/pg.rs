//! A real PostgreSQL server for the tests: Debian's binaries (`CODEMERGE_TEST_PG_BIN`, else
//! `/usr/lib/postgresql/*/bin`), a fresh cluster per test in a temporary directory on a
//! loopback port of its own, run as the `postgres` user when the tests run as root (initdb
//! refuses root). `fsync=off`: what the tests crash is codemerge, never this server, and a
//! stop is a clean shutdown. A test that needs it and cannot find it fails and says so.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct PgServer {
    child: Option<Child>,
    pub port: u16,
    dir: tempfile::TempDir,
}

fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("CODEMERGE_TEST_PG_BIN") {
        return PathBuf::from(d);
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path().join("bin"))
        .filter(|p| p.join("initdb").exists())
        .collect();
    found.sort();
    found.pop().unwrap_or_else(|| {
        panic!("PostgreSQL's server binaries are not installed: run scripts/test.sh (it installs Debian's postgresql package), or set CODEMERGE_TEST_PG_BIN")
    })
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// `program` with `args`, as the `postgres` user when this runs as root.
fn command(program: &Path) -> Command {
    if is_root() {
        let mut c = Command::new("runuser");
        c.args(["-u", "postgres", "--"]).arg(program);
        c
    } else {
        Command::new(program)
    }
}

fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

impl PgServer {
    /// A new cluster whose superuser is `codemerge` (trust authentication on loopback).
    pub fn start() -> PgServer {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        std::fs::create_dir(&data).unwrap();
        if is_root() {
            let ok = Command::new("chmod")
                .arg("755")
                .arg(dir.path())
                .status()
                .unwrap()
                .success()
                && Command::new("chown")
                    .arg("postgres:")
                    .arg(&data)
                    .status()
                    .unwrap()
                    .success();
            assert!(
                ok,
                "could not give the cluster directory to the postgres user"
            );
        }
        let out = command(&bin_dir().join("initdb"))
            .args([
                "--auth=trust",
                "--username=codemerge",
                "--encoding=UTF8",
                "--no-sync",
                "-D",
            ])
            .arg(&data)
            .output()
            .expect("initdb runs");
        assert!(
            out.status.success(),
            "initdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut s = PgServer {
            child: None,
            port: free_port(),
            dir,
        };
        s.resume();
        s
    }

    /// Starts the server (again) on the same port and cluster, and waits until it answers.
    pub fn resume(&mut self) {
        assert!(self.child.is_none(), "already running");
        let data = self.dir.path().join("data");
        let child = command(&bin_dir().join("postgres"))
            .arg("-D")
            .arg(&data)
            .args(["-p", &self.port.to_string()])
            .args(["-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"])
            .arg("-c")
            .arg(format!("unix_socket_directories={}", data.display()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("postgres starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let ready = Command::new(bin_dir().join("pg_isready"))
                .args([
                    "-h",
                    "127.0.0.1",
                    "-p",
                    &self.port.to_string(),
                    "-U",
                    "codemerge",
                ])
                .stdout(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if ready {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "postgres did not start on {}",
                self.port
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Stops the server (a fast shutdown: open connections are ended) and waits for it.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // The postmaster's pid is the first line of its pid file (the child may be
            // runuser); SIGINT is PostgreSQL's fast shutdown.
            let pid_file = self.dir.path().join("data/postmaster.pid");
            let pid = std::fs::read_to_string(pid_file)
                .ok()
                .and_then(|t| t.lines().next()?.trim().parse::<i32>().ok())
                .unwrap_or(c.id() as i32);
            // SAFETY: a signal to a process this test started.
            unsafe { libc::kill(pid, libc::SIGINT) };
            let _ = c.wait();
        }
    }

    /// The URL of the cluster's `postgres` database.
    pub fn url(&self) -> String {
        format!("postgres://codemerge@127.0.0.1:{}/postgres", self.port)
    }
}

impl Drop for PgServer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The rows of a query on `pg`, on a connection of the test's own.
pub async fn sql(pg: &PgServer, query: &str) -> Vec<tokio_postgres::Row> {
    let (client, conn) = tokio_postgres::connect(&pg.url(), tokio_postgres::NoTls)
        .await
        .unwrap();
    tokio::spawn(conn);
    client.query(query, &[]).await.unwrap()
}

/// Runs `statements` (several, separated by `;`) on `pg`, on a connection of the test's own.
pub async fn sql_batch(pg: &PgServer, statements: &str) {
    let (client, conn) = tokio_postgres::connect(&pg.url(), tokio_postgres::NoTls)
        .await
        .unwrap();
    tokio::spawn(conn);
    client.batch_execute(statements).await.unwrap()
}
