//! Compressed chunks (`--compress zstd`; `store::codec`): an adaptation
//! trajectory is stored at a fraction of its bytes, every download is the bytes pushed, also
//! after the entries its chunks are deltas of were evicted or deleted and after `kill -9`,
//! merges give the bytes a server storing raw chunks gives, and deleting everything leaves no
//! chunk behind.

use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::common::*;

const ZSTD: &[&str] = &["--compress", "zstd"];

/// A checkpoint of a trajectory: `w` (F32, 6 MiB: two chunks), a BF16 tensor moved with it, and
/// a step counter (I64, stored raw).
fn step_file(w: &[f32], step: i64) -> Vec<u8> {
    let bf16: Vec<u8> = w[..4096]
        .iter()
        .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
        .collect();
    let t = |name: &str, dtype: &str, shape: Vec<usize>, data: Vec<u8>| {
        let view = safetensors::tensor::TensorView::new(
            match dtype {
                "F32" => safetensors::Dtype::F32,
                "BF16" => safetensors::Dtype::BF16,
                _ => safetensors::Dtype::I64,
            },
            shape,
            Box::leak(data.into_boxed_slice()),
        )
        .unwrap();
        (name.to_string(), view)
    };
    let w_bytes: Vec<u8> = w.iter().flat_map(|x| x.to_le_bytes()).collect();
    let tensors = vec![
        t("w", "F32", vec![w.len()], w_bytes),
        t("h", "BF16", vec![4096], bf16),
        t("step", "I64", vec![1], step.to_le_bytes().to_vec()),
    ];
    safetensors::tensor::serialize(tensors, None).unwrap()
}

/// The base and `steps` checkpoints, each weight moved by about `rel` of itself per step.
fn trajectory(steps: usize, rel: f32) -> (Vec<u8>, Vec<Vec<u8>>) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut w: Vec<f32> = (0..(3 << 19))
        .map(|_| rng.gen_range(-0.05f32..0.05))
        .collect();
    let base = step_file(&w, 0);
    let mut out = Vec::new();
    for step in 1..=steps {
        for x in w.iter_mut() {
            *x *= 1.0 + rel * rng.gen_range(-1.7f32..1.7);
        }
        out.push(step_file(&w, step as i64));
    }
    (base, out)
}

async fn put_base(c: &reqwest::Client, s: &Server, name: &str, file: Vec<u8>) {
    let r = c.put(s.url(&format!("/v1/codebooks/{name}/base")));
    let r = r.body(file).send().await.unwrap();
    assert!(r.status().is_success(), "{}", r.status());
}

async fn stats(c: &reqwest::Client, s: &Server, name: &str) -> Value {
    let (st, body) = get_json(c, s, &format!("/v1/codebooks/{name}")).await;
    assert_eq!(st, 200, "{body}");
    body["stats"].clone()
}

/// Pushes base and trajectory into codebook `tr` (capacity 4, oldest evicted), so that the
/// newest entries are deltas of evicted ones; returns the seqs kept.
async fn push_all(c: &reqwest::Client, s: &Server, base: &[u8], steps: &[Vec<u8>]) -> Vec<u64> {
    let cfg = json!({"fingerprint_dim": 2, "capacity": 4, "eviction": "oldest"});
    create(c, s, "tr", cfg).await;
    put_base(c, s, "tr", base.to_vec()).await;
    for (i, f) in steps.iter().enumerate() {
        let (st, body) = upload(c, s, "tr", entry_form(&[i as f32, 1.0], f.clone())).await;
        assert_eq!(st, 201, "{body}");
    }
    let (_, list) = get_json(c, s, "/v1/codebooks/tr/entries").await;
    seqs_of(&list["entries"])
}

#[tokio::test]
async fn a_trajectory_is_stored_compressed_and_read_back_exactly() {
    let (base, steps) = trajectory(9, 1e-5);
    let c = client();
    let raw_dir = tempfile::tempdir().unwrap();
    let raw = Server::start_with(raw_dir.path(), &["--compress", "none"]);
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), ZSTD);
    let kept = push_all(&c, &s, &base, &steps).await;
    assert_eq!(kept, vec![6, 7, 8, 9]);
    assert_eq!(push_all(&c, &raw, &base, &steps).await, kept);

    // Stored bytes: a fraction of the logical with compression, all of it without.
    let (z, r) = (stats(&c, &s, "tr").await, stats(&c, &raw, "tr").await);
    let ratio =
        |b: &Value| b["stored_bytes"].as_f64().unwrap() / b["logical_bytes"].as_f64().unwrap();
    assert_eq!(z["logical_bytes"], r["logical_bytes"]);
    assert!(ratio(&r) > 0.99, "{r}");
    assert!(ratio(&z) < 0.5, "compressed: {z}");

    // Every entry and the base read back as pushed; merges give the raw server's bytes.
    for (seq, want) in kept.iter().zip(&steps[5..]) {
        let path = format!("/v1/codebooks/tr/entries/{seq}/checkpoint");
        assert!(get_bytes(&c, &s, &path).await == *want, "entry {seq}");
    }
    assert!(get_bytes(&c, &s, "/v1/codebooks/tr/base").await == base);
    for req in [
        json!({"k": 4}),
        json!({"k": 3, "method": "ties", "density": 0.5}),
        json!({"k": 4, "method": "linear", "strategy": "recent", "weights": "uniform"}),
    ] {
        let (_, a) = merge_bytes(&c, &s, "tr", req.clone()).await;
        let (_, b) = merge_bytes(&c, &raw, "tr", req.clone()).await;
        assert!(a == b, "merge {req} differs from the raw server's");
    }

    // Delete all but the newest, kill -9, start again: the newest still reads back exactly.
    for seq in &kept[..3] {
        assert_eq!(
            delete(&c, &s, &format!("/v1/codebooks/tr/entries/{seq}")).await,
            204
        );
    }
    s.kill9();
    let s = Server::start_with(dir.path(), ZSTD);
    let path = "/v1/codebooks/tr/entries/9/checkpoint";
    assert!(get_bytes(&c, &s, path).await == steps[8]);
    assert!(get_bytes(&c, &s, "/v1/codebooks/tr/base").await == base);

    // Nothing needs any chunk once the codebook is gone.
    assert_eq!(delete(&c, &s, "/v1/codebooks/tr").await, 204);
    assert!(
        chunk_files(dir.path()).is_empty(),
        "{:?}",
        chunk_files(dir.path())
    );
}

/// The read-backs of compressed uploads compare the CRC each upload took of the bytes it
/// hashed (the decoded bytes, whatever form is stored): a trajectory of deltas is read back
/// without one BLAKE3 hash, and its downloads within the window check nothing more.
#[tokio::test]
async fn compressed_uploads_are_read_back_by_the_crcs_of_their_bytes() {
    let (base, steps) = trajectory(3, 1e-5);
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), ZSTD);
    let kept = push_all(&c, &s, &base, &steps).await;
    assert_eq!(kept, vec![1, 2, 3]);
    let z = stats(&c, &s, "tr").await;
    let stored = z["stored_bytes"].as_f64().unwrap();
    assert!(
        stored < 0.5 * z["logical_bytes"].as_f64().unwrap(),
        "frames stored: {z}"
    );
    let checks = || chunk_checks(&c, &s);
    let written = chunk_files(dir.path()).len() as f64;
    assert!(
        eventually_async(std::time::Duration::from_secs(10), || async {
            checks().await == (0.0, written)
        })
        .await,
        "the read-backs' checks of {written} chunk files: {:?}",
        checks().await
    );
    for (seq, want) in kept.iter().zip(&steps) {
        let path = format!("/v1/codebooks/tr/entries/{seq}/checkpoint");
        assert!(get_bytes(&c, &s, &path).await == *want, "entry {seq}");
    }
    assert_eq!(checks().await, (0.0, written), "within the window: nothing");
}

/// A server started with `--compress none` on a directory of compressed chunks reads them, and
/// what it stores deduplicated against them stays readable after the entries that wrote them go.
#[tokio::test]
async fn compressed_chunks_outlive_their_writer_under_compress_none() {
    let (base, steps) = trajectory(3, 1e-5);
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), ZSTD);
    let cfg = json!({"fingerprint_dim": 2, "capacity": 10});
    create(&c, &s, "a", cfg.clone()).await;
    put_base(&c, &s, "a", base.clone()).await;
    for (i, f) in steps.iter().enumerate() {
        let (st, _) = upload(&c, &s, "a", entry_form(&[i as f32, 1.0], f.clone())).await;
        assert_eq!(st, 201);
    }
    s.stop();
    let s = Server::start_with(dir.path(), &["--compress", "none"]);
    // The same checkpoint into another codebook: its chunks are the stored frames.
    create(&c, &s, "b", cfg).await;
    let (st, _) = upload(&c, &s, "b", entry_form(&[0.0, 1.0], steps[2].clone())).await;
    assert_eq!(st, 201);
    assert_eq!(delete(&c, &s, "/v1/codebooks/a").await, 204);
    let got = get_bytes(&c, &s, "/v1/codebooks/b/entries/1/checkpoint").await;
    assert!(got == steps[2]);
}

/// Sets the storage format version recorded in a stopped server's index, returning the old one.
fn set_format(dir: &std::path::Path, version: &str) -> String {
    use codemerge::store::{Index, Op, SledIndex};
    let index = SledIndex::open(&dir.join("index")).unwrap();
    let old = index.get(b"meta/format").unwrap().unwrap();
    index
        .commit(vec![Op::Put(b"meta/format".to_vec(), version.into())])
        .unwrap();
    String::from_utf8(old).unwrap()
}

/// A format-1 data directory (raw chunks only, as every server before compression wrote them)
/// opens, is upgraded to format 2, reads back byte for byte, and stores its next entries as
/// deltas of the old raw chunks; a directory of a newer format is refused.
#[tokio::test]
async fn a_format_1_directory_is_upgraded_and_its_raw_chunks_serve_as_references() {
    let (base, steps) = trajectory(3, 1e-5);
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), &["--compress", "none"]);
    create(&c, &s, "v1", json!({"fingerprint_dim": 2, "capacity": 10})).await;
    put_base(&c, &s, "v1", base.clone()).await;
    for (i, f) in steps[..2].iter().enumerate() {
        let (st, _) = upload(&c, &s, "v1", entry_form(&[i as f32, 1.0], f.clone())).await;
        assert_eq!(st, 201);
    }
    let raw_stored = stats(&c, &s, "v1").await["stored_bytes"].as_u64().unwrap();
    s.stop();
    assert_eq!(set_format(dir.path(), "1"), "2");

    let s = Server::start_with(dir.path(), ZSTD);
    for (seq, want) in [(1, &steps[0]), (2, &steps[1])] {
        let path = format!("/v1/codebooks/v1/entries/{seq}/checkpoint");
        assert!(get_bytes(&c, &s, &path).await == *want, "entry {seq}");
    }
    let (st, body) = upload(&c, &s, "v1", entry_form(&[2.0, 1.0], steps[2].clone())).await;
    assert_eq!(st, 201, "{body}");
    let added = body["stored_bytes"].as_u64().unwrap();
    assert!(
        added * 2 < steps[2].len() as u64,
        "the new entry as deltas of the raw ones: {added} bytes stored for {}",
        steps[2].len()
    );
    assert!(stats(&c, &s, "v1").await["stored_bytes"].as_u64().unwrap() < raw_stored + added + 1);
    assert!(get_bytes(&c, &s, "/v1/codebooks/v1/entries/3/checkpoint").await == steps[2]);
    s.stop();
    assert_eq!(set_format(dir.path(), "3"), "2", "upgraded in place");
    let refused = refused_to_serve(dir.path(), &[], &[]);
    assert!(refused.contains("format version 3"), "{refused}");
}

/// A side file of a directory upload whose bytes are a chunk another codebook stored as a delta:
/// the entry takes that chunk's stored form, and with it the references it needs, so deleting
/// the other codebook and sweeping (a restart) leaves the side file readable.
#[tokio::test]
async fn a_side_file_stored_as_another_entrys_delta_keeps_its_references() {
    use reqwest::multipart::{Form, Part};
    let (base, steps) = trajectory(2, 1e-5);
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), ZSTD);
    create(&c, &s, "a", json!({"fingerprint_dim": 2, "capacity": 10})).await;
    put_base(&c, &s, "a", base.clone()).await;
    for (i, f) in steps.iter().enumerate() {
        let (st, body) = upload(&c, &s, "a", entry_form(&[i as f32, 1.0], f.clone())).await;
        assert_eq!(st, 201, "{body}");
    }
    // The first chunk of `w` in the newest entry, stored as a delta of the one before.
    let (header_len, header) = safetensors::SafeTensors::read_metadata(&steps[1]).unwrap();
    let w = header.info("w").unwrap();
    let start = 8 + header_len + w.data_offsets.0;
    let side = steps[1][start..start + codemerge::codebook::CHUNK_BYTES].to_vec();
    let frames = || -> usize {
        let files = chunk_files(dir.path());
        files
            .iter()
            .filter(|p| std::fs::read(p).unwrap().starts_with(&[0xff; 4]))
            .count()
    };
    assert!(frames() > 0, "nothing was stored as a frame");

    create(&c, &s, "b", json!({"fingerprint_dim": 2, "capacity": 10})).await;
    let part = |name: &str, bytes: Vec<u8>| {
        let p = Part::bytes(bytes).file_name(name.to_string());
        p.mime_str("application/octet-stream").unwrap()
    };
    let form = Form::new()
        .text("fingerprint", "[1.0, 0.0]")
        .part(
            "checkpoint",
            part("model.safetensors", step_file(&[0.5; 4096], 7)),
        )
        .part("file", part("blob.bin", side.clone()));
    let (st, body) = upload(&c, &s, "b", form).await;
    assert_eq!(st, 201, "{body}");

    assert_eq!(delete(&c, &s, "/v1/codebooks/a").await, 204);
    s.stop();
    let s = Server::start_with(dir.path(), ZSTD);
    let got = get_bytes(&c, &s, "/v1/codebooks/b/entries/1/files/blob.bin").await;
    assert!(got == side, "the side file no longer reads back");
    assert_eq!(delete(&c, &s, "/v1/codebooks/b").await, 204);
    assert!(chunk_files(dir.path()).is_empty());
}
