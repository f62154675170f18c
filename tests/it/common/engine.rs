//! The engine set a test's server runs on: chunks in files (the embedded default) or in a
//! bucket of a real S3 server. Suites that take an [`Engine`] run once per engine set, so one
//! suite holds every engine to the same promises.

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
                let args: Vec<&str> = ["--chunks", &chunks, "--metadata", &metadata]
                    .into_iter()
                    .chain(["--chunk-grace-s", "0"])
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

    /// Chunks written but not yet published. An object store has no staging (a PUT is
    /// published when it returns): its leftovers are objects, which `chunk_files` counts.
    pub fn staged_files(&self, data_dir: &Path) -> usize {
        match self {
            Engine::Files => staged_files(data_dir),
            Engine::S3(_) | Engine::PgS3(..) => 0,
        }
    }
}
