//! Differential tests: codemerge's safetensors reader and writer against the reference crate on
//! many random files, and on random corruptions of them (same accept/reject verdict).

use std::collections::{BTreeMap, HashMap};

use crate::common::sink::{file_with_header, reference_verdict, stream};
use codemerge::safetensors::{build_header, parse_header, Limits};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

const DTYPES: &[&str] = &[
    "BOOL", "U8", "I8", "F8_E5M2", "F8_E4M3", "F8_E8M0", "I16", "U16", "F16", "BF16", "I32", "U32",
    "F32", "F64", "I64", "U64", "F4", "F6_E2M3", "F6_E3M2",
];

fn reference_dtype(name: &str) -> Dtype {
    serde_json::from_value(serde_json::Value::String(name.into())).unwrap()
}

struct RandomTensor {
    name: String,
    dtype: &'static str,
    shape: Vec<u64>,
    data: Vec<u8>,
}

fn random_name(rng: &mut StdRng) -> String {
    const CHARS: &[char] = &[
        'a', 'b', 'Z', '.', '_', '-', '0', ' ', 'é', '"', '\\', '/', 'ü', '\n',
    ];
    let len = rng.gen_range(0..8);
    (0..len).map(|_| *CHARS.choose(rng).unwrap()).collect()
}

fn random_file(rng: &mut StdRng) -> (Vec<RandomTensor>, Option<BTreeMap<String, String>>) {
    let count = rng.gen_range(0..7);
    let mut tensors: Vec<RandomTensor> = Vec::new();
    while tensors.len() < count {
        let name = random_name(rng);
        if name == "__metadata__" || tensors.iter().any(|t| t.name == name) {
            continue;
        }
        let dtype = *DTYPES.choose(rng).unwrap();
        let bits = codemerge::safetensors::dtype_bits(dtype).unwrap();
        let shape: Vec<u64> = loop {
            let rank = rng.gen_range(0..4);
            let shape: Vec<u64> = (0..rank).map(|_| rng.gen_range(0..5)).collect();
            if (shape.iter().product::<u64>() * bits).is_multiple_of(8) {
                break shape;
            }
        };
        let nbytes = shape.iter().product::<u64>() * bits / 8;
        let data = (0..nbytes).map(|_| rng.gen()).collect();
        tensors.push(RandomTensor {
            name,
            dtype,
            shape,
            data,
        });
    }
    let metadata = match rng.gen_range(0..3) {
        0 => None,
        n => Some(
            (0..n * 2 - 1)
                .map(|_| (random_name(rng), random_name(rng)))
                .collect::<BTreeMap<_, _>>(),
        ),
    };
    (tensors, metadata)
}

fn reference_serialize(
    tensors: &[RandomTensor],
    metadata: &Option<BTreeMap<String, String>>,
) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|t| {
            let shape = t.shape.iter().map(|&d| d as usize).collect();
            let view = TensorView::new(reference_dtype(t.dtype), shape, &t.data).unwrap();
            (t.name.clone(), view)
        })
        .collect();
    let metadata: Option<HashMap<String, String>> =
        metadata.as_ref().map(|m| m.clone().into_iter().collect());
    safetensors::serialize(views, metadata).unwrap()
}

/// What the reference crate reads from a file: name -> (dtype, shape, bytes), and metadata.
type Contents = (
    BTreeMap<String, (String, Vec<u64>, Vec<u8>)>,
    Option<BTreeMap<String, String>>,
);

fn reference_contents(file: &[u8]) -> Contents {
    let st = SafeTensors::deserialize(file).unwrap();
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let shape = view.shape().iter().map(|&d| d as u64).collect();
            (
                name,
                (view.dtype().to_string(), shape, view.data().to_vec()),
            )
        })
        .collect();
    let (_, metadata) = SafeTensors::read_metadata(file).unwrap();
    let metadata = metadata
        .metadata()
        .as_ref()
        .map(|m| m.clone().into_iter().collect());
    (tensors, metadata)
}

fn streamed_contents(file: &[u8], pieces: &[usize]) -> Contents {
    let (header, sink) = stream(file, pieces, Limits::default()).unwrap();
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    assert_eq!(
        sink.raw_header,
        &file[8..8 + n],
        "raw header differs from the file's"
    );
    assert_eq!(8 + n as u64 + header.data_bytes, file.len() as u64);
    assert_eq!(
        parse_header(&file[8..8 + n], &Limits::default()).unwrap(),
        header
    );
    let mut expected_begin = 0;
    for t in &header.tensors {
        assert_eq!(t.begin, expected_begin, "tensors not in offset order");
        expected_begin = t.end;
    }
    let tensors = header
        .tensors
        .iter()
        .zip(sink.data)
        .map(|(t, data)| (t.name.clone(), (t.dtype.clone(), t.shape.clone(), data)))
        .collect();
    (tensors, header.metadata)
}

#[test]
fn stream_reader_reads_random_reference_files_like_the_reference_crate() {
    let mut rng = StdRng::seed_from_u64(0x5afe);
    for case in 0..300 {
        let (tensors, metadata) = random_file(&mut rng);
        let file = reference_serialize(&tensors, &metadata);
        let expected = reference_contents(&file);
        assert_eq!(expected.0.len(), tensors.len());
        let random_piece = rng.gen_range(2..64);
        for pieces in [&[1][..], &[7], &[0], &[random_piece, 1, 3]] {
            assert_eq!(
                streamed_contents(&file, pieces),
                expected,
                "case {case}, pieces {pieces:?}"
            );
        }
    }
}

#[test]
fn build_header_files_are_read_back_by_the_reference_crate() {
    let mut rng = StdRng::seed_from_u64(0xb11d);
    for case in 0..300 {
        let (mut tensors, metadata) = random_file(&mut rng);
        tensors.shuffle(&mut rng);
        let specs: Vec<_> = tensors
            .iter()
            .map(|t| (t.name.clone(), t.dtype.to_string(), t.shape.clone()))
            .collect();
        let (prefix, infos) = build_header(&specs, metadata.as_ref()).unwrap();
        let mut file = prefix.clone();
        for (t, info) in tensors.iter().zip(&infos) {
            assert_eq!(info.name, t.name);
            assert_eq!(
                info.begin,
                (file.len() - prefix.len()) as u64,
                "case {case}"
            );
            file.extend_from_slice(&t.data);
        }
        let total: u64 = infos.iter().map(|t| t.nbytes()).sum();
        assert_eq!(file.len() as u64, prefix.len() as u64 + total);
        assert_eq!(prefix.len() % 8, 0);

        let (got, got_metadata) = reference_contents(&file);
        let want: BTreeMap<_, _> = tensors
            .iter()
            .map(|t| {
                (
                    t.name.clone(),
                    (t.dtype.to_string(), t.shape.clone(), t.data.clone()),
                )
            })
            .collect();
        assert_eq!(got, want, "case {case}");
        assert_eq!(got_metadata, metadata, "case {case}");
        assert_eq!(streamed_contents(&file, &[5]).0, want, "case {case}");
    }
}

#[test]
fn build_header_matches_reference_serialize_byte_for_byte_in_its_order() {
    let mut rng = StdRng::seed_from_u64(0xb17e);
    let mut compared = 0;
    for _ in 0..300 {
        let (mut tensors, metadata) = random_file(&mut rng);
        // With two or more metadata keys the reference writes its HashMap in random order.
        if metadata.as_ref().is_some_and(|m| m.len() > 1) {
            continue;
        }
        // The reference crate's layout order: alignment (dtype order) descending, then name.
        tensors.sort_by(|a, b| {
            reference_dtype(b.dtype)
                .cmp(&reference_dtype(a.dtype))
                .then(a.name.cmp(&b.name))
        });
        let reference = reference_serialize(&tensors, &metadata);
        let specs: Vec<_> = tensors
            .iter()
            .map(|t| (t.name.clone(), t.dtype.to_string(), t.shape.clone()))
            .collect();
        let (prefix, _) = build_header(&specs, metadata.as_ref()).unwrap();
        assert_eq!(
            String::from_utf8_lossy(&reference[..prefix.len()]),
            String::from_utf8_lossy(&prefix)
        );
        assert_eq!(&reference[..prefix.len()], &prefix[..]);
        compared += 1;
    }
    assert!(compared > 100, "only {compared} files compared");
}

/// One random corruption of a valid file's header JSON or bytes.
fn corrupt(rng: &mut StdRng, file: &[u8]) -> Vec<u8> {
    use serde_json::{json, Value};
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Map<String, Value> =
        serde_json::from_slice(&file[8..8 + n]).unwrap();
    let mut data = file[8 + n..].to_vec();
    let names: Vec<String> = header
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect();
    let pick = names.choose(rng).cloned();
    let mut json_suffix = String::new();
    let mut length_delta: i64 = 0;
    let odd = [
        json!(-1),
        json!(2.0),
        json!("3"),
        json!(null),
        json!(1u64 << 63),
        json!(u64::MAX),
        json!([]),
        json!({}),
        json!(true),
    ];
    match (rng.gen_range(0..14), pick) {
        (0, Some(name)) => {
            let i = rng.gen_range(0..2);
            let v = header[&name]["data_offsets"][i].as_i64().unwrap() + rng.gen_range(-2..=2);
            header[&name]["data_offsets"][i] = json!(v);
        }
        (1, Some(name)) => {
            let dtypes = [
                json!("f32"),
                json!("F33"),
                json!("C64"),
                json!(5),
                json!({"F32": null}),
                json!("BOOL"),
                json!("F4"),
                json!("U64"),
                json!(["F32"]),
            ];
            header[&name]["dtype"] = dtypes.choose(rng).unwrap().clone();
        }
        (2, Some(name)) => {
            let shape = header[&name]["shape"].as_array_mut().unwrap();
            match rng.gen_range(0..4) {
                0 => shape.push(json!(rng.gen_range(0..3))),
                1 => {
                    shape.pop();
                }
                2 if !shape.is_empty() => {
                    let i = rng.gen_range(0..shape.len());
                    shape[i] = odd.choose(rng).unwrap().clone();
                }
                _ => {
                    *shape = vec![
                        json!(1u64 << 32),
                        json!(1u64 << 32),
                        json!(rng.gen_range(0..2)),
                    ];
                }
            }
        }
        (3, _) => {
            let meta = header.entry("__metadata__").or_insert(json!({}));
            match meta.as_object_mut() {
                Some(m) if rng.gen() => {
                    m.insert("k".into(), odd.choose(rng).unwrap().clone());
                }
                _ => *meta = odd.choose(rng).unwrap().clone(),
            }
        }
        (4, _) => data.extend((0..rng.gen_range(1..4)).map(|_| rng.gen::<u8>())),
        (5, _) if !data.is_empty() => {
            let cut = rng.gen_range(1..=data.len().min(3));
            data.truncate(data.len() - cut);
        }
        (6, _) => {
            json_suffix = ["   ", "\n", "x", "}", ",", "\u{0}"]
                .choose(rng)
                .unwrap()
                .to_string()
        }
        (7, Some(name)) => {
            header[&name]["extra"] = json!(1);
        }
        (8, Some(name)) => {
            let field = ["dtype", "shape", "data_offsets"].choose(rng).unwrap();
            header[&name].as_object_mut().unwrap().remove(*field);
        }
        (9, Some(name)) => {
            let offs = header[&name]["data_offsets"].as_array_mut().unwrap();
            if rng.gen() {
                offs.push(json!(0));
            } else {
                offs.pop();
            }
        }
        (10, _) => length_delta = if rng.gen() { 1 } else { -1 },
        (11, Some(name)) => {
            header[&name] = odd.choose(rng).unwrap().clone();
        }
        (12, Some(name)) => {
            // Swap two tensors' offsets: same verdict only if they have the same size.
            if let Some(other) = names.choose(rng) {
                let a = header[&name]["data_offsets"].clone();
                let b = header[other]["data_offsets"].clone();
                header[&name]["data_offsets"] = b;
                header[other]["data_offsets"] = a;
            }
        }
        (_, _) => {
            let name = random_name(rng);
            if name != "__metadata__" && !header.contains_key(&name) {
                header.insert(
                    name,
                    json!({"dtype": "U8", "shape": [1], "data_offsets": [0, 1]}),
                );
            }
        }
    }
    let mut json = serde_json::to_vec(&header).unwrap();
    json.extend_from_slice(json_suffix.as_bytes());
    let mut out = file_with_header(&json, &data);
    let len = (json.len() as i64 + length_delta).max(0) as u64;
    out[..8].copy_from_slice(&len.to_le_bytes());
    out
}

#[test]
fn corrupted_files_get_the_reference_crates_verdict() {
    let mut rng = StdRng::seed_from_u64(0xbad);
    let (mut accepted, mut rejected) = (0, 0);
    for case in 0..3000 {
        let (tensors, metadata) = random_file(&mut rng);
        let file = corrupt(&mut rng, &reference_serialize(&tensors, &metadata));
        let reference = reference_verdict(&file);
        let ours = stream(&file, &[0], Limits::default());
        let ours_bytewise = stream(&file, &[1], Limits::default());
        assert_eq!(
            ours.is_ok(),
            reference.is_ok(),
            "case {case}: reference {reference:?}, ours {:?}, file {:?}",
            ours.as_ref().map(|(h, _)| h.tensors.len()),
            String::from_utf8_lossy(&file)
        );
        // Same outcome and same kind of error whatever the piece size (only the count of
        // trailing bytes seen before stopping may differ).
        assert_eq!(
            ours.as_ref()
                .map(|(h, _)| h.clone())
                .map_err(std::mem::discriminant),
            ours_bytewise
                .as_ref()
                .map(|(h, _)| h.clone())
                .map_err(std::mem::discriminant),
            "case {case}: verdict depends on piece size: {:?} vs {:?}",
            ours.as_ref().err(),
            ours_bytewise.as_ref().err()
        );
        if let Ok((header, _)) = &ours {
            assert_eq!(Ok(header.tensors.len()), reference);
            accepted += 1;
        } else {
            rejected += 1;
        }
    }
    // Both outcomes must be well represented or the comparison proves little.
    assert!(
        accepted > 300 && rejected > 1000,
        "accepted {accepted}, rejected {rejected}"
    );
}
