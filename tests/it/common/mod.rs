//! Test support: runs the real `codemerge` binary on an ephemeral loopback port with its own
//! data directory (`server`), makes the requests the tests share (`requests`), builds and reads
//! safetensors files (`checkpoints`), and records what a `StreamReader` hands over (`sink`, for
//! the safetensors tests); `s3` and `pg` run a real S3 server and a real PostgreSQL, and
//! `engine` starts a server on the embedded engines or on those; `source` lists and reads the
//! crate's own files, and `leverage` scores fingerprints in f64, the reference the server's
//! answers are checked against. Tests take the first three with `use crate::common::*`.

mod checkpoints;
mod engine;
pub mod frame_hook;
pub mod leverage;
pub mod life;
pub mod pg;
mod requests;
pub mod s3;
mod server;
pub mod sink;
pub mod source;

pub use checkpoints::*;
pub use engine::{Engine, Replica};
pub use requests::*;
pub use server::*;
