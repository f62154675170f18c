//! codemerge's integration tests, one crate (one build, one link) with a module per area.
//!
//! Most modules drive the real `codemerge` binary over HTTP on a loopback port of its own
//! (`common::Server`), each test with its own temporary data directory, so tests share no state
//! and run in parallel; the rest call the library (`codemerge::...`) directly. `common` holds
//! the helpers: the server, requests, checkpoint files, and a recording `TensorSink`.
//!
//! Run one area with its module path: `cargo nextest run -E 'test(/^crash::/)'` or
//! `cargo test --test it crash::`.

mod common;

mod api_auth;
mod api_bad_input;
mod api_errors;
mod api_interrupt;
mod api_lifecycle;
mod api_limits;
mod archives;
mod chunk_engines;
mod cli;
mod compression;
mod compression_full;
mod compression_race;
mod concurrency;
mod crash;
mod faults;
mod fuzz_replay;
mod geometric_merges;
mod layering;
mod math_fixtures;
mod memory_budget;
mod object_chunks;
mod observability;
mod openapi;
mod pins;
mod postgres;
mod rank_merges;
mod replicas;
mod safetensors_differential;
mod safetensors_fixtures;
mod safetensors_rejections;
mod sce_merges;
mod sharded;
mod snapshots;
mod task_vector_merges;
mod trim_paths;
mod uncertain_commits;
