//! What the driver uploads: safetensors files of F32 tensors written by hand, and N(0, 1/d')
//! fingerprints of d' = 1024 as little-endian f32 bytes.

use rand::rngs::StdRng;
use rand::Rng;
use reqwest::multipart::{Form, Part};

pub const DIM: usize = 1024;

/// The head of a safetensors file of F32 tensors laid out one after the other: the 8-byte
/// length and the JSON header, padded with spaces to a multiple of 8.
fn f32_head(tensors: &[(String, usize)]) -> Vec<u8> {
    let mut offset = 0;
    let fields: Vec<String> = tensors
        .iter()
        .map(|(name, len)| {
            let (from, to) = (offset, offset + 4 * len);
            offset = to;
            format!(r#""{name}":{{"dtype":"F32","shape":[{len}],"data_offsets":[{from},{to}]}}"#)
        })
        .collect();
    let mut header = format!("{{{}}}", fields.join(",")).into_bytes();
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header);
    out
}

/// The serving phases' checkpoint: one tensor `w` of 16 values.
pub fn tiny_checkpoint(i: u64) -> Vec<u8> {
    let mut out = f32_head(&[("w".into(), 16)]);
    out.extend((0..16).flat_map(|j| ((i * 16 + j) as f32).to_le_bytes()));
    out
}

/// A fingerprint drawn from N(0, 1/d') by Box-Muller.
pub fn fingerprint(rng: &mut StdRng) -> Vec<u8> {
    let scale = 1.0 / (DIM as f32).sqrt();
    (0..DIM)
        .flat_map(|_| {
            let (u, v): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
            ((-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos() * scale).to_le_bytes()
        })
        .collect()
}

/// The multipart body of an entry upload.
pub fn entry_form(fingerprint: Vec<u8>, checkpoint: Vec<u8>) -> Form {
    Form::new()
        .part(
            "fingerprint",
            Part::bytes(fingerprint)
                .mime_str("application/octet-stream")
                .unwrap(),
        )
        .part(
            "checkpoint",
            Part::bytes(checkpoint)
                .file_name("c.safetensors")
                .mime_str("application/octet-stream")
                .unwrap(),
        )
}
