//! Typed extractors: axum's `Path` and `Query`, and a JSON body, whose rejections are
//! [`ApiError`]s with the codes of `api/openapi.yaml` (a path that does not decode is 400
//! `invalid_request`; a query value or JSON body that does not parse is 422), plus the
//! deserializers of query values (`de`), which say what a bad value should have been.

use axum::extract::rejection::{BytesRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts, Request};
use serde::de::DeserializeOwned;
use serde::Deserialize;

use super::ApiError;

#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct Path<T>(pub T);

#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct Query<T>(pub T);

/// `/v1/codebooks/{name}/…`.
#[derive(Deserialize)]
pub struct CodebookPath {
    pub name: String,
}

/// `/v1/codebooks/{name}/entries/{seq}/…`.
#[derive(Deserialize)]
pub struct EntryPath {
    pub name: String,
    pub seq: u64,
}

/// `/v1/codebooks/{name}/entries/{seq}/files/{file}`.
#[derive(Deserialize)]
pub struct EntryFilePath {
    pub name: String,
    pub seq: u64,
    pub file: String,
}

/// `/v1/codebooks/{name}/base/files/{file}`.
#[derive(Deserialize)]
pub struct BaseFilePath {
    pub name: String,
    pub file: String,
}

impl From<PathRejection> for ApiError {
    fn from(e: PathRejection) -> ApiError {
        use axum::extract::path::ErrorKind;
        if e.status().is_server_error() {
            return ApiError::internal(format!("path extraction: {}", e.body_text()));
        }
        if let PathRejection::FailedToDeserializePathParams(p) = &e {
            if let ErrorKind::ParseErrorAtKey { key, value, .. } = p.kind() {
                if key == "seq" {
                    return ApiError::bad_request(format!(
                        "`{value}` is not an entry seq (a positive integer)"
                    ));
                }
            }
        }
        ApiError::bad_request(format!("the path could not be read: {}", e.body_text()))
    }
}

impl From<QueryRejection> for ApiError {
    fn from(e: QueryRejection) -> ApiError {
        let text = e.body_text();
        let text = text
            .strip_prefix("Failed to deserialize query string: ")
            .unwrap_or(&text);
        // serde_path_to_error writes "key: message"; the messages of `de` start with "must".
        let message = match text.split_once(": ") {
            Some((key, rest)) if rest.starts_with("must") => format!("`{key}` {rest}"),
            _ => format!("the query string is not valid: {text}"),
        };
        ApiError::unprocessable("invalid_parameter", message)
    }
}

/// A JSON request body; an empty (or all-whitespace) body is `T::default()`. A body that does
/// not parse is 422 with the code of the resource (`invalid_config` for codebook configs,
/// `invalid_parameter` for selections and merges), named by [`JsonCode`].
pub struct JsonBody<T>(pub T);

/// The error code a [`JsonBody`] of this type answers when it does not parse.
pub trait JsonCode {
    const CODE: &'static str;
}

impl<T, S> FromRequest<S> for JsonBody<T>
where
    T: DeserializeOwned + Default + JsonCode,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        let body = axum::body::Bytes::from_request(req, state).await?;
        parse_json(&body, T::CODE).map(JsonBody)
    }
}

/// Parses a JSON body; an empty body is `{}`.
fn parse_json<T: DeserializeOwned + Default>(
    body: &[u8],
    code: &'static str,
) -> Result<T, ApiError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    serde_json::from_slice(body)
        .map_err(|e| ApiError::unprocessable(code, format!("the request body is not valid: {e}")))
}

impl From<BytesRejection> for ApiError {
    fn from(e: BytesRejection) -> ApiError {
        ApiError::unreadable_body(e.status(), "the request body", &e.body_text())
    }
}

/// Deserializers of query values (`#[serde(default, deserialize_with = "de::…")]`): each
/// parses the value's text and, when it does not parse, says what it must be.
pub mod de {
    use std::str::FromStr;

    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer};

    fn parsed<'de, D: Deserializer<'de>, T: FromStr>(
        d: D,
        what: &str,
    ) -> Result<Option<T>, D::Error> {
        let text = String::deserialize(d)?;
        text.parse()
            .map(Some)
            .map_err(|_| D::Error::custom(format!("must be {what}, got `{text}`")))
    }

    pub fn int<'de, D: Deserializer<'de>, T: FromStr>(d: D) -> Result<Option<T>, D::Error> {
        parsed(d, "a non-negative integer")
    }

    pub fn number<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        parsed(d, "a number")
    }

    /// `true`/`1` or `false`/`0`.
    pub fn boolean<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
        match String::deserialize(d)?.as_str() {
            "true" | "1" => Ok(Some(true)),
            "false" | "0" => Ok(Some(false)),
            other => Err(D::Error::custom(format!(
                "must be true or false, got `{other}`"
            ))),
        }
    }

    /// A comma-separated list; empty items are skipped.
    pub fn list<T: FromStr>(text: &str, what: &str) -> Result<Vec<T>, String> {
        text.split(',')
            .filter(|s| !s.is_empty())
            .map(|s| s.trim().parse::<T>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("must be {what}, got `{text}`"))
    }

    pub fn seqs<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<u64>>, D::Error> {
        let text = String::deserialize(d)?;
        list(&text, "a comma-separated list of seqs")
            .map(Some)
            .map_err(D::Error::custom)
    }

    pub fn names<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<String>>, D::Error> {
        let text = String::deserialize(d)?;
        Ok(Some(
            text.split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect(),
        ))
    }
}
