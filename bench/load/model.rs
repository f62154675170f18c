//! What the driver uploads: safetensors files of F32 tensors written by hand, and N(0, 1/d')
//! fingerprints of d' = 1024 as little-endian f32 bytes.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use reqwest::multipart::{Form, Part};

pub const DIM: usize = 1024;

/// Every checkpoint of a [`Model`] differs from every other in one value of each run of this
/// many values (4 KiB), so in every chunk the server cuts (at most 4 MiB).
const STAMP_STRIDE: usize = 1024;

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

/// The fleet's checkpoints of one size: four F32 tensors of pseudo-random values in
/// ±[0.5, 1), made once; each checkpoint copies them and stamps its id every
/// [`STAMP_STRIDE`] values, so that no two share a chunk and nothing deduplicates.
pub struct Model {
    file: Vec<u8>,
    data_start: usize,
}

impl Model {
    pub fn new(mib: usize) -> Model {
        let per_tensor = (mib << 18) / 4;
        let tensors: Vec<(String, usize)> = (0..4)
            .map(|t| (format!("layer{t}.weight"), per_tensor))
            .collect();
        let mut file = f32_head(&tensors);
        let data_start = file.len();
        let mut bits = vec![0u32; 4 * per_tensor];
        StdRng::seed_from_u64(7).fill(&mut bits[..]);
        // A sign, a fixed exponent (2^-1) and random mantissa bits: always finite.
        file.extend(
            bits.iter()
                .flat_map(|b| ((b & 0x807f_ffff) | 0x3f00_0000).to_le_bytes()),
        );
        Model { file, data_start }
    }

    /// Checkpoint `id` (< 2^24, so that each stamp is a distinct f32).
    pub fn checkpoint(&self, id: u64) -> Vec<u8> {
        let mut file = self.file.clone();
        let stamp = (id as f32 / 1024.0).to_le_bytes();
        for at in (self.data_start..file.len()).step_by(4 * STAMP_STRIDE) {
            file[at..at + 4].copy_from_slice(&stamp);
        }
        file
    }

    pub fn mib(&self) -> f64 {
        self.file.len() as f64 / (1 << 20) as f64
    }
}
