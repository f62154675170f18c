//! The domain's errors. `http::error` is the one place they become status codes.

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
    #[error("{0}")]
    InvalidParameter(String),
    #[error("{0}")]
    UnsupportedStrategy(String),
    #[error("{0}")]
    UnsupportedMethod(String),
    #[error("the `ties` method needs a base checkpoint, and codebook `{0}` has none; store one with PUT /v1/codebooks/{0}/base")]
    BaseRequired(String),
    #[error("codebook `{0}` has no entries to select or merge; upload one first")]
    Empty(String),
    #[error("{0}")]
    IdempotencyConflict(String),
    #[error("{0}")]
    TooLarge(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<crate::math::MathError> for Error {
    fn from(e: crate::math::MathError) -> Error {
        Error::InvalidParameter(e.to_string())
    }
}

pub type Result<T> = std::result::Result<T, Error>;
