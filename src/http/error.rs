//! The one place where errors become status codes and the one error body:
//! `{"error": {"code": "snake_case", "message": "..."}}`. Internal details are logged here,
//! once, and never sent to clients. `error_shape` gives the answers axum writes by itself the
//! same body.

use axum::extract::Request;
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::codebook::Error;
use crate::store::StoreError;

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    /// Sent as `Retry-After` (seconds): the answer to a limit that frees itself (429).
    pub retry_after_s: Option<u64>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after_s: None,
        }
    }
    pub fn bad_request(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, "invalid_request", message)
    }
    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, code, message)
    }
    pub fn too_large(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", message)
    }
    /// 429: the server is already receiving its configured number of uploads.
    pub fn too_many_uploads(limit: usize) -> ApiError {
        let mut e = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "too_many_uploads",
            format!("the server is already receiving {limit} uploads, its limit (--max-concurrent-uploads); retry in a moment"),
        );
        e.retry_after_s = Some(1);
        e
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
        resp
    }
}

impl From<Error> for ApiError {
    fn from(e: Error) -> ApiError {
        use StatusCode as S;
        let msg = e.to_string();
        let (status, code) = match &e {
            Error::InvalidName(_) => (S::BAD_REQUEST, "invalid_name"),
            Error::InvalidConfig(_) => (S::UNPROCESSABLE_ENTITY, "invalid_config"),
            Error::ConfigConflict(_) => (S::CONFLICT, "config_conflict"),
            Error::CodebookNotFound(_) => (S::NOT_FOUND, "codebook_not_found"),
            Error::EntryNotFound { .. } => (S::NOT_FOUND, "entry_not_found"),
            Error::BaseNotFound(_) => (S::NOT_FOUND, "base_not_found"),
            Error::InvalidSafetensors(_) => (S::UNPROCESSABLE_ENTITY, "invalid_safetensors"),
            Error::SchemaMismatch(_) => (S::UNPROCESSABLE_ENTITY, "schema_mismatch"),
            Error::InvalidFingerprint(_) => (S::UNPROCESSABLE_ENTITY, "invalid_fingerprint"),
            Error::NonFinite(_) => (S::UNPROCESSABLE_ENTITY, "non_finite_value"),
            Error::InvalidUpload(_) => (S::UNPROCESSABLE_ENTITY, "invalid_upload"),
            Error::InvalidParameter(_) => (S::UNPROCESSABLE_ENTITY, "invalid_parameter"),
            Error::UnsupportedStrategy(_) => (S::UNPROCESSABLE_ENTITY, "unsupported_strategy"),
            Error::UnsupportedMethod(_) => (S::UNPROCESSABLE_ENTITY, "unsupported_method"),
            Error::BaseRequired(_) => (S::UNPROCESSABLE_ENTITY, "base_required"),
            Error::Empty(_) => (S::CONFLICT, "codebook_empty"),
            Error::IdempotencyConflict(_) => (S::CONFLICT, "idempotency_conflict"),
            Error::TooLarge(_) => (S::PAYLOAD_TOO_LARGE, "payload_too_large"),
            Error::Store(StoreError::Full(_)) => (S::INSUFFICIENT_STORAGE, "insufficient_storage"),
            Error::Store(StoreError::CorruptChunk(_) | StoreError::MissingChunk(_)) => {
                tracing::error!(error = %msg, "stored data failed its integrity check");
                return ApiError::new(S::INTERNAL_SERVER_ERROR, "data_corrupted", "a stored chunk failed its integrity check; the operator has been told in the server log");
            }
            Error::Store(_) | Error::Internal(_) => {
                tracing::error!(error = %msg, "internal error");
                return ApiError::new(
                    S::INTERNAL_SERVER_ERROR,
                    "internal",
                    "internal error; details are in the server log",
                );
            }
        };
        if status == S::INSUFFICIENT_STORAGE {
            return ApiError::new(status, code, "the server's disk is full; nothing was stored. Free space or delete entries, then retry");
        }
        ApiError::new(status, code, msg)
    }
}

impl From<tokio::task::JoinError> for ApiError {
    fn from(e: tokio::task::JoinError) -> ApiError {
        tracing::error!(error = %e, "a blocking task failed");
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "internal error; details are in the server log",
        )
    }
}

/// axum answers some requests before a handler runs, in `text/plain` or with no body: 405 for a
/// method the path does not have, and the rejections of its extractors (a body over the limit,
/// a path segment or query string that does not decode). This rewrites those into the one error
/// body, keeping their `Allow` header and their text as the message. Every error our handlers
/// write is JSON already and passes untouched, so this sees only axum's own answers.
pub async fn error_shape(req: Request, next: Next) -> Response {
    let method = req.method().clone();
    let res = next.run(req).await;
    let status = res.status();
    let is_json = res
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|t| t.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return res;
    }
    let allow = res.headers().get(header::ALLOW).cloned();
    // Rejection texts are a line long; a larger body is not one of them and is cut.
    let text = axum::body::to_bytes(res.into_body(), 4096)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let err = match status {
        StatusCode::METHOD_NOT_ALLOWED => ApiError::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method_not_allowed",
            format!("this path has no {method} method; the Allow header lists the ones it has"),
        ),
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::too_large(format!(
            "the request body is over the server's limit for this route ({text})"
        )),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => unsupported_media_type(text),
        s if s.is_server_error() => {
            tracing::error!(status = s.as_u16(), error = %text, "axum answered a server error");
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "internal error; details are in the server log",
            )
        }
        // Path and query rejections are 400; any other client error axum might add is one too.
        _ => ApiError::bad_request(format!("the request could not be read: {text}")),
    };
    let mut res = err.into_response();
    if let Some(allow) = allow {
        res.headers_mut().insert(header::ALLOW, allow);
    }
    res
}

pub fn unsupported_media_type(message: impl Into<String>) -> ApiError {
    ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        message,
    )
}
