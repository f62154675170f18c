//! Files written by the Python `safetensors` package (tests/fixtures/safetensors/generate.py) read
//! with codemerge's StreamReader: names, dtypes, shapes, metadata and leading values must match
//! tests/fixtures/safetensors/expected.json.

use std::collections::BTreeMap;
use std::path::Path;

use crate::common::sink::stream;
use codemerge::safetensors::{dtype_size, Limits};
use serde::Deserialize;

#[derive(Deserialize)]
struct ExpectedFile {
    bytes: u64,
    metadata: Option<BTreeMap<String, String>>,
    tensors: Vec<ExpectedTensor>,
}

#[derive(Deserialize)]
struct ExpectedTensor {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    first: Vec<serde_json::Value>,
}

/// The value of element `i` of little-endian `data`, as expected.json writes it.
fn element(dtype: &str, data: &[u8], i: usize) -> serde_json::Value {
    let size = dtype_size(dtype).unwrap() as usize;
    let b = &data[i * size..(i + 1) * size];
    match dtype {
        "F64" => f64::from_le_bytes(b.try_into().unwrap()).into(),
        "F32" => f64::from(f32::from_le_bytes(b.try_into().unwrap())).into(),
        "F16" => f64::from(half::f16::from_le_bytes(b.try_into().unwrap())).into(),
        "BF16" => f64::from(half::bf16::from_le_bytes(b.try_into().unwrap())).into(),
        "I64" => i64::from_le_bytes(b.try_into().unwrap()).into(),
        "BOOL" => (b[0] != 0).into(),
        other => panic!("fixture dtype {other} not handled by this test"),
    }
}

#[test]
fn python_made_files_read_as_the_python_package_wrote_them() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/safetensors");
    let expected: BTreeMap<String, ExpectedFile> =
        serde_json::from_slice(&std::fs::read(dir.join("expected.json")).unwrap()).unwrap();
    assert_eq!(
        expected.len(),
        3,
        "fixture listing changed: update this test"
    );
    let mut dtypes_seen = std::collections::BTreeSet::new();
    for (file_name, want) in &expected {
        let file = std::fs::read(dir.join(file_name)).unwrap();
        assert_eq!(file.len() as u64, want.bytes, "{file_name}");
        for pieces in [&[1][..], &[7], &[0]] {
            let (header, sink) = stream(&file, pieces, Limits::default()).unwrap();
            assert_eq!(header.metadata, want.metadata, "{file_name}");
            assert_eq!(header.tensors.len(), want.tensors.len(), "{file_name}");
            for t in &want.tensors {
                let (index, got) = header
                    .tensors
                    .iter()
                    .enumerate()
                    .find(|(_, g)| g.name == t.name)
                    .unwrap_or_else(|| panic!("{file_name}: no tensor {}", t.name));
                assert_eq!(got.dtype, t.dtype, "{file_name}/{}", t.name);
                assert_eq!(got.shape, t.shape, "{file_name}/{}", t.name);
                let data = &sink.data[index];
                assert_eq!(
                    data.len() as u64,
                    got.numel() * dtype_size(&got.dtype).unwrap()
                );
                let values: Vec<_> = (0..t.first.len())
                    .map(|i| element(&got.dtype, data, i))
                    .collect();
                assert_eq!(values, t.first, "{file_name}/{}", t.name);
                dtypes_seen.insert(got.dtype.clone());
            }
        }
    }
    let want_dtypes = ["BF16", "BOOL", "F16", "F32", "F64", "I64"];
    assert_eq!(dtypes_seen.into_iter().collect::<Vec<_>>(), want_dtypes);
}
