//! The one place where errors become status codes, and the one error body:
//! `{"error": {"code": "snake_case", "message": "..."}}`. The status of every domain error is
//! assigned in one exhaustive `match` ([`From<Error>`]); axum's own rejections (path, query,
//! body) arrive here through the extractors of `extract.rs`. Internal details never reach a
//! client: an [`ApiError`] leaves them on the response as an [`ErrorDetail`] extension, and the
//! request middleware (`metrics::record`) logs them once, with the request's id.

use axum::http::StatusCode as S;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::codebook::Error;

#[derive(Debug)]
pub struct ApiError {
    pub status: S,
    pub code: &'static str,
    /// What the client reads: a sentence it can act on.
    pub message: String,
    /// Sent as `Retry-After` (seconds): the answer to a limit that frees itself (429) or a
    /// store that is down (503).
    pub retry_after_s: Option<u64>,
    /// What went wrong inside, for the server log only.
    pub detail: Option<String>,
}

/// The code and inside detail of an error answer, left on the response for the log.
#[derive(Clone, Debug)]
pub struct ErrorDetail {
    pub code: &'static str,
    pub detail: Option<String>,
}

impl ApiError {
    pub fn new(status: S, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after_s: None,
            detail: None,
        }
    }

    pub fn bad_request(message: impl Into<String>) -> ApiError {
        ApiError::new(S::BAD_REQUEST, "invalid_request", message)
    }

    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError::new(S::UNPROCESSABLE_ENTITY, code, message)
    }

    pub fn too_large(message: impl Into<String>) -> ApiError {
        ApiError::new(S::PAYLOAD_TOO_LARGE, "payload_too_large", message)
    }

    /// A body axum could not read: 413 when it went over a limit, else 400. `what` names the
    /// body for the message ("the upload", "the request body").
    pub fn unreadable_body(status: S, what: &str, detail: &str) -> ApiError {
        if status == S::PAYLOAD_TOO_LARGE {
            ApiError::too_large(format!("{what} is over the server's limit ({detail})"))
        } else {
            ApiError::bad_request(format!("{what} could not be read: {detail}"))
        }
    }

    pub fn unsupported_media_type(message: impl Into<String>) -> ApiError {
        ApiError::new(S::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", message)
    }

    /// 500 with a generic message; `detail` goes to the log.
    pub fn internal(detail: impl Into<String>) -> ApiError {
        ApiError::new(
            S::INTERNAL_SERVER_ERROR,
            "internal",
            "internal error; details are in the server log",
        )
        .with_detail(detail)
    }

    /// 429: the server is already receiving its configured number of uploads.
    pub fn too_many_uploads(limit: usize) -> ApiError {
        let mut e = ApiError::new(
            S::TOO_MANY_REQUESTS,
            "too_many_uploads",
            format!("the server is already receiving {limit} uploads, its limit (--max-concurrent-uploads); retry in a moment"),
        );
        e.retry_after_s = Some(1);
        e
    }

    pub fn with_detail(mut self, detail: impl Into<String>) -> ApiError {
        self.detail = Some(detail.into());
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::json!({"error": {"code": self.code, "message": self.message}});
        let mut resp = (self.status, Json(body)).into_response();
        if let Some(s) = self.retry_after_s {
            resp.headers_mut()
                .insert(axum::http::header::RETRY_AFTER, s.into());
        }
        resp.extensions_mut().insert(ErrorDetail {
            code: self.code,
            detail: self.detail,
        });
        resp
    }
}

/// `Retry-After` of a 503: a store's client retries for a few seconds before it gives up, so
/// one more second is a fair first wait.
const RETRY_UNAVAILABLE_S: u64 = 1;

impl From<Error> for ApiError {
    fn from(e: Error) -> ApiError {
        let (status, code) = match &e {
            Error::InvalidName(_) => (S::BAD_REQUEST, "invalid_name"),
            Error::InvalidConfig(_) => (S::UNPROCESSABLE_ENTITY, "invalid_config"),
            Error::ConfigConflict(_) => (S::CONFLICT, "config_conflict"),
            Error::CodebookNotFound(_) => (S::NOT_FOUND, "codebook_not_found"),
            Error::EntryNotFound { .. } => (S::NOT_FOUND, "entry_not_found"),
            Error::BaseNotFound(_) => (S::NOT_FOUND, "base_not_found"),
            Error::FileNotFound(_) => (S::NOT_FOUND, "file_not_found"),
            Error::NotArchivable(_) => (S::CONFLICT, "not_archivable"),
            Error::InvalidSafetensors(_) => (S::UNPROCESSABLE_ENTITY, "invalid_safetensors"),
            Error::SchemaMismatch(_) => (S::UNPROCESSABLE_ENTITY, "schema_mismatch"),
            Error::InvalidFingerprint(_) => (S::UNPROCESSABLE_ENTITY, "invalid_fingerprint"),
            Error::NonFinite(_) => (S::UNPROCESSABLE_ENTITY, "non_finite_value"),
            Error::InvalidUpload(_) => (S::UNPROCESSABLE_ENTITY, "invalid_upload"),
            Error::InvalidArchive(_) => (S::UNPROCESSABLE_ENTITY, "invalid_archive"),
            Error::CodebookExists(_) => (S::CONFLICT, "codebook_exists"),
            Error::InvalidParameter(_) => (S::UNPROCESSABLE_ENTITY, "invalid_parameter"),
            Error::UnsupportedStrategy(_) => (S::UNPROCESSABLE_ENTITY, "unsupported_strategy"),
            Error::UnsupportedMethod(_) => (S::UNPROCESSABLE_ENTITY, "unsupported_method"),
            Error::BaseRequired { .. } => (S::UNPROCESSABLE_ENTITY, "base_required"),
            Error::Empty(_) => (S::CONFLICT, "codebook_empty"),
            Error::IdempotencyConflict(_) => (S::CONFLICT, "idempotency_conflict"),
            Error::CapacityPinned(_) => (S::CONFLICT, "capacity_pinned"),
            Error::TooLarge(_) => (S::PAYLOAD_TOO_LARGE, "payload_too_large"),
            Error::StorageFull(_) => (S::INSUFFICIENT_STORAGE, "insufficient_storage"),
            Error::DataCorrupted(_) => (S::INTERNAL_SERVER_ERROR, "data_corrupted"),
            Error::ChunksUnavailable(_) => (S::SERVICE_UNAVAILABLE, "chunks_unavailable"),
            Error::MetadataUnavailable(_) | Error::CommitUncertain(_) | Error::Stale(_) => {
                (S::SERVICE_UNAVAILABLE, "metadata_unavailable")
            }
            Error::Store(_) | Error::Internal(_) => (S::INTERNAL_SERVER_ERROR, "internal"),
        };
        // What the client reads for the errors whose own text is for the operator.
        let public = match &e {
            Error::StorageFull(_) => Some("the server's disk is full; nothing was stored. Free space or delete entries, then retry"),
            Error::DataCorrupted(_) => Some("a stored chunk failed its integrity check; the operator has been told in the server log"),
            Error::ChunksUnavailable(_) => Some("the server cannot reach its chunk store; nothing was stored. Retry in a moment"),
            Error::MetadataUnavailable(_) => Some("the server cannot reach its metadata database; nothing was stored. Retry in a moment"),
            Error::CommitUncertain(_) => Some("the server lost its metadata database while storing this; it may or may not be stored. Retry in a moment with the same idempotency key (an upload without one may then be stored twice)"),
            Error::Stale(_) => Some("other servers kept changing this codebook while this one tried to store the change; nothing was stored. Retry in a moment"),
            Error::Store(_) | Error::Internal(_) => Some("internal error; details are in the server log"),
            _ => None,
        };
        let mut answer = match public {
            Some(message) => ApiError::new(status, code, message).with_detail(e.to_string()),
            None => ApiError::new(status, code, e.to_string()),
        };
        if status == S::SERVICE_UNAVAILABLE {
            answer.retry_after_s = Some(RETRY_UNAVAILABLE_S);
        }
        answer
    }
}

impl From<tokio::task::JoinError> for ApiError {
    fn from(e: tokio::task::JoinError) -> ApiError {
        ApiError::internal(format!("a blocking task failed: {e}"))
    }
}

/// The answer to a method a path does not have (axum adds the `Allow` header).
pub async fn method_not_allowed(method: axum::http::Method) -> ApiError {
    ApiError::new(
        S::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("this path has no {method} method; the Allow header lists the ones it has"),
    )
}

/// The answer to a path no route has.
pub async fn not_found() -> ApiError {
    ApiError::new(
        S::NOT_FOUND,
        "not_found",
        "no such route; the API is described in api/openapi.yaml",
    )
}
