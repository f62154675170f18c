//! Serving load (issue 5 item 7): starts a server binary on a temporary data directory, fills
//! a codebook with N entries (d' = 1024 fingerprints, tiny checkpoints), then runs C concurrent
//! clients for S seconds per phase (`serving`). Each client sends a share of uploads and
//! otherwise one kind of query per phase: `GET .../leverage?k=5` (every score: the inspection
//! path) and `POST .../select {"k": 5}` (the top-K path of the serving target in
//! docs/PERFORMANCE.md: p99 <= 50 ms for 64 clients on a 1,000-entry codebook). Prints
//! throughput and latency percentiles per phase and request kind. Run it through
//! `scripts/load_test.sh`, which builds a release server first.
//!
//! Usage: load SERVER_BIN [--entries N] [--clients C] [--seconds S] [--upload-share F]

#[path = "load/model.rs"]
mod model;
#[path = "load/server.rs"]
mod server;
#[path = "load/serving.rs"]
mod serving;
#[path = "load/stats.rs"]
mod stats;

use server::Server;
use serving::ServingArgs;

/// The value after `name`, or `default` when it is absent or does not parse.
fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let bin = args
        .get(1)
        .cloned()
        .expect("usage: load SERVER_BIN [options]");
    let server = Server::start(&bin);
    let c = reqwest::Client::builder().no_proxy().build().unwrap();
    let a = ServingArgs {
        entries: arg(&args, "--entries", 1000),
        clients: arg(&args, "--clients", 64),
        seconds: arg(&args, "--seconds", 20.0),
        upload_share: arg(&args, "--upload-share", 0.05),
    };
    serving::run(&c, &server.codebook("load"), &a).await;
}
