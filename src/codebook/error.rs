//! The domain's errors. `http::error` is the one place they become status codes.

use crate::math::MathError;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{0}")]
    InvalidName(String),
    #[error("{0}")]
    InvalidConfig(String),
    #[error("{0}")]
    ConfigConflict(String),
    #[error("codebook `{0}` does not exist")]
    CodebookNotFound(String),
    #[error("codebook `{codebook}` has no entry {seq}")]
    EntryNotFound { codebook: String, seq: u64 },
    #[error("codebook `{0}` has no base checkpoint; store one with PUT /v1/codebooks/{0}/base")]
    BaseNotFound(String),
    /// A stored checkpoint has no file of that name (`GET .../files/{file}`).
    #[error("{0}")]
    FileNotFound(String),
    /// A codebook the archive format cannot hold yet (checkpoints stored as several files).
    #[error("{0}")]
    NotArchivable(String),
    #[error("{0}")]
    InvalidSafetensors(String),
    #[error("{0}")]
    SchemaMismatch(String),
    #[error("{0}")]
    InvalidFingerprint(String),
    #[error("{0}")]
    NonFinite(String),
    #[error("{0}")]
    InvalidUpload(String),
    /// A codebook archive that is cut short, corrupted or not laid out as the server writes
    /// them.
    #[error("{0}")]
    InvalidArchive(String),
    /// An import into a name that is taken.
    #[error("{0}")]
    CodebookExists(String),
    #[error("{0}")]
    InvalidParameter(String),
    #[error("{0}")]
    UnsupportedStrategy(String),
    #[error("{0}")]
    UnsupportedMethod(String),
    #[error("the `{method}` method needs a base checkpoint, and codebook `{codebook}` has none; store one with PUT /v1/codebooks/{codebook}/base")]
    BaseRequired {
        method: &'static str,
        codebook: String,
    },
    #[error("codebook `{0}` has no entries to select or merge; upload one first")]
    Empty(String),
    #[error("{0}")]
    IdempotencyConflict(String),
    /// An upload into a full codebook none of whose entries may be evicted (all pinned).
    #[error("{0}")]
    CapacityPinned(String),
    #[error("{0}")]
    TooLarge(String),
    /// The disk is full (or below its headroom): nothing was stored.
    #[error("{0}")]
    StorageFull(String),
    /// A stored chunk is missing or does not match its hash.
    #[error("{0}")]
    DataCorrupted(String),
    /// The chunk store cannot be reached now (an object store's server down): nothing was
    /// stored, and the same request may succeed later.
    #[error("{0}")]
    ChunksUnavailable(String),
    /// The metadata's database cannot be reached now: nothing was stored, and the same
    /// request may succeed later.
    #[error("{0}")]
    MetadataUnavailable(String),
    /// The metadata's engine went away while committing: the change may or may not have been
    /// stored (the writer reads the codebook again before its next change).
    #[error("{0}")]
    CommitUncertain(String),
    /// Another server committed to the codebook since this one read it: nothing was stored;
    /// the writer catches up and computes its change again (`Service::retry_stale`). Only
    /// after many such rounds does it reach a client, as 503.
    #[error("{0}")]
    Stale(String),
    /// Any other storage failure.
    #[error(transparent)]
    Store(StoreError),
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<StoreError> for Error {
    fn from(e: StoreError) -> Error {
        match e {
            StoreError::Full(_) => Error::StorageFull(e.to_string()),
            StoreError::Unavailable(_) => Error::ChunksUnavailable(e.to_string()),
            StoreError::MissingChunk(_) | StoreError::CorruptChunk(_) => {
                Error::DataCorrupted(e.to_string())
            }
            other => Error::Store(other),
        }
    }
}

/// The maths refuses a parameter a client chose (422), or reports a bug of its caller (500:
/// a length that disagrees, a non-finite value the domain should have refused before, a
/// streaming helper used out of order). Call sites that pass client values the maths checks
/// itself (explicit weights) map its errors to 422 explicitly.
impl From<MathError> for Error {
    fn from(e: MathError) -> Error {
        match e {
            MathError::InvalidParameter { .. }
            | MathError::MatrixTooLarge { .. }
            | MathError::NotPositiveDefinite { .. }
            | MathError::MissingBase => Error::InvalidParameter(e.to_string()),
            MathError::LengthMismatch { .. }
            | MathError::NonFinite { .. }
            | MathError::Protocol(_) => Error::Internal(e.to_string()),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
