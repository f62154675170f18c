//! [`build_header`]: lays tensors out contiguously and produces the exact file prefix (length +
//! JSON header padded to 8 bytes) that the reference crate would accept.
//!
//! Must not: write tensor data or do I/O; the caller streams `prefix` then each tensor's bytes,
//! in the given order, and the file is exactly `prefix.len() + sum(nbytes)` bytes long.

use std::collections::{BTreeMap, HashSet};

use super::header::{tensor_nbytes, TensorInfo, DEFAULT_MAX_HEADER_BYTES, METADATA_KEY};
use super::SafetensorsError;

/// Data section alignment, as the reference crate pads it.
const ALIGN_BYTES: usize = 8;

/// Lays out `tensors` (name, dtype, shape) contiguously in the given order and returns the full
/// prefix to write (8-byte little-endian header length + JSON header, padded with spaces so the
/// data section starts at a multiple of 8) and each tensor's [`TensorInfo`], in the same order.
///
/// The JSON is deterministic: `__metadata__` first (keys sorted, as `BTreeMap` iterates), then the
/// tensors in the given order. Rejects unknown dtypes, duplicate or reserved names, overflowing
/// shapes, sub-byte tensors that do not fill whole bytes, and a header over the reference
/// crate's 100 MB limit (readers would refuse the file).
pub fn build_header(
    tensors: &[(String, String, Vec<u64>)],
    metadata: Option<&BTreeMap<String, String>>,
) -> Result<(Vec<u8>, Vec<TensorInfo>), SafetensorsError> {
    let mut seen = HashSet::with_capacity(tensors.len());
    let mut infos = Vec::with_capacity(tensors.len());
    let mut offset = 0u64;
    for (name, dtype, shape) in tensors {
        if name == METADATA_KEY {
            return Err(SafetensorsError::ReservedName { name: name.clone() });
        }
        if !seen.insert(name.as_str()) {
            return Err(SafetensorsError::DuplicateName { name: name.clone() });
        }
        let nbytes = tensor_nbytes(name, dtype, shape)?;
        let end = offset
            .checked_add(nbytes)
            .ok_or_else(|| SafetensorsError::DataTooLarge { name: name.clone() })?;
        infos.push(TensorInfo {
            name: name.clone(),
            dtype: dtype.clone(),
            shape: shape.clone(),
            begin: offset,
            end,
        });
        offset = end;
    }

    let mut prefix = vec![0u8; 8];
    prefix.push(b'{');
    let mut first = true;
    if let Some(metadata) = metadata {
        push_json(&mut prefix, METADATA_KEY)?;
        prefix.push(b':');
        push_json(&mut prefix, metadata)?;
        first = false;
    }
    for info in &infos {
        if !first {
            prefix.push(b',');
        }
        first = false;
        push_json(&mut prefix, &info.name)?;
        prefix.extend_from_slice(b":{\"dtype\":");
        push_json(&mut prefix, &info.dtype)?;
        prefix.extend_from_slice(b",\"shape\":");
        push_json(&mut prefix, &info.shape)?;
        prefix.extend_from_slice(b",\"data_offsets\":");
        push_json(&mut prefix, &[info.begin, info.end])?;
        prefix.push(b'}');
    }
    prefix.push(b'}');
    let padded_len = prefix.len().next_multiple_of(ALIGN_BYTES);
    prefix.resize(padded_len, b' ');

    let header_bytes = (prefix.len() - 8) as u64;
    if header_bytes > DEFAULT_MAX_HEADER_BYTES {
        return Err(SafetensorsError::HeaderTooLarge {
            header_bytes,
            limit: DEFAULT_MAX_HEADER_BYTES,
        });
    }
    prefix[..8].copy_from_slice(&header_bytes.to_le_bytes());
    Ok((prefix, infos))
}

fn push_json<T: serde::Serialize + ?Sized>(
    out: &mut Vec<u8>,
    value: &T,
) -> Result<(), SafetensorsError> {
    // Strings, string maps and integer arrays always serialize; the error arm is for form's sake.
    serde_json::to_writer(out, value).map_err(|e| SafetensorsError::HeaderJson {
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_is_padded_to_eight_and_offsets_are_contiguous() {
        let tensors = vec![
            ("w".to_string(), "F32".to_string(), vec![2, 3]),
            ("s".to_string(), "BF16".to_string(), vec![]),
            ("e".to_string(), "I64".to_string(), vec![0, 5]),
        ];
        let (prefix, infos) = build_header(&tensors, None).unwrap();
        assert_eq!(prefix.len() % 8, 0);
        let n = u64::from_le_bytes(prefix[..8].try_into().unwrap());
        assert_eq!(n as usize, prefix.len() - 8);
        let offsets: Vec<_> = infos.iter().map(|t| (t.begin, t.end)).collect();
        assert_eq!(offsets, [(0, 24), (24, 26), (26, 26)]);
        assert_eq!(
            std::str::from_utf8(&prefix[8..]).unwrap().trim_end(),
            r#"{"w":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},"s":{"dtype":"BF16","shape":[],"data_offsets":[24,26]},"e":{"dtype":"I64","shape":[0,5],"data_offsets":[26,26]}}"#
        );
    }

    #[test]
    fn same_input_gives_same_bytes() {
        let mut meta = BTreeMap::new();
        meta.insert("z".to_string(), "1".to_string());
        meta.insert("a".to_string(), "\"quoted\"\n".to_string());
        let tensors = vec![("t".to_string(), "U8".to_string(), vec![3])];
        let a = build_header(&tensors, Some(&meta)).unwrap();
        let b = build_header(&tensors, Some(&meta.clone())).unwrap();
        assert_eq!(a, b);
        let text = std::str::from_utf8(&a.0[8..]).unwrap();
        assert!(text.starts_with(r#"{"__metadata__":{"a":"\"quoted\"\n","z":"1"},"t":"#));
    }

    #[test]
    fn rejects_duplicates_reserved_names_and_overflow() {
        let dup = vec![
            ("t".to_string(), "U8".to_string(), vec![1]),
            ("t".to_string(), "U8".to_string(), vec![1]),
        ];
        assert!(matches!(
            build_header(&dup, None),
            Err(SafetensorsError::DuplicateName { .. })
        ));
        let reserved = vec![("__metadata__".to_string(), "U8".to_string(), vec![1])];
        assert!(matches!(
            build_header(&reserved, None),
            Err(SafetensorsError::ReservedName { .. })
        ));
        // Each is 2^60 bytes (2^63 bits, no shape overflow); sixteen of them pass 2^64 bytes.
        let huge: Vec<_> = (0..16)
            .map(|i| (format!("t{i}"), "U8".to_string(), vec![1u64 << 60]))
            .collect();
        assert!(matches!(
            build_header(&huge, None),
            Err(SafetensorsError::DataTooLarge { .. })
        ));
        let bad = vec![("a".to_string(), "F33".to_string(), vec![1])];
        assert!(matches!(
            build_header(&bad, None),
            Err(SafetensorsError::UnknownDtype { .. })
        ));
    }
}
