//! The fuzz targets' checks (fuzz/checks.rs) on stable, so CI fails when a past finding comes
//! back: every seed and regression input under fuzz/, then a few thousand random inputs made
//! by mutating the seeds. Long runs with libFuzzer: scripts/fuzz.sh.

#[path = "../../fuzz/checks.rs"]
mod checks;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The inputs of one target in fuzz/DIR/T: `seeds` (valid ones, the fuzzers' starting points)
/// or `regressions` (past findings).
fn inputs(dir: &str, target: &str) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    {
        let path = format!("{}/fuzz/{dir}/{target}", env!("CARGO_MANIFEST_DIR"));
        let mut files: Vec<_> = std::fs::read_dir(&path)
            .into_iter()
            .flatten()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        out.extend(files.iter().map(|f| std::fs::read(f).unwrap()));
    }
    out
}

/// A few random edits: flip, insert, delete, truncate, or splice in an interesting number.
fn mutate(rng: &mut StdRng, input: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..rng.gen_range(1..4) {
        let at = if v.is_empty() {
            0
        } else {
            rng.gen_range(0..v.len())
        };
        match rng.gen_range(0..6) {
            0 if !v.is_empty() => v[at] ^= 1 << rng.gen_range(0..8),
            1 => v.insert(at, rng.gen()),
            2 if !v.is_empty() => {
                v.remove(at);
            }
            3 => v.truncate(at),
            4 if !v.is_empty() => {
                v[at] = *[b'"', b',', b'{', b'}', b'[', b'0', b'-', 0, 0xff]
                    .get(rng.gen_range(0..9))
                    .unwrap()
            }
            _ => {
                let n: u64 = *[0, 1, 7, 8, 255, u32::MAX as u64, u64::MAX]
                    .get(rng.gen_range(0..7))
                    .unwrap();
                let end = (at + 8).min(v.len());
                v.splice(at..end, n.to_le_bytes());
            }
        }
    }
    v
}

#[test]
fn safetensors_stream_holds_on_seeds_regressions_and_mutations() {
    let seeds = inputs("seeds", "safetensors_stream");
    assert!(seeds.len() >= 4, "the seeds are there: {}", seeds.len());
    for s in &seeds {
        assert!(checks::safetensors_stream(s), "a seed is a valid file");
    }
    let regressions = inputs("regressions", "safetensors_stream");
    assert!(
        !regressions.is_empty(),
        "the trailing-bytes finding is kept"
    );
    for r in &regressions {
        checks::safetensors_stream(r);
    }
    let mut rng = StdRng::seed_from_u64(0x5afe);
    let mut accepted = 0;
    for _ in 0..4000 {
        let s = &seeds[rng.gen_range(0..seeds.len())];
        accepted += usize::from(checks::safetensors_stream(&mutate(&mut rng, s)));
    }
    for _ in 0..500 {
        let len = rng.gen_range(0..64);
        let bytes: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
        accepted += usize::from(checks::safetensors_stream(&bytes));
    }
    // Both verdicts occur, so the reference comparison really ran on accepted files.
    assert!(
        (50..4000).contains(&accepted),
        "{accepted} of 4500 accepted"
    );
}

#[test]
fn entry_upload_holds_on_seeds_regressions_and_mutations() {
    let fixture = checks::UploadFixture::new();
    let seeds = inputs("seeds", "entry_upload");
    assert!(seeds.len() >= 4, "the seeds are there: {}", seeds.len());
    for s in &seeds {
        assert!(fixture.entry_upload(s), "a seed is a valid upload");
    }
    for r in &inputs("regressions", "entry_upload") {
        fixture.entry_upload(r);
    }
    let mut rng = StdRng::seed_from_u64(0xe27);
    let mut accepted = 0;
    for _ in 0..1500 {
        let s = &seeds[rng.gen_range(0..seeds.len())];
        accepted += usize::from(fixture.entry_upload(&mutate(&mut rng, s)));
    }
    assert!(
        (20..1450).contains(&accepted),
        "{accepted} of 1500 accepted"
    );
}

#[test]
fn a_wrong_fingerprint_length_is_refused_and_a_valid_upload_repeats() {
    let fixture = checks::UploadFixture::new();
    let mut upload = Vec::new();
    checks::encode_part(&mut upload, 0, 0, b"[0, 1, 1]");
    checks::encode_part(&mut upload, 2, 0, &checks::checkpoint([0.5, 1.0, -1.0]));
    assert!(fixture.entry_upload(&upload));
    assert!(
        fixture.entry_upload(&upload),
        "after its delete, the same upload again"
    );
    let mut bad = Vec::new();
    checks::encode_part(&mut bad, 0, 0, b"[0, 1]");
    checks::encode_part(&mut bad, 2, 0, &checks::checkpoint([0.5, 1.0, -1.0]));
    assert!(!fixture.entry_upload(&bad));
}
