//! The client subcommands (`ls`, `show`, `create`, `push`, `pull`, `merge`, `pin`, `unpin`,
//! `rm`, `stats`, `export`, `import`):
//! parse the arguments, make the HTTP calls, print. Thin on purpose: every rule lives in the
//! server; this module never imports `codebook`, `store` or `http`.

mod client;
mod commands;
mod dir;
mod progress;

use std::path::PathBuf;

use clap::{Args, Subcommand};

pub use client::{EXIT_CLIENT_ERROR, EXIT_OK, EXIT_SERVER, EXIT_USAGE};

/// Shown under every client subcommand's `--help` (and the top-level one).
pub const EXIT_CODES_HELP: &str = "\
Exit codes (client subcommands):
  0  done
  1  the server refused the request (4xx); its error code and message are printed
  2  usage error: bad arguments, or a local file that cannot be read, parsed or written
  3  the server failed (5xx) or could not be reached, or a transfer was cut off";

#[derive(Debug, Clone, Args)]
pub struct ServerOpts {
    /// The server's base URL: this flag, else CODEMERGE_URL, else the default.
    #[arg(long, env = "CODEMERGE_URL", default_value = "http://127.0.0.1:7070")]
    pub url: String,
    /// Bearer token, for a server with tokens configured (default: none, no Authorization
    /// header). Never printed.
    #[arg(long, env = "CODEMERGE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Print the server's JSON answers (one document on stdout) instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum ClientCommand {
    /// List codebooks, or the entries of one codebook (seq ascending).
    #[command(after_help = EXIT_CODES_HELP)]
    Ls(LsArgs),
    /// Show a codebook (config and stats) or one entry, as JSON.
    #[command(after_help = EXIT_CODES_HELP)]
    Show(ShowArgs),
    /// Create a codebook (or check that it exists with the same config).
    #[command(after_help = EXIT_CODES_HELP)]
    Create(CreateArgs),
    /// Push a safetensors checkpoint as a new entry (with a fingerprint or features), or as
    /// the codebook's base.
    #[command(after_help = EXIT_CODES_HELP)]
    Push(PushArgs),
    /// Download an entry's checkpoint, or the base, to a file.
    #[command(after_help = EXIT_CODES_HELP)]
    Pull(PullArgs),
    /// Select entries and download their merge to a file.
    #[command(after_help = EXIT_CODES_HELP)]
    // Boxed: its many merge parameters make it far larger than the other commands.
    Merge(Box<MergeArgs>),
    /// Pin an entry: eviction never takes it (an explicit `rm` still does).
    #[command(after_help = EXIT_CODES_HELP)]
    Pin(PinArgs),
    /// Unpin an entry: eviction may take it again.
    #[command(after_help = EXIT_CODES_HELP)]
    Unpin(PinArgs),
    /// Remove an entry, or a whole codebook (with --yes).
    #[command(after_help = EXIT_CODES_HELP)]
    Rm(RmArgs),
    /// Storage figures per codebook and the server's upload, deduplication and merge counters.
    #[command(after_help = EXIT_CODES_HELP)]
    Stats(StatsArgs),
    /// Download a whole codebook (config, base, entries with their fingerprints and
    /// checkpoints) as one archive file.
    #[command(after_help = EXIT_CODES_HELP)]
    Export(ExportArgs),
    /// Create a codebook from an archive file made by `export` (on this server or another).
    #[command(after_help = EXIT_CODES_HELP)]
    Import(ImportArgs),
}

#[derive(Debug, Args)]
pub struct LsArgs {
    /// A codebook: list its entries instead of the codebooks.
    pub codebook: Option<String>,
    /// Entries with a seq above this only (default: 0, from the first).
    #[arg(long, requires = "codebook")]
    pub after: Option<u64>,
    /// At most this many entries (default: all).
    #[arg(long, requires = "codebook")]
    pub limit: Option<u64>,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct ShowArgs {
    pub codebook: String,
    /// An entry's seq: show the entry instead of the codebook.
    pub seq: Option<u64>,
    /// With a seq: include the entry's stored fingerprint.
    #[arg(long, requires = "seq")]
    pub fingerprint: bool,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct CreateArgs {
    pub codebook: String,
    /// The config as JSON, or @FILE to read it from a file (the fields of
    /// `CodebookConfigRequest` in api/openapi.yaml; default: `{}`, every field the server's
    /// default).
    #[arg(long)]
    pub config: Option<String>,
    /// Sets `preset` (e.g. paper, released) over --config (default: --config's, else none).
    #[arg(long)]
    pub preset: Option<String>,
    /// Sets `fingerprint_dim` over --config (default: --config's, else the server's, 1024).
    #[arg(long)]
    pub fingerprint_dim: Option<u64>,
    /// Sets `feature_dim` over --config, so that entries may be pushed with --features
    /// (default: --config's, else none).
    #[arg(long)]
    pub feature_dim: Option<u64>,
    #[command(flatten)]
    pub server: ServerOpts,
}

/// A push needs exactly one of a fingerprint, features or `--base`.
#[derive(Debug, Args)]
#[group(id = "kind", required = true, multiple = false, args = ["fingerprint", "features", "base"])]
pub struct PushArgs {
    pub codebook: String,
    /// The checkpoint to upload (streamed): a .safetensors file, or a directory as
    /// `save_pretrained` writes it (shards, their index, config and tokenizer files), stored as
    /// one entry.
    pub file: PathBuf,
    /// The fingerprint: a JSON file (an array, or `{"fingerprint": [...]}` as `show
    /// --fingerprint` prints it), or a comma-separated list of numbers (required, unless
    /// --features or --base is given).
    #[arg(long)]
    pub fingerprint: Option<String>,
    /// Features to be projected by the server (codebooks with `feature_dim`): a JSON file or a
    /// comma-separated list of numbers (required instead of --fingerprint for such codebooks).
    #[arg(long, conflicts_with = "base")]
    pub features: Option<String>,
    /// Metadata: a JSON object, or @FILE (default: `{}`).
    #[arg(long, conflicts_with = "base")]
    pub metadata: Option<String>,
    /// A seq, or `base`: tensors missing from FILE are inherited from it (default: none, FILE
    /// is the whole checkpoint).
    #[arg(long, conflicts_with = "base")]
    pub parent: Option<String>,
    /// Idempotency key: pushing again with the same key and content returns the first entry
    /// (default: none, every push is a new entry).
    #[arg(long, conflicts_with = "base")]
    pub key: Option<String>,
    /// Store FILE as the codebook's base checkpoint instead of as an entry.
    #[arg(long)]
    pub base: bool,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct PullArgs {
    pub codebook: String,
    /// An entry's seq, or `base`.
    pub what: String,
    /// Where to write it: a file, or a directory (an existing one, or a path ending in `/`)
    /// to get the files it was pushed as (default: `entry-<seq>.safetensors` or
    /// `base.safetensors`; `entry-<seq>/` or `base/` for a checkpoint pushed as several files).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct MergeArgs {
    pub codebook: String,
    /// Where to write the merged checkpoint: a file, or a directory (an existing one, a path
    /// ending in `/`, or with --shard-size) of shards, their index and the first selected
    /// entry's side files.
    #[arg(short, long, default_value = "merged.safetensors")]
    pub output: PathBuf,
    /// Largest shard of a merge written as a directory, in tensor bytes: 5GB, 500MB, 2GiB
    /// (default: 5GB when the output is a directory).
    #[arg(long)]
    pub shard_size: Option<String>,
    /// Selection strategy: leverage, recent, random, kmeans++, explicit (default: leverage).
    #[arg(long)]
    pub strategy: Option<String>,
    /// How many entries to merge (default: the codebook's `top_k`).
    #[arg(short, long)]
    pub k: Option<u64>,
    /// Seed of the random and kmeans++ strategies and of DARE's masks (default: 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seqs for `explicit`, comma-separated, in the order to use (default: none).
    #[arg(long, value_delimiter = ',')]
    pub seqs: Option<Vec<u64>>,
    /// `leverage`, `uniform`, or comma-separated numbers, one per selected entry (default: the
    /// codebook's `weights`).
    #[arg(long)]
    pub weights: Option<String>,
    /// Ridge lambda of the leverage scores (default: the codebook's).
    #[arg(long)]
    pub lambda: Option<f64>,
    /// Leverage normalisation, `rows` or `top_k` (default: the codebook's).
    #[arg(long)]
    pub normalization: Option<String>,
    /// Centre the fingerprints before scoring (default: the codebook's).
    #[arg(long)]
    pub center: Option<bool>,
    /// Merge method: sign_consistent, ties, linear, task_arithmetic, dare_linear, dare_ties,
    /// breadcrumbs, breadcrumbs_ties, della, della_linear, slerp, nuslerp, multislerp, karcher,
    /// model_stock, sce (default: the codebook's).
    #[arg(long)]
    pub method: Option<String>,
    /// sign_consistent and ties: divide by the sum of the kept weights (default: the
    /// codebook's for its own method, else true for ties and false otherwise).
    #[arg(long)]
    pub renormalize: Option<bool>,
    /// task_arithmetic, dare_linear, dare_ties: mergekit's `normalize`, divide by the sum of
    /// the weights (of the agreeing ones for dare_ties); without it explicit --weights are used
    /// as given (default: false).
    #[arg(long)]
    pub normalize: Option<bool>,
    /// The density of ties (share kept by magnitude) and of DARE (probability of keeping an
    /// element), in (0, 1] (default: the codebook's).
    #[arg(long)]
    pub density: Option<f64>,
    /// dare_linear, dare_ties, della, della_linear: rescale the kept deltas to the L1 norm of
    /// the whole delta (default: true).
    #[arg(long)]
    pub rescale: Option<bool>,
    /// breadcrumbs, breadcrumbs_ties: the share of largest |delta| dropped, in [0, 1]
    /// (default: 0.01, mergekit's).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// della, della_linear: keep chances run from density - epsilon to density + epsilon by
    /// magnitude rank (default: 0.15, mergekit's).
    #[arg(long)]
    pub epsilon: Option<f64>,
    /// Scale of the merged delta, mergekit's `lambda` (default: the codebook's).
    #[arg(long)]
    pub scale: Option<f64>,
    /// Only these tensors (names or globs), comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    pub tensors: Option<Vec<String>>,
    /// slerp: the interpolation factor in [0, 1] from the base (0) to the entry (1); required.
    #[arg(long)]
    pub t: Option<f64>,
    /// nuslerp, multislerp: interpolate the deltas against the codebook's base (default: false).
    #[arg(long)]
    pub use_base: Option<bool>,
    /// karcher: most iterations (default: 10).
    #[arg(long)]
    pub max_iter: Option<u32>,
    /// karcher: stop when the step is below this (default: 1e-5).
    #[arg(long)]
    pub tol: Option<f64>,
    /// model_stock: one factor per row of the last dimension (default: false).
    #[arg(long)]
    pub filter_wise: Option<bool>,
    /// nuslerp: one interpolation over the whole tensor, or per row of the last dimension with
    /// false (default: true).
    #[arg(long)]
    pub nuslerp_flatten: Option<bool>,
    /// nuslerp with --nuslerp-flatten false: interpolate per column, along dim 0, instead of
    /// per row (default: false).
    #[arg(long)]
    pub nuslerp_row_wise: Option<bool>,
    /// sce: the share of elements of largest variance across the inputs kept, in (0, 1]
    /// (default: 1).
    #[arg(long)]
    pub select_topk: Option<f64>,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct PinArgs {
    pub codebook: String,
    /// The entry's seq.
    pub seq: u64,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct RmArgs {
    pub codebook: String,
    /// The entry to remove; without it the whole codebook goes (needs --yes).
    pub seq: Option<u64>,
    /// Confirm removing a whole codebook and everything only it references.
    #[arg(long)]
    pub yes: bool,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct StatsArgs {
    /// Only this codebook.
    pub codebook: Option<String>,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    pub codebook: String,
    /// Where to write the archive (default: `<codebook>.tar`).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// An archive written by `codemerge export` (or `GET .../archive`).
    pub file: PathBuf,
    /// The name of the codebook to create (default: the archive file's name without `.tar`).
    #[arg(long)]
    pub name: Option<String>,
    #[command(flatten)]
    pub server: ServerOpts,
}

/// Runs one client subcommand and returns the process exit code; errors are printed here.
pub async fn run(cmd: ClientCommand) -> i32 {
    match commands::run(cmd).await {
        Ok(()) => EXIT_OK,
        Err(e) => {
            eprintln!("codemerge: {e}");
            e.exit_code()
        }
    }
}
