//! Under a memory budget, cold codebooks' leverage state is dropped and rebuilt from disk on
//! next use, with the same scores.

use codemerge::codebook::config::ConfigRequest;
use codemerge::codebook::ingest::EntryUpload;
use codemerge::codebook::query::LeverageOverrides;
use codemerge::codebook::Limits;
use codemerge::math::rng::Rng;

fn checkpoint(x: f32) -> Vec<u8> {
    let data: Vec<u8> = [x, -x, 2.0 * x]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![3], &data).unwrap();
    safetensors::serialize([("w".to_string(), view)], None).unwrap()
}

#[test]
fn a_dropped_codebook_is_rebuilt_with_the_same_scores_and_memory_stays_in_budget() {
    let dir = tempfile::tempdir().unwrap();
    let d = 64;
    // 40 entries: each a fingerprint (4 d bytes, and 32 for its place in the row list and
    // its reference counts), a seq and a score (8 bytes each).
    let per_codebook = 40 * (4 * d + 32 + 8 + 8);
    let limits_budget = (per_codebook * 3 / 2) as u64;
    let limits = Limits {
        memory_budget_bytes: limits_budget,
        ..Limits::default()
    };
    let (_app, svc) = codemerge::open_app(
        &codemerge::store::Storage::embedded(dir.path()),
        limits,
        Default::default(),
        Default::default(),
    )
    .unwrap();
    let mut rng = Rng::new(7);
    let names = ["cold-a", "cold-b", "cold-c"];
    for name in names {
        let req: ConfigRequest =
            serde_json::from_value(serde_json::json!({"fingerprint_dim": d})).unwrap();
        svc.create_codebook(name, req).unwrap();
        for i in 0..40 {
            let z: Vec<f32> = (0..d).map(|_| rng.normal() as f32).collect();
            let mut up = EntryUpload::new(&svc, name).unwrap();
            up.part(
                "fingerprint",
                false,
                serde_json::to_string(&z).unwrap().as_bytes(),
            )
            .unwrap();
            up.files.checkpoint_start(None).unwrap();
            up.files.checkpoint_data(&checkpoint(i as f32)).unwrap();
            up.files.checkpoint_end().unwrap();
            up.finish().unwrap();
        }
    }
    let scores = |name: &str| -> Vec<f64> {
        let body = svc
            .leverage_json(name, &LeverageOverrides::default(), None)
            .unwrap();
        let r: serde_json::Value = serde_json::from_slice(&body).unwrap();
        let scores = r["scores"].as_array().unwrap();
        scores
            .iter()
            .map(|s| s["score"].as_f64().unwrap())
            .collect()
    };
    let first: Vec<Vec<f64>> = names.iter().map(|n| scores(n)).collect();
    assert!(first.iter().all(|s| s.len() == 40));
    // Round robin: each use drops the least recently used other codebook.
    for round in 0..3 {
        for (i, name) in names.iter().enumerate() {
            assert_eq!(
                scores(name),
                first[i],
                "round {round}, {name}: a rebuilt codebook scores the same"
            );
            // The codebook in use is never dropped; the others are kept within the budget.
            let held = svc.resident_state_bytes();
            let in_use = svc
                .memory()
                .into_iter()
                .find(|m| m.name == *name)
                .map(|m| m.fingerprint_bytes + m.engine_bytes)
                .unwrap();
            assert!(
                in_use > 0 && held <= limits_budget + in_use,
                "held {held} bytes with a budget of {limits_budget} and {in_use} in use"
            );
        }
    }
    // The fingerprint endpoint and deletes also reload what they need.
    let z = svc.fingerprint("cold-a", 3).unwrap();
    assert_eq!(z.len(), d);
    svc.delete_entry("cold-b", 5).unwrap();
    assert_eq!(scores("cold-b").len(), 39);
}
