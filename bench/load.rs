//! Serving load (issue 5 item 7) and the fleet (issue 12): starts a server binary on a
//! temporary data directory and drives it over HTTP. Run it through `scripts/load_test.sh`,
//! which builds a release server first.
//!
//! Usage: load SERVER_BIN [options]
//!
//! - Default, the serving phases (`serving`): fill a codebook with N entries (d' = 1024
//!   fingerprints, tiny checkpoints), then C concurrent clients for S seconds per phase, each
//!   sending a share of uploads and otherwise `GET .../leverage?k=5` (every score: the
//!   inspection path) in the first phase and `POST .../select {"k": 5}` (the top-K path of the
//!   serving target in docs/PERFORMANCE.md) in the second. Prints throughput and latency
//!   percentiles per phase and request kind. Options: `--entries N` (1000), `--clients C`
//!   (64), `--seconds S` (20), `--upload-share F` (0.05), `--data-dir DIR` (the server's
//!   data directory, kept: a second run on it skips the fill when the codebook already holds N
//!   entries, which is how the 100,000-entry figure is taken without an hour's fill each time).
//! - `--fleet W` (`fleet`): W workers, each step pushing one checkpoint of `--model-mib M` MiB
//!   (8; F32, different in every chunk at every step) and then reading `GET .../merged?k=5`
//!   to its end, `--steps S` (20) steps each; each worker on a codebook of its own, or all on
//!   one with `--shared`; `--query-clients Q` (0) clients loop `GET .../leverage?k=5`
//!   meanwhile. Prints step, upload and merge percentiles, the aggregate ingest, and their
//!   ratios to references measured in the same run: `dd conv=fsync` and `cat` of the same
//!   checkpoints, and one upload and one merge on the idle server.

#[path = "load/fleet.rs"]
mod fleet;
#[path = "load/model.rs"]
mod model;
#[path = "load/refs.rs"]
mod refs;
#[path = "load/server.rs"]
mod server;
#[path = "load/serving.rs"]
mod serving;
#[path = "load/stats.rs"]
mod stats;

use fleet::FleetArgs;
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
    let data_dir = args
        .iter()
        .position(|a| a == "--data-dir")
        .and_then(|i| args.get(i + 1))
        .map(std::path::PathBuf::from);
    let server = Server::start(&bin, data_dir);
    let c = reqwest::Client::builder().no_proxy().build().unwrap();
    let workers: usize = arg(&args, "--fleet", 0);
    if workers > 0 {
        let a = FleetArgs {
            workers,
            model_mib: arg(&args, "--model-mib", 8),
            steps: arg(&args, "--steps", 20),
            shared: args.iter().any(|a| a == "--shared"),
            query_clients: arg(&args, "--query-clients", 0),
        };
        fleet::run(&server, &c, &a).await;
    } else {
        let a = ServingArgs {
            entries: arg(&args, "--entries", 1000),
            clients: arg(&args, "--clients", 64),
            seconds: arg(&args, "--seconds", 20.0),
            upload_share: arg(&args, "--upload-share", 0.05),
        };
        serving::run(&c, &server.codebook("load"), &a).await;
    }
}
