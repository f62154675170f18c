//! The engine set a test's server runs on: chunks in files (the embedded default) or in a
//! bucket of a real S3 server. Suites that take an [`Engine`] run once per engine set, so one
//! suite holds every engine to the same promises. [`Engine::replicas`] starts several servers
//! on one engine set, each with a data directory of its own, as a fleet runs them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::pg::PgServer;
use super::s3::{S3Server, BUCKET};
use super::{chunk_files, staged_files, Server};

pub enum Engine {
    Files,
    S3(S3Server),
    /// The fleet's engine set: metadata in PostgreSQL, chunks on S3.
    PgS3(PgServer, S3Server),
}

/// The prefix of the bucket a test's server keeps its chunks under.
const PREFIX: &str = "fleet";

impl Engine {
    /// A new S3 server with an empty bucket.
    pub fn s3() -> Engine {
        Engine::S3(S3Server::start())
    }

    /// A new PostgreSQL cluster and a new S3 server.
    pub fn pg_s3() -> Engine {
        Engine::PgS3(PgServer::start(), S3Server::start())
    }

    pub fn start(&self, data_dir: &Path) -> Server {
        self.start_with(data_dir, &[])
    }

    pub fn start_with(&self, data_dir: &Path, extra: &[&str]) -> Server {
        match self {
            Engine::Files => Server::start_with(data_dir, extra),
            Engine::S3(s3) => {
                let url = format!("s3://{BUCKET}/{PREFIX}");
                let args: Vec<&str> = ["--chunks", url.as_str()]
                    .into_iter()
                    .chain(extra.iter().copied())
                    .collect();
                Server::start_env(data_dir, &args, &s3.env())
            }
            Engine::PgS3(pg, s3) => {
                let (chunks, metadata) = (format!("s3://{BUCKET}/{PREFIX}"), pg.url());
                // No grace: freed chunks go at once, as on the other engine sets (the replica
                // tests set one).
                let grace: &[&str] = match extra.contains(&"--chunk-grace-s") {
                    true => &[],
                    false => &["--chunk-grace-s", "0"],
                };
                let args: Vec<&str> = ["--chunks", &chunks, "--metadata", &metadata]
                    .into_iter()
                    .chain(grace.iter().copied())
                    .chain(extra.iter().copied())
                    .collect();
                Server::start_env(data_dir, &args, &s3.env())
            }
        }
    }

    /// Every stored chunk, as files named by their hash: the data directory's chunk files, or
    /// the bucket's objects (s3s-fs keeps each as a file).
    pub fn chunk_files(&self, data_dir: &Path) -> Vec<PathBuf> {
        match self {
            Engine::Files => chunk_files(data_dir),
            Engine::S3(s3) | Engine::PgS3(_, s3) => s3.objects(&format!("{PREFIX}/chunks")),
        }
    }

    /// The bucket's chunks by name (their hash), with the file s3s-fs keeps each in.
    pub fn bucket(&self) -> BTreeMap<String, PathBuf> {
        let files = match self {
            Engine::Files => panic!("chunks in files have no bucket"),
            Engine::S3(s3) | Engine::PgS3(_, s3) => s3.objects(&format!("{PREFIX}/chunks")),
        };
        files
            .into_iter()
            .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), p))
            .collect()
    }

    /// A server with a new, empty data directory of its own.
    pub fn replica(&self, extra: &[&str]) -> Replica {
        self.replica_on(tempfile::tempdir().unwrap(), extra)
    }

    /// A server on data directory `dir` (a killed replica's, to restart it).
    pub fn replica_on(&self, dir: tempfile::TempDir, extra: &[&str]) -> Replica {
        Replica {
            server: self.start_with(dir.path(), extra),
            dir,
        }
    }

    /// `n` servers on these engines, each with `extra` and a data directory of its own.
    pub fn replicas(&self, n: usize, extra: &[&str]) -> Vec<Replica> {
        (0..n).map(|_| self.replica(extra)).collect()
    }

    /// Chunks written but not yet published. An object store has no staging (a PUT is
    /// published when it returns): its leftovers are objects, which `chunk_files` counts.
    pub fn staged_files(&self, data_dir: &Path) -> usize {
        match self {
            Engine::Files => staged_files(data_dir),
            Engine::S3(_) | Engine::PgS3(..) => 0,
        }
    }
}

/// One of several servers on the same engines, and its data directory (with PostgreSQL and
/// S3, only its local caches), removed after the server is killed.
pub struct Replica {
    pub server: Server,
    dir: tempfile::TempDir,
}

impl Replica {
    /// SIGKILL: no shutdown code runs. Returns its data directory, to restart it on.
    pub fn kill9(self) -> tempfile::TempDir {
        self.server.kill9();
        self.dir
    }
}

impl std::ops::Deref for Replica {
    type Target = Server;

    fn deref(&self) -> &Server {
        &self.server
    }
}
