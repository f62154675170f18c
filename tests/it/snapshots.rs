//! Readers through thousands of concurrent uploads and evictions (issue 12): every leverage,
//! select and listing answer is one committed state, never a half-applied one; an
//! acknowledged upload is in its writer's next read; and every eviction took the entry of
//! lowest leverage.
//!
//! One small codebook: d' = 16, `normalization: rows`, capacity 40 with `lowest_leverage`, so
//! past 18 entries the incremental engine scores it (docs/leverage.md) and past 40 every
//! upload evicts. Writers upload seeded fingerprints and log each acknowledged seq with the
//! seqs its 201 says it evicted; readers query throughout and keep every answer. Seqs commit in
//! seq order, so the log alone gives every committed state: the one after seq t holds the seqs
//! up to t minus those evicted by uploads up to t. The answers are checked against those states
//! afterwards, with scores computed here in f64 (`common::leverage`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crate::common::leverage::rows_leverage;
use crate::common::*;
use serde_json::{json, Value};

const DIM: usize = 16;
const LAMBDA: f64 = 0.01;
const CAPACITY: usize = 40;
const K: usize = 5;
const WRITERS: usize = 3;
const PER_WRITER: usize = 500;
/// Even readers ask leverage, odd ones select; every `LISTING_EVERY`-th request of each is the
/// entries listing instead.
const READERS: usize = 6;
const LISTING_EVERY: usize = 16;
/// Scores against the f64 reference, relative.
const SCORE_TOLERANCE: f64 = 1e-6;
/// Two entries whose reference scores are this close (relative) may rank either way.
const TIE_TOLERANCE: f64 = 1e-9;

/// One acknowledged upload.
struct Ack {
    fingerprint: Vec<f32>,
    evicted: Vec<u64>,
}

type Log = Arc<Mutex<BTreeMap<u64, Ack>>>;

/// A leverage answer: every (seq, score) in seq order, and the top k in selection order.
struct Leverage {
    scores: Vec<(u64, f64)>,
    top: Vec<(u64, f64)>,
}

enum Answer {
    Leverage(Leverage),
    Select(Vec<(u64, f64)>),
    Listing(Vec<u64>),
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn readers_see_only_committed_states_through_uploads_and_evictions() {
    let dir = tempfile::tempdir().unwrap();
    let s = Arc::new(Server::start(dir.path()));
    let c = client();
    let config = json!({
        "fingerprint_dim": DIM, "lambda": LAMBDA, "normalization": "rows",
        "capacity": CAPACITY, "eviction": "lowest_leverage",
    });
    create(&c, &s, "c", config).await;
    let log: Log = Arc::default();
    // A first entry, so that no reader meets an empty codebook.
    put(&c, &s, &log, 0, 0).await;

    let done = Arc::new(AtomicBool::new(false));
    let readers: Vec<_> = (0..READERS)
        .map(|r| tokio::spawn(read(s.clone(), done.clone(), r)))
        .collect();
    let writers: Vec<_> = (1..=WRITERS)
        .map(|w| tokio::spawn(write(s.clone(), log.clone(), w)))
        .collect();
    let mut own_reads = Vec::new();
    for t in writers {
        own_reads.extend(t.await.unwrap());
    }
    done.store(true, Ordering::SeqCst);
    let mut answers = Vec::new();
    for t in readers {
        answers.push(t.await.unwrap());
    }

    let log = std::mem::take(&mut *log.lock().unwrap());
    let states = committed_states(&log);
    check_readers(&states, &answers);
    check_read_your_writes(&states, &log, &own_reads);
}

/// Writer `w`: uploads its entries one after the other, and after each acknowledgement asks
/// for the leverage scores. Returns (acknowledged seq, the answer that followed it).
async fn write(s: Arc<Server>, log: Log, w: usize) -> Vec<(u64, Leverage)> {
    let c = client();
    let mut reads = Vec::with_capacity(PER_WRITER);
    for i in 0..PER_WRITER {
        let seq = put(&c, &s, &log, w, i).await;
        reads.push((seq, leverage(&c, &s).await));
    }
    reads
}

/// Uploads writer `w`'s `i`-th entry and logs it; returns its seq.
async fn put(c: &reqwest::Client, s: &Server, log: &Log, w: usize, i: usize) -> u64 {
    let fp = fingerprint(w, i);
    let ckpt = safetensors_file(&[f32_tensor("w", &[w as f32, i as f32, 0.5, -1.0])]);
    let (st, body) = upload(c, s, "c", entry_form(&fp, ckpt)).await;
    assert_eq!(st, 201, "writer {w} upload {i}: {body}");
    let seq = body["seq"].as_u64().unwrap();
    let evicted = body["evicted"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let ack = Ack {
        fingerprint: fp,
        evicted,
    };
    assert!(
        log.lock().unwrap().insert(seq, ack).is_none(),
        "seq {seq} given twice"
    );
    seq
}

/// Uniform in [-1, 1) from a splitmix64 stream seeded by (w, i): independent directions, so
/// every state is well conditioned and its scores are far from tied.
fn fingerprint(w: usize, i: usize) -> Vec<f32> {
    let mut x = (w as u64) << 32 | i as u64;
    (0..DIM)
        .map(|_| {
            x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// Reader `r` until `done`: its answers in the order it got them.
async fn read(s: Arc<Server>, done: Arc<AtomicBool>, r: usize) -> Vec<Answer> {
    let c = client();
    let mut answers = Vec::new();
    for i in 1usize.. {
        if done.load(Ordering::SeqCst) {
            break;
        }
        answers.push(if i.is_multiple_of(LISTING_EVERY) {
            Answer::Listing(listing(&c, &s).await)
        } else if r.is_multiple_of(2) {
            Answer::Leverage(leverage(&c, &s).await)
        } else {
            Answer::Select(select(&c, &s).await)
        });
    }
    answers
}

async fn leverage(c: &reqwest::Client, s: &Server) -> Leverage {
    let (st, body) = get_json(c, s, &format!("/v1/codebooks/c/leverage?k={K}")).await;
    assert_eq!(st, 200, "leverage: {body}");
    let scores = seq_scores(&body["scores"]);
    assert_eq!(
        body["n"].as_u64(),
        Some(scores.len() as u64),
        "n counts the scores"
    );
    Leverage {
        scores,
        top: seq_scores(&body["top_k"]),
    }
}

async fn select(c: &reqwest::Client, s: &Server) -> Vec<(u64, f64)> {
    let r = c
        .post(s.url("/v1/codebooks/c/select"))
        .json(&json!({"k": K}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "select");
    seq_scores(&r.json::<Value>().await.unwrap()["selected"])
}

async fn listing(c: &reqwest::Client, s: &Server) -> Vec<u64> {
    let (st, body) = get_json(c, s, "/v1/codebooks/c/entries?limit=1000").await;
    assert_eq!(st, 200, "listing: {body}");
    assert!(body["next"].is_null(), "one page holds every entry");
    let entries = body["entries"].as_array().unwrap();
    entries.iter().map(|e| e["seq"].as_u64().unwrap()).collect()
}

fn seq_scores(list: &Value) -> Vec<(u64, f64)> {
    let list = list.as_array().unwrap_or_else(|| panic!("a list: {list}"));
    list.iter()
        .map(|x| (x["seq"].as_u64().unwrap(), x["score"].as_f64().unwrap()))
        .collect()
}

/// A committed state: its seqs in order, their reference scores, and its top k.
#[derive(Default)]
struct State {
    seqs: Vec<u64>,
    scores: Vec<f64>,
    top: Vec<(u64, f64)>,
}

impl State {
    fn of(seqs: &[u64], log: &BTreeMap<u64, Ack>) -> State {
        let rows: Vec<&[f32]> = seqs.iter().map(|q| &log[q].fingerprint[..]).collect();
        let scores = rows_leverage(&rows, LAMBDA);
        let mut state = State {
            seqs: seqs.to_vec(),
            scores,
            top: Vec::new(),
        };
        state.top = state.ranked().into_iter().take(K).collect();
        state
    }

    /// Every (seq, score) in leverage order: highest score first, equal scores larger seq
    /// first.
    fn ranked(&self) -> Vec<(u64, f64)> {
        let mut v: Vec<(u64, f64)> = self.seqs.iter().copied().zip(self.scores.clone()).collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1).then(b.0.cmp(&a.0)));
        v
    }

    fn score(&self, seq: u64) -> Option<f64> {
        let i = self.seqs.binary_search(&seq).ok()?;
        Some(self.scores[i])
    }

    /// Whether `got` lists entries of this state in the order of `want` (a ranking of it),
    /// allowing swaps only between entries whose reference scores tie.
    fn ranks_as(&self, got: &[u64], want: &[(u64, f64)]) -> bool {
        got.len() == want.len()
            && got.iter().zip(want).all(|(&g, &(w, ws))| {
                g == w
                    || self
                        .score(g)
                        .is_some_and(|gs| (gs - ws).abs() <= TIE_TOLERANCE * ws.abs())
            })
    }
}

/// The committed states from the log, index t = the state after seq t (0: empty). Checks on
/// the way that seqs are 1..=N, capacity holds, and each upload evicted exactly the entries of
/// lowest leverage, the new one counted but never chosen.
fn committed_states(log: &BTreeMap<u64, Ack>) -> Vec<State> {
    let n = log.len() as u64;
    assert!(log.keys().copied().eq(1..=n), "seqs are 1..={n}");
    let mut states = vec![State::default()];
    let mut current: Vec<u64> = Vec::new();
    for (&seq, ack) in log {
        current.push(seq);
        check_eviction(&State::of(&current, log), seq, &ack.evicted);
        current.retain(|q| !ack.evicted.contains(q));
        assert!(current.len() <= CAPACITY, "after seq {seq}: {current:?}");
        states.push(State::of(&current, log));
    }
    states
}

/// `inserted` is the state with upload `seq` in and nothing evicted yet.
fn check_eviction(inserted: &State, seq: u64, evicted: &[u64]) {
    let over = inserted.seqs.len().saturating_sub(CAPACITY);
    // Lowest first: the reverse of the leverage order.
    let lowest: Vec<(u64, f64)> = (inserted.ranked().into_iter().rev())
        .filter(|&(q, _)| q != seq)
        .take(over)
        .collect();
    assert!(
        inserted.ranks_as(evicted, &lowest),
        "upload {seq} evicted {evicted:?}; the lowest leverage were {lowest:?}"
    );
}

/// Every reader's answers are committed states (and a leverage reader's never go back).
fn check_readers(states: &[State], answers: &[Vec<Answer>]) {
    let (mut lev, mut sel, mut lists) = (0, 0, 0);
    for (r, answers) in answers.iter().enumerate() {
        let mut last = 0;
        for a in answers {
            match a {
                Answer::Leverage(a) => {
                    let t = check_leverage(states, a);
                    assert!(t >= last, "reader {r} saw state {t} after state {last}");
                    last = t;
                    lev += 1;
                }
                Answer::Select(a) => {
                    check_select(states, a);
                    sel += 1;
                }
                Answer::Listing(a) => {
                    check_listing(states, a);
                    lists += 1;
                }
            }
        }
    }
    eprintln!(
        "{} committed states; checked {lev} leverage, {sel} select and {lists} listing answers",
        states.len() - 1
    );
    assert!(
        lev > 0 && sel > 0 && lists > 0,
        "the readers ran alongside the writers"
    );
}

/// A leverage answer is the state after its largest seq (which holds that seq and none later),
/// with that state's scores and top k. Returns t.
fn check_leverage(states: &[State], a: &Leverage) -> usize {
    let seqs: Vec<u64> = a.scores.iter().map(|x| x.0).collect();
    let t = *seqs.last().expect("a non-empty answer") as usize;
    let state = states
        .get(t)
        .unwrap_or_else(|| panic!("seq {t} never committed"));
    assert_eq!(
        seqs, state.seqs,
        "a leverage answer is not the state after seq {t}"
    );
    for (&(q, got), want) in a.scores.iter().zip(&state.scores) {
        assert_score(got, *want, q, t);
    }
    let top: Vec<u64> = a.top.iter().map(|x| x.0).collect();
    assert!(
        state.ranks_as(&top, &state.top),
        "top_k {top:?} of state {t}; want {:?}",
        state.top
    );
    for &(q, got) in &a.top {
        assert_score(got, state.score(q).unwrap(), q, t);
    }
    t
}

/// A selection is the top k of some committed state that holds all of it.
fn check_select(states: &[State], got: &[(u64, f64)]) {
    let seqs: Vec<u64> = got.iter().map(|x| x.0).collect();
    let from = *seqs.iter().max().expect("a non-empty selection") as usize;
    let scores_match = |state: &State| {
        got.iter().all(|&(q, g)| {
            let w = state.score(q).unwrap();
            (g - w).abs() <= SCORE_TOLERANCE * w.abs()
        })
    };
    let found = states
        .get(from..)
        .unwrap_or_default()
        .iter()
        .any(|state| state.ranks_as(&seqs, &state.top) && scores_match(state));
    assert!(
        found,
        "the selection {got:?} is the top {K} of no committed state"
    );
}

/// A listing is the state after its largest seq.
fn check_listing(states: &[State], seqs: &[u64]) {
    let t = *seqs.last().expect("a non-empty listing") as usize;
    let state = states
        .get(t)
        .unwrap_or_else(|| panic!("seq {t} never committed"));
    assert_eq!(seqs, state.seqs, "a listing is not the state after seq {t}");
}

/// The leverage answer a writer got right after upload `seq` was acknowledged is a state at or
/// after it: it holds `seq`, unless a later upload it also shows evicted it.
fn check_read_your_writes(states: &[State], log: &BTreeMap<u64, Ack>, reads: &[(u64, Leverage)]) {
    assert_eq!(reads.len(), WRITERS * PER_WRITER);
    for (seq, a) in reads {
        let t = check_leverage(states, a) as u64;
        assert!(
            t >= *seq,
            "the read after upload {seq} showed the state after {t}"
        );
        let present = a.scores.iter().any(|x| x.0 == *seq);
        let evicted_since = (seq + 1..=t).any(|q| log[&q].evicted.contains(seq));
        assert!(
            present || evicted_since,
            "upload {seq} vanished by state {t}"
        );
    }
}

fn assert_score(got: f64, want: f64, seq: u64, t: usize) {
    assert!(
        (got - want).abs() <= SCORE_TOLERANCE * want.abs(),
        "entry {seq} in state {t}: score {got}, reference {want}"
    );
}
