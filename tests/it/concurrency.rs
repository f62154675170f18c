//! Many writers into one codebook while readers merge and query it: seqs stay unique
//! and gap-free, no entry is lost, every merge answers a valid file whose selection existed,
//! and every leverage answer is one consistent state (n never shrinks, seqs in order).

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use crate::common::*;
use codemerge::math::leverage::{exact_scores, LeverageParams, Normalization};
use serde_json::json;

const WRITERS: usize = 16;
const PER_WRITER: usize = 10;
const READERS: usize = 4;
const DIM: usize = 16;

fn fingerprint(w: usize, i: usize) -> Vec<f32> {
    (0..DIM)
        .map(|j| (((w * 31 + i * 7 + j * 13) % 17) as f32 - 8.0) / 8.0)
        .collect()
}

fn backbone() -> Vec<f32> {
    (0..1024).map(|i| i as f32 * 0.5).collect()
}

fn checkpoint(w: usize, i: usize) -> Vec<u8> {
    let head: Vec<f32> = (0..32).map(|j| (w * 100 + i * 10 + j) as f32).collect();
    safetensors_file(&[
        f32_tensor("backbone", &backbone()),
        f32_tensor("head", &head),
    ])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_writers_get_unique_gap_free_seqs_while_readers_see_consistent_states() {
    writers_and_readers(Engine::Files).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_writers_and_readers_with_chunks_on_s3() {
    writers_and_readers(Engine::s3()).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_writers_and_readers_on_postgres_and_s3() {
    writers_and_readers(Engine::pg_s3()).await
}

async fn writers_and_readers(engine: Engine) {
    let dir = tempfile::tempdir().unwrap();
    let s = Arc::new(engine.start(dir.path()));
    let c = client();
    create(&c, &s, "c", json!({"fingerprint_dim": DIM, "lambda": 0.1})).await;
    // A first entry, so merges have something to select from the start.
    let (st, _) = upload(
        &c,
        &s,
        "c",
        entry_form(&fingerprint(99, 0), checkpoint(99, 0))
            .text("metadata", json!({"w": 99, "i": 0}).to_string()),
    )
    .await;
    assert_eq!(st, 201);
    let started = Arc::new(AtomicU64::new(1)); // uploads begun (each may take the next seq)
    let done = Arc::new(AtomicBool::new(false));

    let writers: Vec<_> = (0..WRITERS)
        .map(|w| tokio::spawn(write(s.clone(), started.clone(), w)))
        .collect();
    let readers: Vec<_> = (0..READERS)
        .map(|r| tokio::spawn(read(s.clone(), started.clone(), done.clone(), r)))
        .collect();

    let mut by_writer = BTreeMap::new();
    for (w, t) in writers.into_iter().enumerate() {
        by_writer.insert(w, t.await.unwrap());
    }
    done.store(true, Ordering::SeqCst);
    let (mut merges, mut queries) = (0, 0);
    for t in readers {
        let (m, q) = t.await.unwrap();
        merges += m;
        queries += q;
    }
    eprintln!("{merges} merges and {queries} leverage queries ran during the uploads");
    assert!(
        merges > 0 && queries > 0,
        "the readers ran alongside the writers"
    );

    let total = check_seqs(&by_writer);
    check_entries_and_scores(&c, &s, &by_writer, total).await;
    // One checkpoint per writer, byte for byte.
    for w in 0..WRITERS {
        let seq = by_writer[&w][PER_WRITER - 1];
        let got = get_bytes(&c, &s, &format!("/v1/codebooks/c/entries/{seq}/checkpoint")).await;
        assert!(got == checkpoint(w, PER_WRITER - 1)[..], "entry {seq}");
    }
}

/// Writer `w`: uploads its entries one after the other and returns the seqs they got.
async fn write(s: Arc<Server>, started: Arc<AtomicU64>, w: usize) -> Vec<u64> {
    let c = client();
    let mut seqs = Vec::new();
    for i in 0..PER_WRITER {
        let form = entry_form(&fingerprint(w, i), checkpoint(w, i))
            .text("metadata", json!({"w": w, "i": i}).to_string());
        started.fetch_add(1, Ordering::SeqCst);
        let (st, body) = upload(&c, &s, "c", form).await;
        assert_eq!(st, 201, "writer {w} upload {i}: {body}");
        seqs.push(body["seq"].as_u64().unwrap());
    }
    seqs
}

/// Reader `r` until `done`: merges (even `r`) or leverage queries (odd `r`), each checked.
/// Returns how many of each it ran.
async fn read(
    s: Arc<Server>,
    started: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
    r: usize,
) -> (u64, u64) {
    let c = client();
    // The merges ask for k = 3 and check they get 3: start once three entries are
    // in (a merge planned earlier selects fewer, which is right but not this check).
    loop {
        let (_, cb) = get_json(&c, &s, "/v1/codebooks/c").await;
        if cb["stats"]["entries"].as_u64().unwrap() >= 3 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    let (mut merges, mut queries, mut last_n) = (0u64, 0u64, 0u64);
    while !done.load(Ordering::SeqCst) {
        if r.is_multiple_of(2) {
            check_a_merge(&c, &s, &started).await;
            merges += 1;
        } else {
            let n = check_a_leverage_answer(&c, &s, &started).await;
            assert!(
                n >= last_n,
                "n went from {last_n} to {n}: a reader saw an older state"
            );
            last_n = n;
            queries += 1;
        }
    }
    (merges, queries)
}

/// One merge of k = 3: a valid file whose selection existed when it answered.
async fn check_a_merge(c: &reqwest::Client, s: &Server, started: &AtomicU64) {
    let resp = c
        .post(s.url("/v1/codebooks/c/merge"))
        .json(&json!({"k": 3}))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let header: String = resp.headers()["x-codemerge-selected"]
        .to_str()
        .unwrap()
        .into();
    let body = resp.bytes().await.unwrap();
    let upper = started.load(Ordering::SeqCst);
    let (_, meta) = safetensors::SafeTensors::read_metadata(&body).expect("a valid merged file");
    let st = safetensors::SafeTensors::deserialize(&body).expect("a valid merged file");
    assert_eq!(st.len(), 2);
    let selected: Vec<u64> =
        serde_json::from_str(&meta.metadata().as_ref().unwrap()["codemerge.selected"]).unwrap();
    assert_eq!(selected.len(), 3);
    assert_eq!(
        header,
        selected
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(",")
    );
    for q in &selected {
        assert!(
            (1..=upper).contains(q),
            "merge selected seq {q}, but only {upper} uploads had begun"
        );
    }
    // Every entry shares the backbone: the merge copies it bit for bit.
    assert_eq!(read_f32(&body, "backbone"), backbone());
}

/// One leverage query: as many scores as entries, in seq order, none beyond the uploads begun.
/// Returns its `n`.
async fn check_a_leverage_answer(c: &reqwest::Client, s: &Server, started: &AtomicU64) -> u64 {
    let (st, lev) = get_json(c, s, "/v1/codebooks/c/leverage?k=5").await;
    assert_eq!(st, 200);
    let n = lev["n"].as_u64().unwrap();
    let scores = lev["scores"].as_array().unwrap();
    assert_eq!(scores.len() as u64, n);
    let seqs: Vec<u64> = scores.iter().map(|x| x["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|p| p[0] < p[1]), "scores in seq order");
    assert!(seqs.iter().all(|&q| q <= started.load(Ordering::SeqCst)));
    assert_eq!(lev["top_k"].as_array().unwrap().len(), 5.min(n as usize));
    n
}

/// Seqs: unique, gap-free, each writer's in the order it sent them. Returns how many entries
/// there are.
fn check_seqs(by_writer: &BTreeMap<usize, Vec<u64>>) -> u64 {
    let total = (WRITERS * PER_WRITER + 1) as u64;
    let mut all: BTreeSet<u64> = BTreeSet::from([1]);
    for (w, seqs) in by_writer {
        assert!(seqs.windows(2).all(|p| p[0] < p[1]), "writer {w}: {seqs:?}");
        for q in seqs {
            assert!(all.insert(*q), "seq {q} given twice");
        }
    }
    assert_eq!(
        all,
        (1..=total).collect::<BTreeSet<u64>>(),
        "seqs are 1..={total}"
    );
    total
}

/// No entry lost: the index has every one, with its metadata, and scores match a
/// from-scratch computation.
async fn check_entries_and_scores(
    c: &reqwest::Client,
    s: &Server,
    by_writer: &BTreeMap<usize, Vec<u64>>,
    total: u64,
) {
    let (_, list) = get_json(c, s, "/v1/codebooks/c/entries?limit=1000").await;
    let entries = list["entries"].as_array().unwrap();
    assert_eq!(entries.len() as u64, total);
    let mut z = Vec::new();
    for e in entries {
        let seq = e["seq"].as_u64().unwrap();
        let (w, i) = (
            e["metadata"]["w"].as_u64().unwrap() as usize,
            e["metadata"]["i"].as_u64().unwrap() as usize,
        );
        if w != 99 {
            assert_eq!(
                by_writer[&w][i], seq,
                "entry {seq} has the metadata of writer {w} upload {i}"
            );
        }
        z.extend(fingerprint(w, i));
    }
    let p = LeverageParams {
        lambda: 0.1,
        normalization: Normalization::Rows,
        center: false,
        top_k: 5,
    };
    let want = exact_scores(&z, total as usize, DIM, &p).unwrap();
    let (_, lev) = get_json(c, s, "/v1/codebooks/c/leverage").await;
    for (g, w) in lev["scores"].as_array().unwrap().iter().zip(&want) {
        let g = g["score"].as_f64().unwrap();
        assert!((g - w).abs() <= 1e-6 * w.abs().max(1e-12), "{g} vs {w}");
    }
}
