//! The small parts of an entry upload (everything but the checkpoint), decoded and checked on
//! their own: `fingerprint` or `features`, `metadata`, `parent`, `key` (`POST .../entries` in
//! api/openapi.yaml).

use crate::codebook::records::f32s_from_le;
use crate::codebook::{Error, Result};

/// The vector part: the fingerprint itself, or features the codebook projects.
pub(super) enum FingerprintPart {
    Fingerprint(Vec<f32>),
    Features(Vec<f32>),
}

/// What a delta upload inherits its missing tensors from.
#[derive(Clone, Debug)]
pub(super) enum Parent {
    Seq(u64),
    Base,
}

/// The `fingerprint` or `features` part (`name`).
pub(super) fn vector(name: &str, bytes: &[u8], binary: bool) -> Result<FingerprintPart> {
    let v = decode_vector(name, bytes, binary)?;
    Ok(if name == "fingerprint" {
        FingerprintPart::Fingerprint(v)
    } else {
        FingerprintPart::Features(v)
    })
}

/// Decodes a vector part: a JSON array of numbers, or little-endian f32 bytes.
fn decode_vector(what: &str, bytes: &[u8], binary: bool) -> Result<Vec<f32>> {
    let v: Vec<f32> = if binary {
        if !bytes.len().is_multiple_of(4) {
            return Err(Error::InvalidFingerprint(format!(
                "the {what} part is {} bytes, not a whole number of little-endian f32 values",
                bytes.len()
            )));
        }
        f32s_from_le(bytes)
    } else {
        let nums: Vec<f64> = serde_json::from_slice(bytes).map_err(|e| {
            Error::InvalidFingerprint(format!("the {what} part must be a JSON array of numbers (or f32 bytes sent as application/octet-stream): {e}"))
        })?;
        nums.into_iter().map(|x| x as f32).collect()
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite(format!(
            "the {what} has a NaN or infinite value at index {i} (also after conversion to f32)"
        )));
    }
    Ok(v)
}

/// The `metadata` part: a JSON object of at most `max` bytes.
pub(super) fn metadata(bytes: &[u8], max: usize) -> Result<serde_json::Value> {
    if bytes.len() > max {
        return Err(Error::TooLarge(format!(
            "the metadata part is {} bytes; the limit is {max}",
            bytes.len()
        )));
    }
    let v: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| {
        Error::InvalidUpload(format!("the metadata part must be a JSON object: {e}"))
    })?;
    if !v.is_object() {
        return Err(Error::InvalidUpload(
            "the metadata part must be a JSON object".into(),
        ));
    }
    Ok(v)
}

/// The `parent` part: an entry's seq, or `base`.
pub(super) fn parent(bytes: &[u8]) -> Result<Parent> {
    let s = std::str::from_utf8(bytes).unwrap_or("").trim();
    if s == "base" {
        return Ok(Parent::Base);
    }
    let seq = s.parse::<u64>().map_err(|_| {
        Error::InvalidUpload(format!(
            "the parent part must be an entry's seq or `base`, got `{s}`"
        ))
    })?;
    Ok(Parent::Seq(seq))
}

/// The `key` part: an idempotency key, 1 to 256 bytes of UTF-8.
pub(super) fn key(bytes: &[u8]) -> Result<String> {
    let s = std::str::from_utf8(bytes)
        .map_err(|_| Error::InvalidUpload("the key part must be UTF-8 text".into()))?;
    if s.is_empty() || s.len() > 256 {
        return Err(Error::InvalidUpload(
            "the key part must be 1 to 256 bytes".into(),
        ));
    }
    Ok(s.to_string())
}
