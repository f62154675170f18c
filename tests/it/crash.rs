//! Crash test: the real binary under load from several clients (uploads with shared
//! tensors, delta uploads, deletes, merges, capacity eviction) is `kill -9`ed at random moments
//! and restarted on the same data directory, many times. After every restart:
//! - every acknowledged entry is there, its checkpoint byte-identical to what was sent (delta
//!   uploads: tensor for tensor, the header is rewritten) and its fingerprint exact;
//! - an upload cut off before its answer is whole or absent, a rejected one absent;
//! - an acknowledged delete is gone; evictions only happen in the codebook with a capacity;
//! - leverage scores equal a from-scratch f64 computation on the fingerprints sent;
//! - every tensor chunk on disk belongs to a present entry or is one that a present entry's
//!   compressed chunks are deltas of (at most `MAX_DEPTH` per present tensor), and the rest are
//!   a bounded number of headers, manifests and schemas.
//!
//! At the end everything is deleted and the chunk directory must be empty.
//! `CODEMERGE_CRASH_CYCLES` (default 10) and `CODEMERGE_CRASH_SEED` choose the run;
//! `scripts/crash_loop.sh` runs long ones.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::*;
use codemerge::math::leverage::{exact_scores, LeverageParams, Normalization};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use reqwest::multipart::Form;
use serde_json::json;

/// The crash test runs on compressed storage, which has more to keep consistent.
const COMPRESSED: &[&str] = &["--compress", "zstd"];
const DIM: usize = 8;
const CLIENTS: usize = 4;
const CAPACITY: usize = 6;
/// Two codebooks: one unbounded, one with a capacity (every upload past it evicts).
const BOOKS: [&str; 2] = ["open", "capped"];
/// A client deletes one of its own entries when it holds more than this many.
const OWN_MAX: usize = 12;

/// name -> (dtype, shape, bytes)
type Tensors = BTreeMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Fate {
    /// Answered 201 with this seq (or found present after a restart).
    Acked(u64),
    /// Sent, no answer (the server died): whole or absent.
    Unknown,
    /// Answered 4xx, or cut off and found absent: never to be seen.
    Absent,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Deleted {
    No,
    /// Answered 204 (or evicted, as an acknowledged upload said): gone for good.
    Yes,
    /// Sent, no answer.
    Unknown,
}

struct Sent {
    book: &'static str,
    owner: usize,
    /// The whole file sent, for full uploads: downloads must be byte-identical.
    raw: Option<Vec<u8>>,
    tensors: Tensors,
    fingerprint: Vec<f32>,
    fate: Fate,
    deleted: Deleted,
}

#[derive(Default)]
struct Model {
    sent: HashMap<u64, Sent>,
    /// Books that had an unanswered upload since the last check: their entries may have been
    /// evicted by it.
    unknown_uploads: BTreeSet<&'static str>,
}

impl Model {
    fn live(&self, book: &str) -> Vec<(u64, u64)> {
        let mut v: Vec<(u64, u64)> = self
            .sent
            .iter()
            .filter_map(|(id, s)| match (s.fate, s.deleted) {
                (Fate::Acked(seq), Deleted::No) if s.book == book => Some((*id, seq)),
                _ => None,
            })
            .collect();
        v.sort();
        v
    }
}

struct Ctx {
    model: Mutex<Model>,
    next_id: AtomicU64,
    /// Set right before the kill: from then on a failed request is an unknown outcome.
    killing: AtomicBool,
    backbones: Vec<Vec<f32>>,
    merges_ok: AtomicU64,
}

impl Ctx {
    /// Whether the kill has begun: a request failing now has an unknown outcome.
    fn dying(&self) -> bool {
        self.killing.load(Ordering::SeqCst)
    }
}

fn tensor_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn tensors_of(ts: &[T]) -> Tensors {
    ts.iter()
        .map(|t| (t.name.clone(), (t.dtype, t.shape.clone(), t.data.clone())))
        .collect()
}

fn parse_tensors(file: &[u8]) -> Result<Tensors, String> {
    let st = safetensors::SafeTensors::deserialize(file).map_err(|e| e.to_string())?;
    Ok(st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, (t.dtype(), t.shape().to_vec(), t.data().to_vec())))
        .collect())
}

/// One client's run until the server dies. Err only for a broken promise while it was alive.
async fn run_client(ctx: Arc<Ctx>, base: String, me: usize, seed: u64) -> Result<(), String> {
    let c = client();
    let mut rng = StdRng::seed_from_u64(seed);
    while !ctx.dying() {
        let book = BOOKS[rng.gen_range(0..BOOKS.len())];
        let op = rng.gen_range(0..100);
        let own: Vec<(u64, u64)> = {
            let m = ctx.model.lock().unwrap();
            m.live(book)
                .into_iter()
                .filter(|(id, _)| m.sent[id].owner == me)
                .collect()
        };
        let step = if op < 15 || own.len() > OWN_MAX {
            delete_one(&ctx, &c, &base, book, &own, &mut rng).await?
        } else if op < 30 {
            merge_top_3(&ctx, &c, &base, book).await?
        } else {
            // A delta on a live entry, or a full upload.
            upload_one(&ctx, &c, &base, book, me, op < 45, &mut rng).await?
        };
        if step == Step::ServerGone {
            break;
        }
    }
    Ok(())
}

/// What a client does after one operation.
#[derive(PartialEq)]
enum Step {
    Next,
    /// The request failed because the server is being killed.
    ServerGone,
}

/// Deletes one of this client's entries (`own`), if it has any.
async fn delete_one(
    ctx: &Ctx,
    c: &reqwest::Client,
    base: &str,
    book: &str,
    own: &[(u64, u64)],
    rng: &mut StdRng,
) -> Result<Step, String> {
    let Some(&(id, seq)) = own.get(rng.gen_range(0..own.len().max(1))) else {
        return Ok(Step::Next);
    };
    ctx.model.lock().unwrap().sent.get_mut(&id).unwrap().deleted = Deleted::Unknown;
    let r = c
        .delete(format!("{base}/v1/codebooks/{book}/entries/{seq}"))
        .send()
        .await;
    let mut m = ctx.model.lock().unwrap();
    let s = m.sent.get_mut(&id).unwrap();
    match r.map(|r| r.status().as_u16()) {
        Ok(204) => s.deleted = Deleted::Yes,
        // Evicted meanwhile (the upload that did it says so, or is unanswered).
        Ok(404) if book == "capped" => {}
        Ok(st) => return Err(format!("DELETE {book}/{seq} answered {st}")),
        Err(_) if ctx.dying() => return Ok(Step::ServerGone),
        Err(e) => return Err(format!("DELETE {book}/{seq} failed while alive: {e}")),
    }
    Ok(Step::Next)
}

/// A merge of the top 3: must answer a valid file while the server lives.
async fn merge_top_3(
    ctx: &Ctx,
    c: &reqwest::Client,
    base: &str,
    book: &str,
) -> Result<Step, String> {
    let r = c
        .post(format!("{base}/v1/codebooks/{book}/merge"))
        .json(&json!({"k": 3}))
        .send()
        .await;
    let r = match r {
        Ok(r) => r,
        Err(_) if ctx.dying() => return Ok(Step::ServerGone),
        Err(e) => return Err(format!("merge failed while alive: {e}")),
    };
    match r.status().as_u16() {
        200 => match r.bytes().await {
            Ok(body) => {
                parse_tensors(&body).map_err(|e| format!("merged file invalid: {e}"))?;
                ctx.merges_ok.fetch_add(1, Ordering::Relaxed);
            }
            Err(_) if ctx.dying() => return Ok(Step::ServerGone),
            Err(e) => return Err(format!("merge body cut while alive: {e}")),
        },
        409 => {} // empty codebook
        st => return Err(format!("merge answered {st}")),
    }
    Ok(Step::Next)
}

/// An upload: full (a shared backbone, so chunks dedupe) or, with `delta` and a live entry to
/// be its parent, only a new head. Recorded in the model before it is sent, settled by its
/// answer.
async fn upload_one(
    ctx: &Ctx,
    c: &reqwest::Client,
    base: &str,
    book: &'static str,
    me: usize,
    delta: bool,
    rng: &mut StdRng,
) -> Result<Step, String> {
    let id = ctx.next_id.fetch_add(1, Ordering::SeqCst);
    let (sent, form, parent_seq) = new_upload(ctx, book, me, id, delta, rng);
    {
        let mut m = ctx.model.lock().unwrap();
        m.sent.insert(id, sent);
        m.unknown_uploads.insert(book);
    }
    let r = c
        .post(format!("{base}/v1/codebooks/{book}/entries"))
        .multipart(form)
        .send()
        .await;
    let answer = match r {
        Ok(r) => {
            let st = r.status().as_u16();
            r.json::<serde_json::Value>().await.map(|v| (st, v))
        }
        Err(e) => Err(e),
    };
    let mut m = ctx.model.lock().unwrap();
    match answer {
        Ok((201, v)) => {
            let seq = v["seq"].as_u64().ok_or("201 without a seq")?;
            m.sent.get_mut(&id).unwrap().fate = Fate::Acked(seq);
            let evicted: Vec<u64> = v["evicted"]
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
                .unwrap_or_default();
            if !evicted.is_empty() && book != "capped" {
                return Err(format!("{book} has no capacity but evicted {evicted:?}"));
            }
            for s in m.sent.values_mut() {
                if s.book == book && matches!(s.fate, Fate::Acked(q) if evicted.contains(&q)) {
                    s.deleted = Deleted::Yes;
                }
            }
        }
        // The parent was deleted or evicted meanwhile.
        Ok((422, _)) if parent_seq.is_some() => m.sent.get_mut(&id).unwrap().fate = Fate::Absent,
        Ok((st, v)) => return Err(format!("upload to {book} answered {st}: {v}")),
        Err(_) if ctx.dying() => return Ok(Step::ServerGone),
        Err(e) => return Err(format!("upload failed while alive: {e}")),
    }
    Ok(Step::Next)
}

/// A new upload with a random fingerprint and head: what the model records of it (its fate
/// unknown), its form, and its parent's seq when it is a delta.
fn new_upload(
    ctx: &Ctx,
    book: &'static str,
    me: usize,
    id: u64,
    delta: bool,
    rng: &mut StdRng,
) -> (Sent, Form, Option<u64>) {
    let fingerprint: Vec<f32> = (0..DIM).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    let head: Vec<f32> = (0..64).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    let head_t = f32_tensor("head", &head);
    let parent = if delta {
        let m = ctx.model.lock().unwrap();
        let live = m.live(book);
        live.get(rng.gen_range(0..live.len().max(1)))
            .map(|&(pid, pseq)| (pseq, m.sent[&pid].tensors.clone()))
    } else {
        None
    };
    let (file, raw, tensors, parent_seq) = match parent {
        Some((pseq, mut tensors)) => {
            let file = safetensors_file(&[head_t]);
            tensors.insert(
                "head".into(),
                (safetensors::Dtype::F32, vec![64], tensor_bytes(&head)),
            );
            (file, None, tensors, Some(pseq))
        }
        None => {
            let bb = &ctx.backbones[rng.gen_range(0..ctx.backbones.len())];
            let ts = [
                f32_tensor("backbone", bb),
                head_t,
                i64_tensor("steps", &[id as i64, 7]),
            ];
            let file = safetensors_file(&ts);
            (file.clone(), Some(file), tensors_of(&ts), None)
        }
    };
    let mut form: Form =
        entry_form(&fingerprint, file).text("metadata", json!({"id": id}).to_string());
    if let Some(p) = parent_seq {
        form = form.text("parent", p.to_string());
    }
    let sent = Sent {
        book,
        owner: me,
        raw,
        tensors,
        fingerprint,
        fate: Fate::Unknown,
        deleted: Deleted::No,
    };
    (sent, form, parent_seq)
}

/// Checks every promise against a freshly restarted server and settles unknown outcomes.
async fn check(ctx: &Ctx, engine: &Engine, s: &Server, cycle: usize) {
    let c = client();
    // The clients are done: the model is taken out for the check and put back after it.
    let mut m = std::mem::take(&mut *ctx.model.lock().unwrap());
    let mut present_tensors: BTreeSet<[u8; 32]> = BTreeSet::new();
    let mut present_total = 0usize;
    for book in BOOKS {
        let present = list_present(&c, s, book, cycle).await;
        // What is there is what was sent, whole.
        for (&seq, &id) in &present {
            let sent = m.sent.get_mut(&id).unwrap_or_else(|| {
                panic!("cycle {cycle}: entry {seq} of {book} has an id nobody sent")
            });
            check_present_entry(&c, s, book, seq, id, sent, cycle).await;
            for (_, _, data) in sent.tensors.values() {
                present_tensors.insert(*blake3::hash(data).as_bytes());
            }
        }
        present_total += present.len();
        settle_the_missing(&mut m, book, &present, cycle);
        check_scores(&c, s, &m, book, &present, cycle).await;
    }
    m.unknown_uploads.clear();
    *ctx.model.lock().unwrap() = m;
    check_no_orphans(engine, s, &present_tensors, present_total, cycle);
}

/// The entries of `book` after the restart, seq -> the id their metadata carries; a capped
/// book within its capacity.
async fn list_present(
    c: &reqwest::Client,
    s: &Server,
    book: &str,
    cycle: usize,
) -> BTreeMap<u64, u64> {
    let (st, list) = get_json(c, s, &format!("/v1/codebooks/{book}/entries?limit=1000")).await;
    assert_eq!(st, 200, "cycle {cycle}: list {book}");
    assert!(list["next"].is_null(), "fewer than 1000 entries expected");
    let mut present: BTreeMap<u64, u64> = BTreeMap::new(); // seq -> id
    for e in list["entries"].as_array().unwrap() {
        let seq = e["seq"].as_u64().unwrap();
        let id = e["metadata"]["id"]
            .as_u64()
            .expect("every entry carries its id");
        present.insert(seq, id);
    }
    if book == "capped" {
        assert!(
            present.len() <= CAPACITY,
            "cycle {cycle}: {book} is over its capacity: {}",
            present.len()
        );
    }
    present
}

/// A present entry was sent (and not rejected or deleted), and downloads whole: byte for byte,
/// or tensor for tensor for a delta, with its fingerprint exact. Settles its fate.
async fn check_present_entry(
    c: &reqwest::Client,
    s: &Server,
    book: &str,
    seq: u64,
    id: u64,
    sent: &mut Sent,
    cycle: usize,
) {
    assert_eq!(sent.book, book);
    match sent.fate {
        Fate::Acked(q) => assert_eq!(q, seq, "cycle {cycle}: entry id {id} changed seq"),
        Fate::Unknown => sent.fate = Fate::Acked(seq),
        Fate::Absent => panic!(
            "cycle {cycle}: a rejected (or earlier absent) upload {id} is in {book} as {seq}"
        ),
    }
    assert_ne!(
        sent.deleted,
        Deleted::Yes,
        "cycle {cycle}: deleted entry {book}/{seq} is back"
    );
    sent.deleted = Deleted::No;
    let body = c
        .get(s.url(&format!("/v1/codebooks/{book}/entries/{seq}/checkpoint")))
        .send()
        .await
        .unwrap();
    assert_eq!(
        body.status().as_u16(),
        200,
        "cycle {cycle}: download {book}/{seq}"
    );
    let body = body.bytes().await.unwrap().to_vec();
    match &sent.raw {
        Some(raw) => assert!(
            body == *raw,
            "cycle {cycle}: {book}/{seq} is not byte-identical to its upload"
        ),
        None => assert_eq!(
            parse_tensors(&body).expect("a valid file"),
            sent.tensors,
            "cycle {cycle}: delta entry {book}/{seq} differs from parent + delta"
        ),
    }
    let (_, fp) = get_json(
        c,
        s,
        &format!("/v1/codebooks/{book}/entries/{seq}/fingerprint"),
    )
    .await;
    let got: Vec<f32> = serde_json::from_value(fp["fingerprint"].clone()).unwrap();
    assert_eq!(
        got, sent.fingerprint,
        "cycle {cycle}: fingerprint of {book}/{seq}"
    );
}

/// What was promised is there: an acknowledged entry of `book` missing after the restart is
/// lost unless an unanswered upload may have evicted it; unknown outcomes that are missing are
/// settled as absent or deleted.
fn settle_the_missing(m: &mut Model, book: &str, present: &BTreeMap<u64, u64>, cycle: usize) {
    let present_ids: BTreeSet<u64> = present.values().copied().collect();
    let may_evict = book == "capped" && m.unknown_uploads.contains(book);
    for (id, sent) in m.sent.iter_mut().filter(|(_, s)| s.book == book) {
        if present_ids.contains(id) {
            continue;
        }
        match (sent.fate, sent.deleted) {
            (Fate::Acked(seq), Deleted::No) => {
                assert!(
                    may_evict,
                    "cycle {cycle}: acknowledged entry {book}/{seq} (id {id}) is lost"
                );
                sent.deleted = Deleted::Yes;
            }
            (Fate::Acked(_), Deleted::Unknown) => sent.deleted = Deleted::Yes,
            (Fate::Unknown, _) => sent.fate = Fate::Absent,
            _ => {}
        }
    }
}

/// Scores: a from-scratch f64 computation on the fingerprints sent, in seq order.
async fn check_scores(
    c: &reqwest::Client,
    s: &Server,
    m: &Model,
    book: &str,
    present: &BTreeMap<u64, u64>,
    cycle: usize,
) {
    let (st, lev) = get_json(c, s, &format!("/v1/codebooks/{book}/leverage")).await;
    if present.is_empty() {
        return;
    }
    assert_eq!(st, 200, "cycle {cycle}: leverage of {book}: {lev}");
    let z: Vec<f32> = present
        .values()
        .flat_map(|id| m.sent[id].fingerprint.clone())
        .collect();
    let params = LeverageParams {
        lambda: 0.5,
        normalization: Normalization::Rows,
        center: false,
        top_k: 5,
    };
    let want = exact_scores(&z, present.len(), DIM, &params).unwrap();
    let got = lev["scores"].as_array().unwrap();
    assert_eq!(got.len(), present.len());
    for ((g, w), seq) in got.iter().zip(&want).zip(present.keys()) {
        assert_eq!(g["seq"].as_u64(), Some(*seq));
        let g = g["score"].as_f64().unwrap();
        assert!(
            (g - w).abs() <= 1e-6 * w.abs().max(1e-12),
            "cycle {cycle}: score of {book}/{seq}: {g} vs {w}"
        );
    }
}

/// No orphans: every tensor chunk belongs to a present entry (tensors here are under the
/// 4 MiB chunk size, so a tensor is one chunk named by its hash); the other files are one
/// manifest per entry plus a few shared ones: every full upload has the same header (same
/// shapes), every delta the same rewritten one, both codebooks the same schema.
fn check_no_orphans(
    engine: &Engine,
    s: &Server,
    present_tensors: &BTreeSet<[u8; 32]>,
    present_total: usize,
    cycle: usize,
) {
    let files: BTreeSet<[u8; 32]> = engine
        .chunk_files(&s.data_dir)
        .iter()
        .map(|p| {
            let h = blake3::Hash::from_hex(p.file_name().unwrap().to_str().unwrap()).unwrap();
            *h.as_bytes()
        })
        .collect();
    let missing = present_tensors.difference(&files).count();
    assert_eq!(
        missing, 0,
        "cycle {cycle}: tensor chunks of present entries are missing"
    );
    let others = files.difference(present_tensors).count();
    // Chunks of entries gone that present ones are stored as deltas of (`store::codec`).
    let references = codemerge::store::codec::MAX_DEPTH * present_tensors.len();
    assert!(
        others <= present_total + 2 * BOOKS.len() + 2 + references,
        "cycle {cycle}: {others} chunk files that no present tensor needs, for {present_total} entries: orphans"
    );
    assert_eq!(
        engine.staged_files(&s.data_dir),
        0,
        "cycle {cycle}: staged chunks survived the restart"
    );
}

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_writes_survive_kill_9_and_cut_off_ones_are_whole_or_absent() {
    crash_run(Engine::Files).await
}

/// The same with the chunks in a bucket of a real S3 server: a PUT cut off by the kill leaves
/// no object an entry names, and objects no commit came to reference are swept.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_writes_survive_kill_9_with_chunks_on_s3() {
    crash_run(Engine::s3()).await
}

/// And with the metadata in PostgreSQL too: a transaction cut off by the kill is rolled back
/// whole, and the server started again reads what was committed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_writes_survive_kill_9_on_postgres_and_s3() {
    crash_run(Engine::pg_s3()).await
}

async fn crash_run(engine: Engine) {
    let cycles = env_u64("CODEMERGE_CRASH_CYCLES", 10) as usize;
    let seed = env_u64("CODEMERGE_CRASH_SEED", 0x5eed_c0de);
    eprintln!("crash test: {cycles} cycles, CODEMERGE_CRASH_SEED={seed}");
    let mut rng = StdRng::seed_from_u64(seed);
    let dir = tempfile::tempdir().unwrap();
    let ctx = Arc::new(Ctx {
        model: Mutex::default(),
        next_id: AtomicU64::new(1),
        killing: AtomicBool::new(false),
        backbones: (0..3)
            .map(|b| (0..2048).map(|i| (i as f32 * 0.001) + b as f32).collect())
            .collect(),
        merges_ok: AtomicU64::new(0),
    });
    let mut kills = Vec::new();
    let mut s = engine.start_with(dir.path(), COMPRESSED);
    let c = client();
    create(
        &c,
        &s,
        "open",
        json!({"fingerprint_dim": DIM, "lambda": 0.5}),
    )
    .await;
    create(
        &c,
        &s,
        "capped",
        json!({"fingerprint_dim": DIM, "lambda": 0.5, "capacity": CAPACITY, "eviction": "lowest_leverage"}),
    )
    .await;
    for cycle in 0..cycles {
        ctx.killing.store(false, Ordering::SeqCst);
        let tasks: Vec<_> = (0..CLIENTS)
            .map(|me| tokio::spawn(run_client(ctx.clone(), s.base.clone(), me, rng.gen())))
            .collect();
        let after_ms = rng.gen_range(50..700);
        kills.push(after_ms);
        // The random moment: whatever the clients are doing then is cut off.
        tokio::time::sleep(Duration::from_millis(after_ms)).await;
        ctx.killing.store(true, Ordering::SeqCst);
        let data_dir = s.data_dir.clone();
        // Its errors, for a failed request's message.
        let log = s.log.clone();
        s.kill9();
        for t in tasks {
            if let Err(e) = t.await.unwrap() {
                let errors: Vec<String> = log
                    .lock()
                    .unwrap()
                    .iter()
                    .filter(|l| l.contains("ERROR"))
                    .cloned()
                    .collect();
                panic!("cycle {cycle}: {e}; the server logged: {errors:#?}");
            }
        }
        s = engine.start_with(&data_dir, COMPRESSED);
        check(&ctx, &engine, &s, cycle).await;
    }
    let (acked, unknown_whole, unknown_absent) = {
        let m = ctx.model.lock().unwrap();
        let acked = m
            .sent
            .values()
            .filter(|x| matches!(x.fate, Fate::Acked(_)))
            .count();
        (
            acked,
            m.sent.len(),
            m.sent.values().filter(|x| x.fate == Fate::Absent).count(),
        )
    };
    eprintln!(
        "crash test: kills after {kills:?} ms; {unknown_whole} uploads sent, {acked} stored, {unknown_absent} absent; {} merges answered",
        ctx.merges_ok.load(Ordering::Relaxed)
    );
    assert!(acked > cycles, "the clients got work done between kills");

    delete_everything_and_find_nothing_left(&c, &engine, s).await;
}

/// Everything deleted: nothing may be left in the chunk store, also after a restart.
async fn delete_everything_and_find_nothing_left(c: &reqwest::Client, engine: &Engine, s: Server) {
    for book in BOOKS {
        let r = c
            .delete(s.url(&format!("/v1/codebooks/{book}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 204);
    }
    let dir = s.data_dir.clone();
    assert_eq!(
        engine.chunk_files(&dir),
        Vec::<std::path::PathBuf>::new(),
        "orphan chunks after deleting everything"
    );
    let data_dir = s.data_dir.clone();
    s.kill9();
    let s = engine.start_with(&data_dir, COMPRESSED);
    assert!(engine.chunk_files(&dir).is_empty());
    let (_, list) = get_json(c, &s, "/v1/codebooks").await;
    assert_eq!(
        list["codebooks"].as_array().map(|a| a.len()),
        Some(0),
        "{list}"
    );
}
