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
    let per_codebook = 40 * (4 * d + 8); // fingerprints and seqs of 40 entries
    let limits = Limits {
        memory_budget_bytes: (per_codebook * 3 / 2) as u64,
        ..Limits::default()
    };
    let (_app, svc) =
        codemerge::open_app(dir.path(), limits, Default::default(), Default::default()).unwrap();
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
            up.checkpoint_start().unwrap();
            up.checkpoint_data(&checkpoint(i as f32)).unwrap();
            up.checkpoint_end().unwrap();
            up.finish().unwrap();
        }
    }
    let scores = |name: &str| -> Vec<f64> {
        let r = svc
            .leverage(name, &LeverageOverrides::default(), None)
            .unwrap();
        r.scores.iter().map(|s| s.score).collect()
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
            let held = svc.resident_state_bytes();
            assert!(
                held <= (2 * per_codebook) as u64,
                "held {held} bytes with a budget of {}",
                per_codebook * 3 / 2
            );
        }
    }
    // The fingerprint endpoint and deletes also reload what they need.
    let z = svc.fingerprint("cold-a", 3).unwrap();
    assert_eq!(z.len(), d);
    svc.delete_entry("cold-b", 5).unwrap();
    assert_eq!(scores("cold-b").len(), 39);
}
