//! `ties` trimming finds each cut by one band pass over a sample-placed band, or, when the band
//! misses or outgrows `--trim-memory-bytes`, by exact radix passes. Both must give the same
//! bytes: the same checkpoints merged by a default server (bands) and by one with no trimming
//! memory (every cut by passes), compared byte for byte, with the metrics showing which way
//! each server went. The numpy references of `scripts/e2e_test.py` check the values.
//!
//! The tensors cover the band's cases: sampled groups (above 65,536 elements) of F32, BF16 and
//! F64 across several chunks; many equal magnitudes straddling the cut across chunks; chunks
//! equal to the base's (counted as zeros, not read) where the cut is 0; and small tensors held
//! whole.

use crate::common::*;
use serde_json::json;

use codemerge::math::rng::Rng;

fn tensor(name: &str, dtype: safetensors::Dtype, values: &[f64]) -> T {
    let data = match dtype {
        safetensors::Dtype::F32 => values
            .iter()
            .flat_map(|&v| (v as f32).to_le_bytes())
            .collect(),
        safetensors::Dtype::F64 => values.iter().flat_map(|&v| v.to_le_bytes()).collect(),
        safetensors::Dtype::BF16 => values
            .iter()
            .flat_map(|&v| (((v as f32).to_bits() >> 16) as u16).to_le_bytes())
            .collect(),
        _ => unreachable!("float dtypes only"),
    };
    T {
        name: name.into(),
        dtype,
        shape: vec![values.len()],
        data,
    }
}

/// `n` base values (the same in every model) plus, in a checkpoint, a delta from `d`.
fn values(base: &mut Rng, rng: &mut Rng, n: usize, d: Option<fn(&mut Rng) -> f64>) -> Vec<f64> {
    (0..n)
        .map(|_| base.normal() * 0.02 + d.map_or(0.0, |d| d(rng)))
        .collect()
}

/// 2% of the deltas exactly 0, the others N(0, 1e-6).
fn normal(r: &mut Rng) -> f64 {
    if r.below(50) == 0 {
        0.0
    } else {
        r.normal() * 1e-3
    }
}

/// Quarter steps in [-1, 1]: many equal magnitudes at any cut.
fn steps(r: &mut Rng) -> f64 {
    (r.below(9) as f64 - 4.0) * 0.25
}

/// The base (i = None) and checkpoints 0..3.
fn model(i: Option<usize>) -> Vec<u8> {
    use safetensors::Dtype::{BF16, F32, F64};
    let (base, rng) = (&mut Rng::new(7), &mut Rng::new(100 + i.unwrap_or(0) as u64));
    let d = |f: fn(&mut Rng) -> f64| i.map(|_| f);
    // Checkpoint 0 leaves the last tensor as the base has it: its chunks are the base's.
    let frozen = if i == Some(0) { None } else { d(normal) };
    let tensors = [
        // 1.5M elements: two 4 MiB chunks, sampled.
        tensor("a.dense", F32, &values(base, rng, 1_500_000, d(normal))),
        // On a base of 0, so that equal steps are equal magnitudes; across chunks.
        tensor(
            "b.steps",
            F32,
            &(0..1_200_000)
                .map(|_| d(steps).map_or(0.0, |f| f(rng)))
                .collect::<Vec<_>>(),
        ),
        tensor("c.bf16", BF16, &values(base, rng, 600_000, d(normal))),
        tensor("d.f64", F64, &values(base, rng, 300_000, d(normal))),
        tensor("e.small", F32, &values(base, rng, 1_000, d(normal))),
        tensor(
            "f.frozen_in_one",
            F32,
            &values(base, rng, 1_100_000, frozen),
        ),
    ];
    safetensors_file(&tensors)
}

async fn loaded(extra: &[&str]) -> (tempfile::TempDir, Server) {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), extra);
    let c = client();
    create(&c, &s, "t", json!({"fingerprint_dim": 2})).await;
    let r = c
        .put(s.url("/v1/codebooks/t/base"))
        .body(model(None))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "base: {}", r.status());
    for i in 0..3 {
        let (st, body) = upload(&c, &s, "t", entry_form(&[i as f32, 1.0], model(Some(i)))).await;
        assert_eq!(st, 201, "{body}");
    }
    (dir, s)
}

#[tokio::test]
async fn band_and_radix_passes_give_the_same_bytes() {
    let (_a, bands) = loaded(&["--merge-cache-bytes", "0"]).await;
    let (_b, passes) = loaded(&["--merge-cache-bytes", "0", "--trim-memory-bytes", "0"]).await;
    let c = client();
    let sel = json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": [1, 0.6, 0.4], "method": "ties"});
    let cases = [
        json!({"density": 0.5}),
        json!({"density": 0.1, "scale": 0.85, "renormalize": false}),
        json!({"density": 0.9}),
        // One cut over the F32 and BF16 tensors (F64 keys are another width).
        json!({"density": 0.4, "trim": "model", "tensors": ["a.*", "b.*", "c.*", "e.*", "f.*"]}),
        json!({"density": 0.5, "tensors": ["f.*"]}),
    ];
    for extra in cases {
        let mut req = sel.clone();
        req.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let (_, want) = merge_bytes(&c, &passes, "t", req.clone()).await;
        let (_, got) = merge_bytes(&c, &bands, "t", req.clone()).await;
        assert!(got == want, "{req}: the band and the radix passes differ");
        // The merge really trimmed: the output is not the density-1 merge.
        let mut full = req.clone();
        full["density"] = json!(1.0);
        let (_, untrimmed) = merge_bytes(&c, &bands, "t", full).await;
        assert!(untrimmed != got, "{req}: trimming changed nothing");
    }
    // Every cut the bands found (the density-1 merges need none); with no trimming memory every
    // band outgrew it and the radix passes found all of them.
    let band_cuts = metric(&c, &bands, "codemerge_trim_cuts_total{way=\"band\"}").await;
    let passes_there = metric(&c, &bands, "codemerge_trim_cuts_total{way=\"passes\"}").await;
    let radix_cuts = metric(&c, &passes, "codemerge_trim_cuts_total{way=\"passes\"}").await;
    let band_there = metric(&c, &passes, "codemerge_trim_cuts_total{way=\"band\"}").await;
    // 3 inputs x (6 tensors x 3 per-tensor cases + 1 model group + 1 tensor), less the cuts
    // density alone decides (none here: every group has more than 10 elements).
    let cuts = 3.0 * (6.0 * 3.0 + 1.0 + 1.0);
    assert_eq!((band_cuts, passes_there), (cuts, 0.0));
    // Without trimming memory no band is even tried.
    assert_eq!((radix_cuts, band_there), (cuts, 0.0));
}
