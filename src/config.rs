//! Command line and environment. Every option has an env var `CODEMERGE_*` and a stated default.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "codemerge",
    version,
    about = "Checkpoint codebooks with leverage-guided, sign-consistent merging",
    after_help = crate::cli::EXIT_CODES_HELP
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP server.
    Serve(ServeArgs),
    /// Move a data directory's chunk files into an S3 bucket and/or its index into PostgreSQL,
    /// each read back and compared; then serve with --chunks / --metadata. Run with the server
    /// stopped.
    Move(MoveArgs),
    /// The client subcommands: they talk to a server at --url (CODEMERGE_URL).
    #[command(flatten)]
    Client(crate::cli::ClientCommand),
}

#[derive(Debug, Clone, clap::Args)]
#[group(id = "to", required = true, multiple = true, args = ["chunks", "metadata"])]
pub struct MoveArgs {
    /// The data directory to move from.
    #[arg(long, env = "CODEMERGE_DATA_DIR", default_value = "./codemerge-data")]
    pub data_dir: PathBuf,
    /// Move the chunks to `s3://BUCKET/PREFIX` (an empty prefix); S3 settings as for `serve`.
    #[arg(long, env = "CODEMERGE_CHUNKS", value_parser = crate::store::Bucket::parse)]
    pub chunks: Option<crate::store::Bucket>,
    /// Move the index to `postgres://USER@HOST:PORT/DB` (a database with no codebooks), after
    /// the chunks when both are given.
    #[arg(long, env = "CODEMERGE_METADATA")]
    pub metadata: Option<String>,
}

#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on. A non-loopback address needs --tokens (or --insecure).
    #[arg(long, env = "CODEMERGE_LISTEN", default_value = "127.0.0.1:7070")]
    pub listen: SocketAddr,
    /// Where the index (sled) and the chunk files live; with --chunks, the index and the
    /// local caches.
    #[arg(long, env = "CODEMERGE_DATA_DIR", default_value = "./codemerge-data")]
    pub data_dir: PathBuf,
    /// Keep the metadata (codebooks, entries, fingerprints, reference counts) in PostgreSQL,
    /// `postgres://USER[:PASSWORD]@HOST:PORT/DB` (PGPASSWORD is read too), instead of the
    /// index in the data directory. Its tables are created and migrated at start.
    #[arg(long, env = "CODEMERGE_METADATA")]
    pub metadata: Option<String>,
    /// Keep the chunks in an S3 bucket, `s3://BUCKET/PREFIX`, instead of the data directory.
    /// The server and credentials come from the standard AWS environment (AWS_ENDPOINT_URL,
    /// AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION; AWS_ALLOW_HTTP=true for http).
    #[arg(long, env = "CODEMERGE_CHUNKS", value_parser = crate::store::Bucket::parse)]
    pub chunks: Option<crate::store::Bucket>,
    /// Bytes of chunks kept in local files in front of --chunks (recently written and read).
    #[arg(long, env = "CODEMERGE_CHUNK_CACHE_BYTES", default_value_t = 4 << 30)]
    pub chunk_cache_bytes: u64,
    /// With --metadata: seconds a chunk is kept after its last reference went (and an upload's
    /// lease on its chunks lasts), so that merges and downloads other replicas started keep
    /// reading. 0 deletes at once (one server only).
    #[arg(long, env = "CODEMERGE_CHUNK_GRACE_S", default_value_t = 3600)]
    pub chunk_grace_s: u64,
    /// JSON list of bearer tokens: [{"token": "...", "role": "admin|writer|reader", "codebooks": ["glob", ...]}].
    #[arg(long, env = "CODEMERGE_TOKENS_FILE")]
    pub tokens: Option<PathBuf>,
    /// Allow a non-loopback --listen without tokens.
    #[arg(long, env = "CODEMERGE_INSECURE", default_value_t = false)]
    pub insecure: bool,
    /// Largest upload body (entries, base), in bytes.
    #[arg(long, env = "CODEMERGE_MAX_UPLOAD_BYTES", default_value_t = 16 << 30)]
    pub max_upload_bytes: u64,
    /// Largest JSON body or small multipart part (fingerprint, features, metadata), in bytes.
    #[arg(long, env = "CODEMERGE_MAX_JSON_BYTES", default_value_t = 64 << 20)]
    pub max_json_bytes: usize,
    /// Uploads (entries, base) received at once; one more is answered 429 `too_many_uploads`.
    #[arg(long, env = "CODEMERGE_MAX_CONCURRENT_UPLOADS", default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..4096))]
    pub max_concurrent_uploads: u64,
    /// Largest safetensors JSON header, in bytes (the reference crate's limit by default).
    #[arg(
        long,
        env = "CODEMERGE_MAX_HEADER_BYTES",
        default_value_t = 100_000_000
    )]
    pub max_header_bytes: u64,
    /// Most tensors in one checkpoint.
    #[arg(long, env = "CODEMERGE_MAX_TENSORS", default_value_t = 100_000)]
    pub max_tensors: usize,
    /// Largest `gaussian` projection matrix a codebook may hold in memory, in bytes.
    #[arg(long, env = "CODEMERGE_MAX_PROJECTION_BYTES", default_value_t = 1 << 30)]
    pub max_projection_bytes: usize,
    /// Bytes of recent merge outputs kept on disk to answer repeated merges at once (0: off).
    #[arg(long, env = "CODEMERGE_MERGE_CACHE_BYTES", default_value_t = 1 << 30)]
    pub merge_cache_bytes: u64,
    /// Bytes of leverage state (fingerprints, engines) kept in memory over all codebooks; the
    /// least recently used codebooks' state is dropped beyond it and reloaded on next use (0: no bound).
    #[arg(long, env = "CODEMERGE_MEMORY_BUDGET_BYTES", default_value_t = 8 << 30)]
    pub memory_budget_bytes: u64,
    /// Seconds an upload may send nothing, or a download take nothing, before it is ended.
    #[arg(long, env = "CODEMERGE_STALL_TIMEOUT_S", default_value_t = 60)]
    pub stall_timeout_s: u64,
    /// Free disk an upload must leave, in bytes; below it uploads answer 507. Headroom for the
    /// index, which must never meet a full disk.
    #[arg(long, env = "CODEMERGE_MIN_FREE_BYTES", default_value_t = 128 << 20)]
    pub min_free_bytes: u64,
    /// Seconds during which a chunk whose hash was checked on a read is not checked again on
    /// the next reads (merges of the same top-K at every step); later reads compare the CRC32C
    /// noted at its BLAKE3 check (for a chunk an upload wrote into a file, its first read
    /// compares the CRC32C the upload took of the bytes it hashed). 0 hashes every read with
    /// BLAKE3.
    #[arg(long, env = "CODEMERGE_VERIFY_WINDOW_SECONDS", default_value_t = 60)]
    pub verify_window_seconds: u64,
    /// Memory a `ties` merge may use for the magnitudes near its trim cuts, in bytes; past
    /// it, the merge makes more passes over its inputs instead (same output).
    #[arg(long, env = "CODEMERGE_TRIM_MEMORY_BYTES", default_value_t = 64 << 20)]
    pub trim_memory_bytes: u64,
    /// How uploaded chunks are stored: `none` (as they arrive) or `zstd` (each float tensor's
    /// chunks as a delta of the codebook's newest entry, or of its base, in byte planes through
    /// zstd, when that is smaller: about a third of the bytes for an adaptation trajectory, at
    /// the price of decoding on every read). Reads decode either; see README, "Compression".
    #[arg(long, env = "CODEMERGE_COMPRESS", default_value = "none", value_parser = ["zstd", "none"])]
    pub compress: String,
    /// Seconds a shutdown waits for open requests (streams included) before it ends them.
    #[arg(long, env = "CODEMERGE_SHUTDOWN_TIMEOUT_S", default_value_t = 10)]
    pub shutdown_timeout_s: u64,
}
