//! [`Limits`]: the bounds the service keeps (upload sizes, memory, disk headroom, caches), set
//! from the command line (see README.md, "Server options and limits").

#[derive(Clone, Debug)]
pub struct Limits {
    pub max_header_bytes: u64,
    pub max_tensors: usize,
    pub max_metadata_bytes: usize,
    /// Gaussian projection matrices above this are refused (suggesting srht).
    pub max_projection_bytes: usize,
    /// Bytes of recent merge outputs kept on disk to answer repeated merges (0: no cache).
    pub merge_cache_bytes: u64,
    /// Leverage state (fingerprints, engines) kept in memory over all codebooks; the least
    /// recently used are dropped beyond it and reloaded from the index on next use (0: no bound).
    pub memory_budget_bytes: u64,
    /// Writes that would leave less free disk than this are refused with 507. The headroom is
    /// for the index: sled 0.34 poisons itself on ENOSPC (every later write fails until a
    /// restart, and its in-memory tree keeps the failed batch), so it must never meet a full
    /// disk. Concurrent uploads can overshoot the check by about one chunk each.
    pub min_free_bytes: u64,
    /// A chunk checked on a read less than this many seconds ago is not checked again on the
    /// next, and later reads compare the CRC32C noted at its check (0: every read is hashed
    /// with BLAKE3); see [`crate::store::RecentlyVerified`].
    pub verify_window_s: u64,
    /// Memory a `ties` merge may use to hold the magnitudes near its trim cuts (see
    /// `codebook::merge::trim`); past it, more passes over the inputs instead.
    pub trim_memory_bytes: u64,
    /// Uploaded float chunks are stored compressed when that is smaller (`--compress zstd`,
    /// see `ingest::sink`); false (the default) stores every chunk as it arrives.
    pub compress: bool,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_header_bytes: 100_000_000,
            max_tensors: 100_000,
            max_metadata_bytes: 64 * 1024,
            max_projection_bytes: 1 << 30,
            merge_cache_bytes: 1 << 30,
            memory_budget_bytes: 8 << 30,
            min_free_bytes: 128 << 20,
            verify_window_s: 60,
            trim_memory_bytes: 64 << 20,
            compress: false,
        }
    }
}
