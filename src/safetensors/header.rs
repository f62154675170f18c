//! The safetensors JSON header: its types ([`Header`], [`TensorInfo`], [`Limits`]), the dtype
//! table, and [`parse_header`], which validates a header exactly as the reference crate does
//! (plus rejecting duplicate names, which the reference crate silently collapses).
//!
//! Must not: read files or streams (that is `reader`), or know what the server does with tensors.
//!
//! Sub-byte dtypes (F4, F6_E2M3, F6_E3M2): accepted like the reference crate accepts them, as long
//! as a tensor's bits fill whole bytes. [`dtype_size`] returns `None` for them because they have no
//! whole-byte element size; [`dtype_bits`] gives their width.

use std::collections::{BTreeMap, HashSet};
use std::fmt;

use safetensors::Dtype;
use serde::de::{self, DeserializeSeed, IntoDeserializer, MapAccess, Visitor};
use serde::{Deserialize, Serialize};

use super::SafetensorsError;

/// The reference crate's header limit.
pub const DEFAULT_MAX_HEADER_BYTES: u64 = 100_000_000;
pub const DEFAULT_MAX_TENSORS: usize = 100_000;
pub(crate) const METADATA_KEY: &str = "__metadata__";

/// Bounds on what a header may ask of us before we have seen any tensor data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted JSON header (the N bytes after the length prefix).
    pub max_header_bytes: u64,
    /// Most tensors accepted in one header.
    pub max_tensors: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_header_bytes: DEFAULT_MAX_HEADER_BYTES,
            max_tensors: DEFAULT_MAX_TENSORS,
        }
    }
}

/// One tensor of a header. `begin`/`end` are byte offsets into the data section (after the
/// header), `end` exclusive.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorInfo {
    pub name: String,
    /// The safetensors dtype name: "F32", "BF16", "I64", "BOOL", "F8_E4M3", ...
    pub dtype: String,
    pub shape: Vec<u64>,
    pub begin: u64,
    pub end: u64,
}

impl TensorInfo {
    /// Its name, dtype and shape, as `build_header` takes them.
    pub fn layout(&self) -> (String, String, Vec<u64>) {
        (self.name.clone(), self.dtype.clone(), self.shape.clone())
    }

    /// Number of elements (1 for a scalar `[]`). Saturates at `u64::MAX`, which cannot happen for
    /// a `TensorInfo` from [`parse_header`] or `build_header`: they reject overflowing shapes.
    pub fn numel(&self) -> u64 {
        checked_numel(&self.shape).unwrap_or(u64::MAX)
    }

    /// Bytes of data, `end - begin` (0 if a hand-built value has `end < begin`).
    pub fn nbytes(&self) -> u64 {
        self.end.saturating_sub(self.begin)
    }
}

/// A validated header.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// Sorted by `begin` (then `end`, then name, so zero-sized tensors have a fixed order).
    pub tensors: Vec<TensorInfo>,
    pub metadata: Option<BTreeMap<String, String>>,
    /// Length of the data section: the `end` of the last tensor, 0 without tensors.
    pub data_bytes: u64,
}

impl Header {
    /// The tensor called `name` (a linear scan).
    pub fn get(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.iter().find(|t| t.name == name)
    }
}

/// The reference crate's own dtype names, parsed the way it parses them from a header.
fn reference_dtype(name: &str) -> Option<Dtype> {
    let de: de::value::StrDeserializer<'_, de::value::Error> = name.into_deserializer();
    Dtype::deserialize(de).ok()
}

/// Bits per element of every dtype the reference crate knows (4 for F4, 6 for F6_*), else `None`.
pub fn dtype_bits(dtype: &str) -> Option<u64> {
    reference_dtype(dtype).map(|d| d.bitsize() as u64)
}

/// Bytes per element; `None` for unknown dtypes and for sub-byte ones (F4, F6_*), which have no
/// whole-byte element size (use [`dtype_bits`]).
pub fn dtype_size(dtype: &str) -> Option<u64> {
    let bits = dtype_bits(dtype)?;
    (bits % 8 == 0).then_some(bits / 8)
}

/// Same fold order as the reference crate, so both overflow on the same shapes.
fn checked_numel(shape: &[u64]) -> Option<u64> {
    shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d))
}

/// Bytes a tensor of this dtype and shape occupies, with the reference crate's overflow and
/// sub-byte alignment checks.
pub(crate) fn tensor_nbytes(
    name: &str,
    dtype: &str,
    shape: &[u64],
) -> Result<u64, SafetensorsError> {
    let bits = dtype_bits(dtype).ok_or_else(|| SafetensorsError::UnknownDtype {
        name: name.to_owned(),
        dtype: dtype.to_owned(),
    })?;
    let overflow = || SafetensorsError::ShapeOverflow {
        name: name.to_owned(),
        shape: shape.to_vec(),
    };
    let numel = checked_numel(shape).ok_or_else(overflow)?;
    let total_bits = numel.checked_mul(bits).ok_or_else(overflow)?;
    if total_bits % 8 != 0 {
        return Err(SafetensorsError::MisalignedSubByte {
            name: name.to_owned(),
            dtype: dtype.to_owned(),
            numel,
        });
    }
    Ok(total_bits / 8)
}

/// Parses and validates a JSON header (the bytes after the 8-byte length prefix, trailing
/// padding spaces included). The returned tensors are sorted by offset and cover
/// `0..data_bytes` contiguously.
pub fn parse_header(json: &[u8], limits: &Limits) -> Result<Header, SafetensorsError> {
    let header_bytes = json.len() as u64;
    if header_bytes > limits.max_header_bytes {
        return Err(SafetensorsError::HeaderTooLarge {
            header_bytes,
            limit: limits.max_header_bytes,
        });
    }
    let text = std::str::from_utf8(json).map_err(|e| SafetensorsError::HeaderNotUtf8 {
        valid_up_to: e.valid_up_to(),
    })?;
    let entries = top_level_entries(text, limits.max_tensors)?;

    let mut seen: HashSet<&str> = HashSet::with_capacity(entries.len());
    let mut metadata = None;
    let mut tensors = Vec::with_capacity(entries.len());
    for (name, value) in &entries {
        if !seen.insert(name.as_str()) {
            return Err(SafetensorsError::DuplicateName { name: name.clone() });
        }
        if name == METADATA_KEY {
            metadata = Option::<BTreeMap<String, String>>::deserialize(value).map_err(|e| {
                SafetensorsError::InvalidMetadata {
                    reason: e.to_string(),
                }
            })?;
        } else {
            tensors.push(tensor_entry(name, value)?);
        }
    }
    if tensors.len() > limits.max_tensors {
        return Err(SafetensorsError::TooManyTensors {
            limit: limits.max_tensors,
        });
    }

    // Sorted by offsets like the reference crate; the name only fixes the order of zero-sized
    // tensors that share an offset.
    tensors.sort_by(|a, b| (a.begin, a.end, &a.name).cmp(&(b.begin, b.end, &b.name)));
    let data_bytes = validate_layout(&tensors)?;
    Ok(Header {
        tensors,
        metadata,
        data_bytes,
    })
}

/// The reference crate's `Metadata::validate`, in u64 with every step checked. Returns the
/// length of the data section.
fn validate_layout(tensors: &[TensorInfo]) -> Result<u64, SafetensorsError> {
    let mut expected_begin = 0u64;
    for t in tensors {
        if t.begin != expected_begin || t.end < t.begin {
            return Err(SafetensorsError::InvalidOffsets {
                name: t.name.clone(),
                begin: t.begin,
                end: t.end,
                expected_begin,
            });
        }
        expected_begin = t.end;
        let expected_bytes = tensor_nbytes(&t.name, &t.dtype, &t.shape)?;
        let actual_bytes = t.end - t.begin;
        if actual_bytes != expected_bytes {
            return Err(SafetensorsError::SizeMismatch {
                name: t.name.clone(),
                dtype: t.dtype.clone(),
                shape: t.shape.clone(),
                begin: t.begin,
                end: t.end,
                expected_bytes,
                actual_bytes,
            });
        }
    }
    Ok(expected_begin)
}

/// The reference crate's per-tensor record. `dtype` goes through its own `Dtype` so that exactly
/// the same spellings are accepted.
#[derive(Deserialize)]
struct RawTensorInfo {
    dtype: Dtype,
    shape: Vec<u64>,
    data_offsets: (u64, u64),
}

fn tensor_entry(name: &str, value: &serde_json::Value) -> Result<TensorInfo, SafetensorsError> {
    if let Some(dtype) = value.get("dtype").and_then(serde_json::Value::as_str) {
        if dtype_bits(dtype).is_none() {
            return Err(SafetensorsError::UnknownDtype {
                name: name.to_owned(),
                dtype: dtype.to_owned(),
            });
        }
    }
    let raw =
        RawTensorInfo::deserialize(value).map_err(|e| SafetensorsError::InvalidTensorEntry {
            name: name.to_owned(),
            reason: e.to_string(),
        })?;
    Ok(TensorInfo {
        name: name.to_owned(),
        dtype: raw.dtype.to_string(),
        shape: raw.shape,
        begin: raw.data_offsets.0,
        end: raw.data_offsets.1,
    })
}

/// The top-level object's entries in file order, duplicates kept (serde_json's own maps keep
/// only the last value of a repeated key, which would hide duplicates from us).
fn top_level_entries(
    text: &str,
    max_tensors: usize,
) -> Result<Vec<(String, serde_json::Value)>, SafetensorsError> {
    let mut too_many = false;
    let mut de = serde_json::Deserializer::from_str(text);
    let parsed = EntriesSeed {
        max_tensors,
        too_many: &mut too_many,
    }
    .deserialize(&mut de)
    .and_then(|entries| de.end().map(|()| entries));
    match parsed {
        Ok(entries) => Ok(entries),
        Err(_) if too_many => Err(SafetensorsError::TooManyTensors { limit: max_tensors }),
        Err(e) => Err(SafetensorsError::HeaderJson {
            reason: e.to_string(),
        }),
    }
}

/// Collects map entries, stopping as soon as there are more tensors than allowed so that a huge
/// header is not turned into values first. `too_many` tells that stop apart from a JSON error.
struct EntriesSeed<'a> {
    max_tensors: usize,
    too_many: &'a mut bool,
}

impl<'de> DeserializeSeed<'de> for EntriesSeed<'_> {
    type Value = Vec<(String, serde_json::Value)>;

    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for EntriesSeed<'_> {
    type Value = Vec<(String, serde_json::Value)>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON object of tensor names (and `__metadata__`)")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut entries = Vec::new();
        let mut tensors = 0usize;
        while let Some(key) = map.next_key::<String>()? {
            if key != METADATA_KEY {
                tensors += 1;
                if tensors > self.max_tensors {
                    *self.too_many = true;
                    return Err(de::Error::custom("too many tensors"));
                }
            }
            let value = map.next_value::<serde_json::Value>()?;
            entries.push((key, value));
        }
        Ok(entries)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_sizes_match_reference_bit_widths() {
        assert_eq!(dtype_size("F32"), Some(4));
        assert_eq!(dtype_size("BF16"), Some(2));
        assert_eq!(dtype_size("F8_E4M3"), Some(1));
        assert_eq!(dtype_size("U64"), Some(8));
        assert_eq!(dtype_size("BOOL"), Some(1));
        assert_eq!(dtype_size("F4"), None);
        assert_eq!(dtype_bits("F4"), Some(4));
        assert_eq!(dtype_bits("F6_E3M2"), Some(6));
        assert_eq!(dtype_size("f32"), None);
        assert_eq!(dtype_size("C64"), None);
    }

    #[test]
    fn the_unknown_dtype_message_lists_exactly_known_dtypes() {
        let message = SafetensorsError::UnknownDtype {
            name: "t".into(),
            dtype: "X".into(),
        }
        .to_string();
        let list = message
            .split("(known: ")
            .nth(1)
            .unwrap()
            .trim_end_matches(')');
        let names: Vec<&str> = list.split(", ").collect();
        assert_eq!(names.len(), 19);
        for name in names {
            assert!(dtype_bits(name).is_some(), "{name} is not a known dtype");
        }
    }

    #[test]
    fn numel_of_scalar_is_one_and_overflow_saturates() {
        let mut t = TensorInfo {
            name: "x".into(),
            dtype: "F32".into(),
            shape: vec![],
            begin: 0,
            end: 4,
        };
        assert_eq!(t.numel(), 1);
        t.shape = vec![u64::MAX, 2];
        assert_eq!(t.numel(), u64::MAX);
        t.begin = 8;
        assert_eq!(t.nbytes(), 0);
    }

    #[test]
    fn sub_byte_dtype_must_fill_whole_bytes() {
        assert_eq!(tensor_nbytes("x", "F4", &[4]), Ok(2));
        assert!(matches!(
            tensor_nbytes("x", "F4", &[3]),
            Err(SafetensorsError::MisalignedSubByte { numel: 3, .. })
        ));
        assert_eq!(tensor_nbytes("x", "F6_E2M3", &[4]), Ok(3));
    }

    #[test]
    fn zero_sized_tensors_sharing_an_offset_sort_by_name() {
        let json = br#"{"b":{"dtype":"F32","shape":[0],"data_offsets":[0,0]},
                        "a":{"dtype":"F32","shape":[0],"data_offsets":[0,0]},
                        "c":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
        let h = parse_header(json, &Limits::default()).unwrap();
        let names: Vec<_> = h.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["a", "b", "c"]);
        assert_eq!(h.data_bytes, 4);
        assert_eq!(h.get("c").map(|t| t.begin), Some(0));
    }
}
