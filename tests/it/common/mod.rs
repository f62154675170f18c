//! Test support: runs the real `codemerge` binary on an ephemeral loopback port with its own
//! data directory (`server`), makes the requests the tests share (`requests`), builds and reads
//! safetensors files (`checkpoints`), and records what a `StreamReader` hands over (`sink`, for
//! the safetensors tests); `source` lists and reads the crate's own files, and `leverage`
//! scores fingerprints in f64, the reference the server's answers are checked against. Tests
//! take the first three with `use crate::common::*`.

mod checkpoints;
pub mod leverage;
mod requests;
mod server;
pub mod sink;
pub mod source;

pub use checkpoints::*;
pub use requests::*;
pub use server::*;
