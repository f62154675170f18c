//! One codebook's life on a server, the same on every engine set: what the tests that compare
//! engines run on each and compare byte for byte.

use serde_json::json;

use super::*;

/// Checkpoints with a frozen tensor (the same bytes in every entry: one shared chunk), a
/// tensor over the 4 MiB chunk size (two chunks), and a small moving one.
pub fn checkpoint(i: usize) -> Vec<u8> {
    let frozen: Vec<f32> = (0..3000).map(|j| j as f32 * 0.25).collect();
    let big: Vec<f32> = (0..1_200_000)
        .map(|j| ((j * 7 + i * 13) % 101) as f32 - 50.0)
        .collect();
    let head: Vec<f32> = (0..16).map(|j| (i * 16 + j) as f32 * 0.5 - 3.0).collect();
    safetensors_file(&[
        f32_tensor("backbone.frozen", &frozen),
        f32_tensor("backbone.big", &big),
        f32_tensor("head", &head),
    ])
}

/// The life of a codebook on `s`: create, base, four entries, a `ties` and a
/// `sign_consistent` merge, every download, a delete. Returns every answer's bytes.
pub async fn life(c: &reqwest::Client, s: &Server) -> Vec<Vec<u8>> {
    create(
        c,
        s,
        "car",
        json!({"preset": "paper", "fingerprint_dim": 3, "lambda": 0.5}),
    )
    .await;
    let r = c
        .put(s.url("/v1/codebooks/car/base"))
        .body(checkpoint(99))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    for (i, fp) in FP.iter().enumerate().take(4) {
        let (st, body) = upload(c, s, "car", entry_form(fp, checkpoint(i))).await;
        assert_eq!(st, 201, "{body}");
    }
    let mut answers = Vec::new();
    for method in ["ties", "sign_consistent"] {
        answers.push(
            merge_bytes(c, s, "car", json!({"k": 3, "method": method}))
                .await
                .1,
        );
    }
    for seq in 1..=4 {
        let got = get_bytes(c, s, &format!("/v1/codebooks/car/entries/{seq}/checkpoint")).await;
        assert!(
            got == checkpoint(seq as usize - 1),
            "entry {seq} byte for byte"
        );
        answers.push(got);
    }
    answers.push(get_bytes(c, s, "/v1/codebooks/car/base").await);
    let r = c
        .delete(s.url("/v1/codebooks/car/entries/2"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    answers
}

/// A server on the embedded engines and one on `other`, each with its own data directory,
/// after the same [`life`], whose answers must be the same byte for byte.
pub struct Twins {
    pub embedded: Server,
    pub embedded_dir: tempfile::TempDir,
    pub other: Server,
    pub other_dir: tempfile::TempDir,
}

pub async fn twins(c: &reqwest::Client, other: &Engine) -> Twins {
    let (embedded_dir, other_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let embedded = Engine::Files.start(embedded_dir.path());
    let on_other = other.start(other_dir.path());
    let want = life(c, &embedded).await;
    assert_eq!(
        life(c, &on_other).await,
        want,
        "the same answers, byte for byte"
    );
    Twins {
        embedded,
        embedded_dir,
        other: on_other,
        other_dir,
    }
}
