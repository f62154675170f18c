//! Safetensors files made and read with the reference crate, and the worked example's
//! checkpoints and fingerprints.

/// A tensor for [`safetensors_file`]: name, dtype, shape, little-endian bytes.
pub struct T {
    pub name: String,
    pub dtype: safetensors::Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

pub fn f32_tensor(name: &str, values: &[f32]) -> T {
    T {
        name: name.into(),
        dtype: safetensors::Dtype::F32,
        shape: vec![values.len()],
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

pub fn i64_tensor(name: &str, values: &[i64]) -> T {
    T {
        name: name.into(),
        dtype: safetensors::Dtype::I64,
        shape: vec![values.len()],
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// Serialises with the reference crate.
pub fn safetensors_file(tensors: &[T]) -> Vec<u8> {
    safetensors_file_with(tensors, &[])
}

/// Serialises with the reference crate, with `metadata` as the `__metadata__` (none if empty).
pub fn safetensors_file_with(tensors: &[T], metadata: &[(&str, &str)]) -> Vec<u8> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|t| {
            (
                t.name.clone(),
                safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.data).unwrap(),
            )
        })
        .collect();
    let metadata = (!metadata.is_empty()).then(|| {
        metadata
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    });
    safetensors::serialize(views, metadata).unwrap()
}

/// Reads an F32 tensor of a safetensors file with the reference crate.
pub fn read_f32(file: &[u8], name: &str) -> Vec<f32> {
    let st = safetensors::SafeTensors::deserialize(file).expect("a valid safetensors file");
    let t = st.tensor(name).expect("the tensor is there");
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// The worked example's checkpoints and base (the numbers of README.md's walk with curl), one
/// tensor `w`, plus an integer tensor `steps` that is copied, never merged; and five
/// fingerprints.
pub const W: [[f32; 6]; 3] = [
    [1.0, -1.0, 1.0, 0.5, 2.0, -1.5],
    [0.0, -0.25, 1.5, -0.5, 2.0, -0.5],
    [0.75, 0.5, 0.5, 0.25, 2.0, -2.0],
];
pub const BASE: [f32; 6] = [0.5, -0.5, 1.0, 0.0, 2.0, -1.0];
pub const FP: [[f32; 3]; 5] = [
    [1.0, 0.0, 2.0],
    [0.0, 1.0, 1.0],
    [2.0, 1.0, 0.0],
    [1.0, 1.0, 1.0],
    [3.0, 0.0, 1.0],
];

pub fn example_checkpoint(i: usize) -> Vec<u8> {
    safetensors_file(&[
        f32_tensor("w", &W[i % 3]),
        i64_tensor("steps", &[i as i64, 7]),
    ])
}

pub fn assert_close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "lengths differ: {got:?} vs {want:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= tol,
            "element {i}: got {g}, want {w} (all: {got:?})"
        );
    }
}
