//! Several replicas of `codemerge serve` on one PostgreSQL and one S3 bucket, each with a data
//! directory of its own (only its local caches), as a fleet runs them behind a load balancer.
//! Every replica answers every route, and together they keep the promises one server keeps:
//! seqs unique and gap-free per codebook under writers on different replicas, idempotency keys
//! honoured across replicas, capacity and eviction exact, reference counts exact; what one
//! replica acknowledged is in the next answer of another (read-your-writes); every replica
//! answers the same scores (to 1e-9 relative, and those of an f64 reference), selections and
//! merge bytes; a replica killed mid-upload loses nothing acknowledged and leaves nothing, and
//! a new one on an empty data directory serves everything; with PostgreSQL stopped every
//! replica refuses writes with 503 and recovers by itself; a released chunk stays in the
//! bucket for `--chunk-grace-s`, so a download or merge that began before the release
//! completes, and after the grace and a sweep the bucket holds exactly the referenced chunks.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use futures_util::future::join_all;
use reqwest::multipart::Form;
use serde_json::{json, Value};

use crate::common::leverage::rows_leverage;
use crate::common::pg::{sql, PgServer};
use crate::common::*;

const REPLICAS: usize = 3;
const DIM: usize = 8;
const LAMBDA: f64 = 0.25;
/// The grace of the tests that wait for a sweep, in seconds.
const QUICK_GRACE: [&str; 2] = ["--chunk-grace-s", "1"];
/// Values of the multi-chunk checkpoints (14 MB: four 4 MiB chunks).
const BIG: usize = 3_500_000;

/// Writer `w`'s `i`-th fingerprint: values in [-1, 1) from splitmix64, so no two scores tie.
fn fingerprint(w: usize, i: usize) -> Vec<f32> {
    let mut x = ((w as u64) << 32 | i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    (0..DIM)
        .map(|_| {
            x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// A checkpoint with the backbone every entry shares (one chunk they all hold) and `head`.
fn with_head(head: &[f32]) -> Vec<u8> {
    let backbone: Vec<f32> = (0..1024).map(|j| j as f32 * 0.125).collect();
    safetensors_file(&[f32_tensor("backbone", &backbone), f32_tensor("head", head)])
}

/// Writer `w`'s `i`-th checkpoint: a head of its own.
fn checkpoint(w: usize, i: usize) -> Vec<u8> {
    let head: Vec<f32> = (0..16)
        .map(|j| (w * 1000 + i * 16 + j) as f32 * 0.5)
        .collect();
    with_head(&head)
}

/// A checkpoint of one tensor over several chunks, different for each `i`.
fn big_checkpoint(i: usize) -> Vec<u8> {
    let w: Vec<f32> = (0..BIG)
        .map(|j| ((j * 31 + i * 17) % 1013) as f32 - 506.0)
        .collect();
    safetensors_file(&[f32_tensor("w", &w)])
}

/// Writer `w`'s `i`-th upload, its metadata naming it.
fn form(w: usize, i: usize) -> Form {
    entry_form(&fingerprint(w, i), checkpoint(w, i))
        .text("metadata", json!({"w": w, "i": i}).to_string())
}

fn keyed(key: &str, i: usize) -> Form {
    form(0, i).text("key", key.to_owned())
}

/// A codebook of `DIM`-long fingerprints scored with `LAMBDA` over every row, and `extra`.
fn config(extra: Value) -> Value {
    let mut config = json!({"fingerprint_dim": DIM, "lambda": LAMBDA, "normalization": "rows"});
    config
        .as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    config
}

fn pg_of(fleet: &Engine) -> &PgServer {
    match fleet {
        Engine::PgS3(pg, _) => pg,
        _ => unreachable!("the replicas run on PostgreSQL and S3"),
    }
}

fn servers(rs: &[Replica]) -> Vec<&Server> {
    rs.iter().map(|r| &r.server).collect()
}

/// An acknowledged upload: writer `w`'s `i`-th, the seq it got and what it evicted.
struct Ack {
    w: usize,
    i: usize,
    seq: u64,
    evicted: Vec<u64>,
}

/// `form(w, i)` into `name` on `s`, which must acknowledge it with 201.
async fn acked(c: &reqwest::Client, s: &Server, name: &str, w: usize, i: usize) -> Ack {
    let (st, body) = upload(c, s, name, form(w, i)).await;
    assert_eq!(st, 201, "writer {w} upload {i} to {}: {body}", s.base);
    let evicted = body["evicted"].as_array().unwrap();
    Ack {
        w,
        i,
        seq: body["seq"].as_u64().unwrap(),
        evicted: evicted.iter().map(|v| v.as_u64().unwrap()).collect(),
    }
}

/// Writer `w`: `n` uploads into `name` on replica `w % len`, one after the other. With
/// `probe`, after each acknowledgement the next request to the next replica must include it.
async fn write(
    c: &reqwest::Client,
    rs: &[&Server],
    name: &str,
    w: usize,
    n: usize,
    probe: bool,
) -> Vec<Ack> {
    let (mine, next) = (rs[w % rs.len()], rs[(w + 1) % rs.len()]);
    let mut acks = Vec::new();
    for i in 0..n {
        let ack = acked(c, mine, name, w, i).await;
        if probe {
            read_your_write(c, next, name, ack.seq, i).await;
        }
        acks.push(ack);
    }
    acks
}

/// `POST .../select` of `name` on `s` with `req`.
async fn select(c: &reqwest::Client, s: &Server, name: &str, req: &Value) -> (u16, Value) {
    let url = s.url(&format!("/v1/codebooks/{name}/select"));
    let r = c.post(url).json(req).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

/// The next request to `s` includes the acknowledged entry `seq`: its scores, its listing, a
/// selection or a merge of it (which one by `kind`).
async fn read_your_write(c: &reqwest::Client, s: &Server, name: &str, seq: u64, kind: usize) {
    let path = |p: &str| format!("/v1/codebooks/{name}{p}");
    let seen = match kind % 4 {
        0 => {
            let (_, lev) = get_json(c, s, &path("/leverage")).await;
            scores_of(&lev).iter().any(|(q, _)| *q == seq)
        }
        1 => {
            let after = format!("/entries?after={}&limit=1", seq - 1);
            seqs_of(&get_json(c, s, &path(&after)).await.1["entries"]) == [seq]
        }
        2 => {
            let explicit = json!({"strategy": "explicit", "seqs": [seq]});
            let (st, selection) = select(c, s, name, &explicit).await;
            st == 200 && seqs_of(&selection["selected"]) == [seq]
        }
        _ => {
            let merged = format!("/merged?strategy=explicit&seqs={seq}");
            let r = c.get(s.url(&path(&merged))).send().await.unwrap();
            r.status() == 200 && r.headers()["x-codemerge-selected"] == seq.to_string().as_str()
        }
    };
    assert!(seen, "{} does not show entry {seq} (probe {kind})", s.base);
}

/// Seqs: one per acknowledged upload, each writer's in the order it sent them, together
/// 1..=n with none missing.
fn assert_gap_free(by_writer: &[Vec<Ack>]) {
    let mut all = BTreeSet::new();
    for acks in by_writer {
        let seqs: Vec<u64> = acks.iter().map(|a| a.seq).collect();
        assert!(seqs.windows(2).all(|p| p[0] < p[1]), "one writer: {seqs:?}");
        for q in seqs {
            assert!(all.insert(q), "seq {q} given twice");
        }
    }
    let n = all.len() as u64;
    assert_eq!(all, (1..=n).collect::<BTreeSet<_>>(), "seqs are 1..={n}");
}

/// `list` (an entries listing) is exactly the uploads `acks` (by seq and metadata); returns
/// each one's seq and the fingerprint it sent, in seq order.
fn acknowledged(list: &Value, acks: &[&Ack]) -> Vec<(u64, Vec<f32>)> {
    let by_seq: BTreeMap<u64, &Ack> = acks.iter().map(|a| (a.seq, *a)).collect();
    let listed = seqs_of(&list["entries"]);
    assert_eq!(listed, by_seq.keys().copied().collect::<Vec<_>>(), "{list}");
    let entries = list["entries"].as_array().unwrap();
    entries
        .iter()
        .map(|e| {
            let a = by_seq[&e["seq"].as_u64().unwrap()];
            assert_eq!(
                e["metadata"],
                json!({"w": a.w, "i": a.i}),
                "entry {}",
                a.seq
            );
            (a.seq, fingerprint(a.w, a.i))
        })
        .collect()
}

/// The f64 reference scores of `rows` (seq, fingerprint), in seq order.
fn reference(rows: &[(u64, Vec<f32>)]) -> Vec<(u64, f64)> {
    let z: Vec<&[f32]> = rows.iter().map(|(_, f)| &f[..]).collect();
    rows.iter()
        .map(|(q, _)| *q)
        .zip(rows_leverage(&z, LAMBDA))
        .collect()
}

/// The `k` seqs of the leverage selection of `scores`: highest first, equal ones larger seq
/// first.
fn top(scores: &[(u64, f64)], k: usize) -> Vec<u64> {
    let mut ranked = scores.to_vec();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(b.0.cmp(&a.0)));
    ranked.iter().take(k).map(|(q, _)| *q).collect()
}

fn scores_of(lev: &Value) -> Vec<(u64, f64)> {
    let scores = lev["scores"].as_array().unwrap_or_else(|| panic!("{lev}"));
    scores
        .iter()
        .map(|x| (x["seq"].as_u64().unwrap(), x["score"].as_f64().unwrap()))
        .collect()
}

fn assert_scores(got: &[(u64, f64)], want: &[(u64, f64)], rel: f64, what: &str) {
    let seqs = |v: &[(u64, f64)]| v.iter().map(|(q, _)| *q).collect::<Vec<_>>();
    assert_eq!(seqs(got), seqs(want), "{what}: the same entries");
    for ((q, g), (_, w)) in got.iter().zip(want) {
        assert!(
            (g - w).abs() <= rel * w.abs().max(1e-12),
            "{what}: entry {q} scores {g}, want {w}"
        );
    }
}

/// Every server answers `path` with the same JSON (status 200); returns it.
async fn same_json(c: &reqwest::Client, all: &[&Server], path: &str) -> Value {
    let first = get_json(c, all[0], path).await;
    assert_eq!(first.0, 200, "{path}: {}", first.1);
    for s in &all[1..] {
        let got = get_json(c, s, path).await;
        assert_eq!(got, first, "{path} on {} and on {}", all[0].base, s.base);
    }
    first.1
}

/// Every server answers merge `path` with the same weights (to 1e-9 relative) and the same
/// tensors (to 1e-6), and with the same bytes where its weights are the same bits, which the
/// rounding of leverage weights makes all but certain (`math::select::leverage_weights`);
/// returns the first server's bytes.
async fn same_merge(c: &reqwest::Client, all: &[&Server], path: &str) -> Vec<u8> {
    let merge = |s: &Server| {
        let url = s.url(path);
        async move {
            let r = c.get(url).send().await.unwrap();
            assert_eq!(r.status(), 200, "{path}");
            let weights = r.headers()["x-codemerge-weights"]
                .to_str()
                .unwrap()
                .to_string();
            (weights, r.bytes().await.unwrap().to_vec())
        }
    };
    let (want_w, first) = merge(all[0]).await;
    let floats = |w: &str| -> Vec<f64> { w.split(',').map(|x| x.parse().unwrap()).collect() };
    let mut identical = 0;
    for s in &all[1..] {
        let (w, bytes) = merge(s).await;
        for (g, x) in floats(&w).iter().zip(floats(&want_w)) {
            assert!(
                (g - x).abs() <= 1e-9 * x,
                "{path} on {}: weights {w} vs {want_w}",
                s.base
            );
        }
        if w == want_w {
            assert!(
                bytes == first,
                "{path} on {}: the same weights, other bytes",
                s.base
            );
            identical += 1;
        }
        assert_tensors_close(&bytes, &first, &format!("{path} on {}", s.base));
    }
    assert!(
        identical > 0,
        "{path}: no two replicas had the same weights"
    );
    first
}

/// Two safetensors files of the same F32 tensors, equal to 1e-6 relative.
fn assert_tensors_close(got: &[u8], want: &[u8], what: &str) {
    let (got, want) = (
        safetensors::SafeTensors::deserialize(got).unwrap(),
        safetensors::SafeTensors::deserialize(want).unwrap(),
    );
    let sorted = |t: &safetensors::SafeTensors| {
        let mut names: Vec<String> = t.names().into_iter().map(str::to_string).collect();
        names.sort();
        names
    };
    assert_eq!(sorted(&got), sorted(&want), "{what}");
    let f = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|x| f32::from_le_bytes(x.try_into().unwrap()))
            .collect()
    };
    for name in sorted(&want) {
        let (g, w) = (got.tensor(&name).unwrap(), want.tensor(&name).unwrap());
        assert_eq!(
            (g.dtype(), g.shape()),
            (w.dtype(), w.shape()),
            "{what}: {name}"
        );
        assert_eq!(g.dtype(), safetensors::Dtype::F32, "{what}: {name}");
        for (a, b) in f(g.data()).iter().zip(f(w.data())) {
            assert!(
                (a - b).abs() <= 1e-6 * b.abs().max(1e-30),
                "{what}: {name}: {a} vs {b}"
            );
        }
    }
}

/// Every server's scores of `name`: the same entries, the same scores to 1e-9 relative.
async fn same_scores(c: &reqwest::Client, all: &[&Server], name: &str) -> Vec<(u64, f64)> {
    let path = format!("/v1/codebooks/{name}/leverage");
    let first = scores_of(&get_json(c, all[0], &path).await.1);
    for s in &all[1..] {
        let got = scores_of(&get_json(c, s, &path).await.1);
        assert_scores(&got, &first, 1e-9, &s.base);
    }
    first
}

/// Every server scores `name` alike, and as the f64 reference `want` (to 1e-6 relative, the
/// tolerance of the other tests against it).
async fn assert_scores_are(c: &reqwest::Client, all: &[&Server], name: &str, want: &[(u64, f64)]) {
    let got = same_scores(c, all, name).await;
    assert_scores(&got, want, 1e-6, "the f64 reference");
}

/// Every server's answer to `POST .../select` with `req`: the same seqs in the same order,
/// scores and weights the same to 1e-9 relative (replicas whose leverage engines took the
/// rows in by different paths differ in the last bits); returns the first.
async fn same_selection(c: &reqwest::Client, all: &[&Server], name: &str, req: Value) -> Value {
    let mut answers = Vec::new();
    for s in all {
        answers.push(select(c, s, name, &req).await);
    }
    assert_eq!(answers[0].0, 200, "{}", answers[0].1);
    let picked = |a: &Value, key: &str| -> Vec<(u64, f64)> {
        let selected = a["selected"].as_array().expect("a selection");
        selected
            .iter()
            .map(|e| (e["seq"].as_u64().unwrap(), e[key].as_f64().unwrap()))
            .collect()
    };
    for (st, a) in &answers[1..] {
        assert_eq!(*st, 200, "{a}");
        for key in ["score", "weight"] {
            assert_scores(&picked(a, key), &picked(&answers[0].1, key), 1e-9, key);
        }
    }
    answers.swap_remove(0).1
}

/// The references the records hold, counted from them: each entry's `chunks`, each
/// codebook's schema chunk and its base's chunks (those its manifest names, and itself).
async fn held(fleet: &Engine) -> BTreeMap<String, i64> {
    let pg = pg_of(fleet);
    let by_entries = "SELECT c FROM entries, jsonb_array_elements_text(record->'chunks') AS c";
    let mut chunks: Vec<String> = sql(pg, by_entries).await.iter().map(|r| r.get(0)).collect();
    for r in sql(
        pg,
        "SELECT record->>'schema', record->>'base' FROM codebooks",
    )
    .await
    {
        chunks.extend(r.get::<_, Option<String>>(0));
        if let Some(base) = r.get::<_, Option<String>>(1) {
            chunks.extend(manifest_chunks(fleet, &base));
        }
    }
    let mut held = BTreeMap::new();
    for c in chunks {
        *held.entry(c).or_insert(0) += 1;
    }
    held
}

/// The distinct chunks of the stored checkpoint whose manifest is chunk `id`, read from the
/// bucket: its tensors', its header and the manifest.
fn manifest_chunks(fleet: &Engine, id: &str) -> BTreeSet<String> {
    let bucket = fleet.bucket();
    let file = bucket
        .get(id)
        .unwrap_or_else(|| panic!("manifest {id} is in the bucket"));
    let m: Value = serde_json::from_slice(&std::fs::read(file).unwrap()).unwrap();
    let tensors = m["tensors"].as_array().unwrap();
    let data = tensors.iter().flat_map(|t| t["chunks"].as_array().unwrap());
    data.chain([&m["header"]])
        .map(|c| c.as_str().unwrap().to_owned())
        .chain([id.to_owned()])
        .collect()
}

/// Rows of (hex chunk id, count).
async fn counts(pg: &PgServer, query: &str) -> BTreeMap<String, i64> {
    let rows = sql(pg, query).await;
    rows.iter().map(|r| (r.get(0), r.get(1))).collect()
}

/// The tables count exactly the references the records hold, over all codebooks (`chunks`)
/// and per codebook (`codebook_chunks`).
async fn assert_counts_exact(fleet: &Engine) {
    let (pg, held) = (pg_of(fleet), held(fleet).await);
    let global = counts(
        pg,
        "SELECT encode(id, 'hex'), refs FROM chunks WHERE refs > 0",
    )
    .await;
    assert_eq!(global, held, "the chunks table");
    let per_codebook = "SELECT encode(chunk, 'hex'), sum(refs)::bigint FROM codebook_chunks \
                        GROUP BY chunk HAVING sum(refs) > 0";
    assert_eq!(counts(pg, per_codebook).await, held, "codebook_chunks");
}

fn names<V>(m: BTreeMap<String, V>) -> BTreeSet<String> {
    m.into_keys().collect()
}

/// After the grace and a sweep (within grace + max(grace / 2, 1) + 2 s), the bucket holds
/// exactly the chunks the records hold, and the chunks table only their rows.
async fn assert_bucket_settles(fleet: &Engine, grace_s: f64) {
    let bound = Duration::from_secs_f64(grace_s + (grace_s / 2.0).max(1.0) + 2.0);
    let settled = || async move { names(fleet.bucket()) == names(held(fleet).await) };
    // Whether it settled in time or not, the assertions below show what is there.
    eventually_async(bound, settled).await;
    let held = held(fleet).await;
    assert_eq!(names(fleet.bucket()), names(held.clone()), "the bucket");
    let rows = counts(pg_of(fleet), "SELECT encode(id, 'hex'), refs FROM chunks").await;
    assert_eq!(rows, held, "the chunks table after the sweep");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn writers_on_every_replica_get_gap_free_seqs_and_every_replica_answers_alike() {
    let (c, fleet) = (client(), Engine::pg_s3());
    let rs = fleet.replicas(REPLICAS, &[]);
    let all = servers(&rs);
    create(&c, all[0], "c", config(json!({}))).await;
    let r = c.put(all[1].url("/v1/codebooks/c/base"));
    let r = r.body(with_head(&[-1.0; 16])).send().await.unwrap();
    assert_eq!(
        r.status(),
        201,
        "the codebook created on one replica is on the next"
    );
    let writers = (0..2 * REPLICAS).map(|w| write(&c, &all, "c", w, 6, true));
    let by_writer = join_all(writers).await;
    assert_gap_free(&by_writer);

    let list = same_json(&c, &all, "/v1/codebooks/c/entries?limit=1000").await;
    let acks: Vec<&Ack> = by_writer.iter().flatten().collect();
    let want = reference(&acknowledged(&list, &acks));
    same_json(&c, &all, "/v1/codebooks/c").await;
    assert_scores_are(&c, &all, "c", &want).await;
    let selection = same_selection(&c, &all, "c", json!({"k": 5})).await;
    assert_eq!(seqs_of(&selection["selected"]), top(&want, 5));
    let merged = same_merge(&c, &all, "/v1/codebooks/c/merged?k=3&method=ties").await;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&merged).unwrap();
    let selected = &meta.metadata().as_ref().unwrap()["codemerge.selected"];
    assert_eq!(
        serde_json::from_str::<Vec<u64>>(selected).unwrap(),
        top(&want, 3)
    );
    for (w, acks) in by_writer.iter().enumerate() {
        let last = acks.last().unwrap();
        let path = format!("/v1/codebooks/c/entries/{}/checkpoint", last.seq);
        let got = get_bytes(&c, all[(w + 2) % REPLICAS], &path).await;
        assert!(
            got == checkpoint(w, last.i),
            "entry {} byte for byte",
            last.seq
        );
    }
    assert_counts_exact(&fleet).await;
}

/// Commits come in seq order: at seq s of a capacity-`cap` codebook that evicts the oldest,
/// the entries are s - cap + 1..=s, and s evicted s - cap.
fn assert_oldest_evicted(acks: &[&Ack], cap: u64) {
    for a in acks {
        let want = if a.seq > cap {
            vec![a.seq - cap]
        } else {
            vec![]
        };
        assert_eq!(a.evicted, want, "upload {}", a.seq);
    }
}

/// Replays `acks` in seq order against the f64 reference: each insert past `cap` evicted one
/// entry, never itself, with the lowest score of the entries after the insert (to 1e-6).
/// Returns the survivors.
fn replay_lowest_leverage<'a>(acks: &[&'a Ack], cap: usize) -> Vec<&'a Ack> {
    let mut sorted = acks.to_vec();
    sorted.sort_by_key(|a| a.seq);
    let mut present: Vec<&Ack> = Vec::new();
    for a in sorted {
        present.push(a);
        if present.len() <= cap {
            assert!(
                a.evicted.is_empty(),
                "upload {} evicted {:?}",
                a.seq,
                a.evicted
            );
            continue;
        }
        assert_eq!(
            a.evicted.len(),
            1,
            "upload {} evicted {:?}",
            a.seq,
            a.evicted
        );
        let rows: Vec<_> = present
            .iter()
            .map(|p| (p.seq, fingerprint(p.w, p.i)))
            .collect();
        let scores = reference(&rows);
        let others = scores.iter().filter(|(q, _)| *q != a.seq);
        let lowest = others.map(|(_, s)| *s).fold(f64::INFINITY, f64::min);
        let gone = scores.iter().position(|(q, _)| *q == a.evicted[0]);
        let gone = gone.unwrap_or_else(|| panic!("upload {} evicted an absent entry", a.seq));
        assert!(scores[gone].0 != a.seq, "upload {} evicted itself", a.seq);
        assert!(
            scores[gone].1 <= lowest * (1.0 + 1e-6),
            "upload {} evicted {:?}, the lowest is {lowest}: {scores:?}",
            a.seq,
            scores[gone]
        );
        present.remove(gone);
    }
    present
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn capacity_and_eviction_are_exact_across_replicas_and_evicted_chunks_leave_the_bucket() {
    let (c, fleet) = (client(), Engine::pg_s3());
    let rs = fleet.replicas(REPLICAS, &QUICK_GRACE);
    let all = servers(&rs);
    let (old_cap, lev_cap) = (5, 6);
    let oldest = json!({"capacity": old_cap, "eviction": "oldest"});
    create(&c, all[0], "old", config(oldest)).await;
    let lowest = json!({"capacity": lev_cap, "eviction": "lowest_leverage"});
    create(&c, all[1], "lev", config(lowest)).await;
    let books = ["old", "lev"];
    let writers = (0..4 * REPLICAS).map(|w| write(&c, &all, books[w % 2], w, 4, false));
    let by_writer = join_all(writers).await;
    let (old, lev): (Vec<_>, Vec<_>) = by_writer
        .into_iter()
        .enumerate()
        .partition(|(w, _)| w % 2 == 0);
    let old: Vec<Vec<Ack>> = old.into_iter().map(|(_, a)| a).collect();
    let lev: Vec<Vec<Ack>> = lev.into_iter().map(|(_, a)| a).collect();
    assert_gap_free(&old);
    assert_gap_free(&lev);

    // `oldest`: the survivors are the newest `capacity` seqs.
    let old: Vec<&Ack> = old.iter().flatten().collect();
    assert_oldest_evicted(&old, old_cap as u64);
    let n = old.len() as u64;
    let survivors: Vec<&Ack> = old
        .into_iter()
        .filter(|a| a.seq > n - old_cap as u64)
        .collect();
    let list = same_json(&c, &all, "/v1/codebooks/old/entries").await;
    assert_eq!(acknowledged(&list, &survivors).len(), old_cap);

    // `lowest_leverage`: each eviction the reference's lowest, the survivors scored alike.
    let lev: Vec<&Ack> = lev.iter().flatten().collect();
    let survivors = replay_lowest_leverage(&lev, lev_cap);
    let list = same_json(&c, &all, "/v1/codebooks/lev/entries").await;
    let want = reference(&acknowledged(&list, &survivors));
    assert_scores_are(&c, &all, "lev", &want).await;

    assert_counts_exact(&fleet).await;
    assert_bucket_settles(&fleet, 1.0).await;
}

/// The same key and content sent to `a` and `b` at once.
async fn twice(c: &reqwest::Client, a: &Server, b: &Server, j: usize) -> [(u16, Value); 2] {
    let key = format!("job-{j}");
    let (x, y) = tokio::join!(
        upload(c, a, "k", keyed(&key, j)),
        upload(c, b, "k", keyed(&key, j))
    );
    [x, y]
}

async fn codebook_names(c: &reqwest::Client, s: &Server) -> Vec<String> {
    let (st, list) = get_json(c, s, "/v1/codebooks").await;
    assert_eq!(st, 200, "{list}");
    let codebooks = list["codebooks"].as_array().unwrap();
    codebooks
        .iter()
        .map(|b| b["name"].as_str().unwrap().into())
        .collect()
}

fn code(body: &Value) -> Option<&str> {
    body["error"]["code"].as_str()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn idempotency_keys_creates_and_deletes_hold_across_replicas() {
    let (c, fleet) = (client(), Engine::pg_s3());
    let rs = fleet.replicas(REPLICAS, &QUICK_GRACE);
    let all = servers(&rs);
    create(&c, all[0], "k", config(json!({}))).await;
    assert_eq!(get_json(&c, all[1], "/v1/codebooks/k").await.0, 200);
    assert_eq!(codebook_names(&c, all[2]).await, ["k"]);

    // One key and content, to one replica then another: one entry, then its replay.
    let (st, first) = upload(&c, all[0], "k", keyed("job-0", 0)).await;
    assert_eq!(st, 201, "{first}");
    let (st, again) = upload(&c, all[1], "k", keyed("job-0", 0)).await;
    assert_eq!((st, &again["seq"]), (200, &first["seq"]), "{again}");
    let (st, other) = upload(&c, all[2], "k", keyed("job-0", 1)).await;
    assert_eq!((st, code(&other)), (409, Some("idempotency_conflict")));
    // To two replicas at once: one entry, which both answers name, 201 and 200.
    let pairs = (1..=6).map(|j| twice(&c, all[j % 3], all[(j + 1) % 3], j));
    let mut seqs = BTreeSet::new();
    for (j, [(sa, a), (sb, b)]) in (1..).zip(join_all(pairs).await) {
        assert_eq!(
            BTreeSet::from([sa, sb]),
            BTreeSet::from([200, 201]),
            "job-{j}: {a} {b}"
        );
        assert_eq!(a["seq"], b["seq"], "job-{j}");
        seqs.insert(a["seq"].as_u64().unwrap());
    }
    assert_eq!(seqs, (2..=7).collect::<BTreeSet<_>>());
    let list = same_json(&c, &all, "/v1/codebooks/k/entries").await;
    assert_eq!(seqs_of(&list["entries"]), (1..=7).collect::<Vec<_>>());

    // An entry deleted on one replica is gone from the next answer of the others, its key too.
    assert_eq!(delete(&c, all[0], "/v1/codebooks/k/entries/1").await, 204);
    let (st, body) = get_json(&c, all[1], "/v1/codebooks/k/entries/1").await;
    assert_eq!((st, code(&body)), (404, Some("entry_not_found")));
    let scored: Vec<u64> = scores_of(&get_json(&c, all[2], "/v1/codebooks/k/leverage").await.1)
        .iter()
        .map(|(q, _)| *q)
        .collect();
    assert_eq!(scored, (2..=7).collect::<Vec<_>>());
    let (st, body) = upload(&c, all[2], "k", keyed("job-0", 0)).await;
    assert_eq!((st, body["seq"].as_u64()), (201, Some(8)), "{body}");

    // So is a deleted codebook; made again on another replica, it starts afresh.
    assert_eq!(delete(&c, all[2], "/v1/codebooks/k").await, 204);
    let (st, body) = get_json(&c, all[0], "/v1/codebooks/k").await;
    assert_eq!((st, code(&body)), (404, Some("codebook_not_found")));
    assert!(codebook_names(&c, all[1]).await.is_empty());
    let (st, body) = upload(&c, all[0], "k", keyed("job-1", 1)).await;
    assert_eq!((st, code(&body)), (404, Some("codebook_not_found")));
    assert_eq!(get_json(&c, all[1], "/v1/codebooks/k/entries").await.0, 404);
    let r = c
        .put(all[1].url("/v1/codebooks/k"))
        .json(&config(json!({})));
    assert_eq!(r.send().await.unwrap().status(), 201);
    let (st, body) = upload(&c, all[2], "k", keyed("job-1", 1)).await;
    assert_eq!((st, body["seq"].as_u64()), (201, Some(1)), "{body}");
    let list = same_json(&c, &all, "/v1/codebooks/k/entries").await;
    assert_eq!(seqs_of(&list["entries"]), [1]);

    assert_counts_exact(&fleet).await;
    assert_bucket_settles(&fleet, 1.0).await;
}

/// Sends `victim` most of a multi-chunk upload into `name`, waits until it has received more
/// than two chunks of it, and returns the socket that holds the upload open.
async fn half_upload(c: &reqwest::Client, victim: &Server, name: &str) -> std::net::TcpStream {
    let received = "codemerge_uploaded_bytes_total";
    let before = metric(c, victim, received).await;
    let (fp, big) = (
        serde_json::to_string(&fingerprint(99, 0)).unwrap(),
        big_checkpoint(0),
    );
    let sock = partial_upload(victim, name, &fp, &big, big.len() * 3 / 4);
    let far = || async move { metric(c, victim, received).await >= before + (8 << 20) as f64 };
    assert!(
        eventually_async(Duration::from_secs(30), far).await,
        "the upload got far enough to write chunks"
    );
    sock
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_replica_killed_mid_upload_loses_nothing_and_a_new_one_on_an_empty_dir_serves_alike() {
    let (c, fleet) = (client(), Engine::pg_s3());
    let mut rs = fleet.replicas(REPLICAS, &QUICK_GRACE);
    create(&c, &rs[0], "c", config(json!({}))).await;
    create(&c, &rs[1], "big", config(json!({}))).await;
    let mut by_writer = vec![Vec::new()];
    for (r, s) in rs.iter().enumerate() {
        by_writer[0].push(acked(&c, s, "c", 100 + r, 0).await);
    }

    // kill -9 of a replica with an upload half received, while the others take uploads.
    let victim = rs.pop().unwrap();
    let sock = half_upload(&c, &victim, "big").await;
    let all = servers(&rs);
    let writers = join_all((0..4).map(|w| write(&c, &all, "c", w, 2, false)));
    let (written, victim_dir) = tokio::join!(writers, async { victim.kill9() });
    drop(sock);
    by_writer.extend(written);
    assert_gap_free(&by_writer);
    let acks: Vec<&Ack> = by_writer.iter().flatten().collect();
    let list = same_json(&c, &all, "/v1/codebooks/c/entries").await;
    let want = reference(&acknowledged(&list, &acks));
    let list = same_json(&c, &all, "/v1/codebooks/big/entries").await;
    assert_eq!(list["entries"], json!([]), "no partial entry");
    assert_counts_exact(&fleet).await;
    // The dead upload's chunks are leased (for an hour at least) by the killed server; it
    // drops its old leases when it starts again on its data directory.
    let restarted = fleet.replica_on(victim_dir, &QUICK_GRACE);
    assert_bucket_settles(&fleet, 1.0).await;
    drop(restarted);

    // A replica on a new, empty data directory serves everything as the others do.
    let fresh = fleet.replica(&QUICK_GRACE);
    let all = [all[0], all[1], &fresh.server];
    same_json(&c, &all, "/v1/codebooks").await;
    same_json(&c, &all, "/v1/codebooks/c/entries").await;
    assert_scores_are(&c, &all, "c", &want).await;
    same_merge(&c, &all, "/v1/codebooks/c/merged?k=3").await;
    for a in &acks {
        let path = format!("/v1/codebooks/c/entries/{}/checkpoint", a.seq);
        let got = get_bytes(&c, &fresh, &path).await;
        assert!(got == checkpoint(a.w, a.i), "entry {} byte for byte", a.seq);
    }
    let next = acked(&c, &fresh, "c", 200, 0).await;
    assert_eq!(next.seq, acks.len() as u64 + 1);
    read_your_write(&c, all[0], "c", next.seq, 1).await;
}

/// A 503 `metadata_unavailable` that says when to retry.
async fn assert_metadata_unavailable(r: reqwest::Response, what: &str) {
    let retry = r
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_owned());
    let status = r.status().as_u16();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    assert_eq!(
        (status, code(&body)),
        (503, Some("metadata_unavailable")),
        "{what}: {body}"
    );
    let secs = retry.and_then(|s| s.parse::<u64>().ok());
    assert!(secs.is_some_and(|s| s >= 1), "{what}: Retry-After {secs:?}");
}

/// The upload, sent again while `s` answers 503 (as a client honouring Retry-After does), for
/// up to 20 s; the first other answer.
async fn upload_once_recovered(c: &reqwest::Client, s: &Server, w: usize) -> (u16, Value) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (st, body) = upload(c, s, "c", form(w, 1)).await;
        if st != 503 || Instant::now() > deadline {
            return (st, body);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_postgres_stopped_every_replica_refuses_writes_and_recovers_by_itself() {
    let (c, mut fleet) = (client(), Engine::pg_s3());
    let rs = fleet.replicas(REPLICAS, &[]);
    let all = servers(&rs);
    create(&c, all[0], "c", config(json!({}))).await;
    let mut acks = Vec::new();
    for (r, s) in all.iter().enumerate() {
        acks.push(acked(&c, s, "c", r, 0).await);
    }
    let Engine::PgS3(pg, _) = &mut fleet else {
        unreachable!()
    };
    pg.stop();
    for (r, s) in all.iter().enumerate() {
        let url = |p: &str| s.url(&format!("/v1/codebooks/{p}"));
        let up = c.post(url("c/entries")).multipart(form(r, 1)).send().await;
        assert_metadata_unavailable(up.unwrap(), "an upload").await;
        let made = c
            .put(url(&format!("t{r}")))
            .json(&config(json!({})))
            .send()
            .await;
        assert_metadata_unavailable(made.unwrap(), "a create").await;
        let gone = c.delete(url("c/entries/1")).send().await;
        assert_metadata_unavailable(gone.unwrap(), "a delete").await;
        // A read answers the state it knows, or that it cannot know it: nothing else.
        let (st, lev) = get_json(&c, s, "/v1/codebooks/c/leverage").await;
        let known = st == 200 && lev["n"] == 3;
        assert!(
            known || (st, code(&lev)) == (503, Some("metadata_unavailable")),
            "{lev}"
        );
    }

    pg.resume();
    for (r, s) in all.iter().enumerate() {
        let (st, body) = upload_once_recovered(&c, s, r).await;
        let seq = 4 + r as u64;
        assert_eq!(
            (st, body["seq"].as_u64()),
            (201, Some(seq)),
            "{}: {body}",
            s.base
        );
        read_your_write(&c, all[(r + 1) % REPLICAS], "c", seq, 1).await;
        acks.push(Ack {
            w: r,
            i: 1,
            seq,
            evicted: Vec::new(),
        });
    }
    let list = same_json(&c, &all, "/v1/codebooks/c/entries").await;
    acknowledged(&list, &acks.iter().collect::<Vec<_>>());
    let rows = sql(pg, "SELECT seq FROM entries ORDER BY seq").await;
    let seqs: Vec<i64> = rows.iter().map(|r| r.get(0)).collect();
    assert_eq!(
        seqs,
        [1, 2, 3, 4, 5, 6],
        "nothing the outage refused was stored"
    );
    let codebooks = sql(pg, "SELECT name FROM codebooks").await;
    assert_eq!(codebooks.len(), 1);
}

/// The first MiB of a 200 answer's body; the answer keeps the rest.
async fn first_mib(mut r: reqwest::Response) -> (reqwest::Response, Vec<u8>) {
    assert_eq!(r.status(), 200);
    let mut got = Vec::new();
    while got.len() < 1 << 20 {
        got.extend_from_slice(&r.chunk().await.unwrap().expect("more than a MiB"));
    }
    (r, got)
}

/// The whole body of an answer [`first_mib`] began.
async fn the_rest((mut r, mut got): (reqwest::Response, Vec<u8>)) -> Vec<u8> {
    while let Some(b) = r.chunk().await.expect("the stream completes") {
        got.extend_from_slice(&b);
    }
    got
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_download_and_a_merge_outlive_a_delete_on_another_replica_within_the_grace() {
    let (c, fleet) = (client(), Engine::pg_s3());
    // Uncompressed, so that entry 1's chunks are its own: compressed, entry 2's would be
    // deltas of them and keep them (tests/it/compression.rs).
    let grace = ["--chunk-grace-s", "3", "--compress", "none"];
    let a = fleet.replica(&grace);
    // B reads every chunk from the bucket: no local chunk cache, no merge cache.
    let uncached = ["--chunk-cache-bytes", "0", "--merge-cache-bytes", "0"];
    let b = fleet.replica(&[&grace[..], &uncached[..]].concat());
    create(&c, &a, "g", config(json!({}))).await;
    let big = [big_checkpoint(1), big_checkpoint(2)];
    for (i, ck) in big.iter().enumerate() {
        let (st, body) = upload(&c, &a, "g", entry_form(&fingerprint(7, i), ck.clone())).await;
        assert_eq!(
            (st, body["seq"].as_u64()),
            (201, Some(i as u64 + 1)),
            "{body}"
        );
    }
    let merge = json!({"strategy": "explicit", "seqs": [1, 2]});
    let want_merged = merge_bytes(&c, &a, "g", merge.clone()).await.1;
    let query = "SELECT c FROM entries, jsonb_array_elements_text(record->'chunks') AS c \
                 WHERE codebook = 'g' AND seq = 1";
    let first: Vec<String> = sql(pg_of(&fleet), query)
        .await
        .iter()
        .map(|r| r.get(0))
        .collect();
    assert!(
        first.len() >= 5,
        "four data chunks, the header and the manifest: {first:?}"
    );

    // B begins a download of entry 1 and a merge of it, reads a MiB of each, and pauses.
    let download = c
        .get(b.url("/v1/codebooks/g/entries/1/checkpoint"))
        .send()
        .await;
    let download = first_mib(download.unwrap()).await;
    let merged = c
        .post(b.url("/v1/codebooks/g/merge"))
        .json(&merge)
        .send()
        .await;
    let merged = first_mib(merged.unwrap()).await;
    // A deletes the entry: the next request to B does not find it ...
    assert_eq!(delete(&c, &a, "/v1/codebooks/g/entries/1").await, 204);
    let (st, body) = get_json(&c, &b, "/v1/codebooks/g/entries/1").await;
    assert_eq!((st, code(&body)), (404, Some("entry_not_found")));
    // ... while B's streams, resumed within the grace, complete byte for byte.
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(the_rest(download).await == big[0], "the download");
    assert!(the_rest(merged).await == want_merged, "the merge");

    // After the grace and a sweep, the chunks only entry 1 held are gone.
    assert_bucket_settles(&fleet, 3.0).await;
    let held = held(&fleet).await;
    let released: Vec<&String> = first.iter().filter(|c| !held.contains_key(*c)).collect();
    assert!(released.len() >= 4, "entry 1's own chunks: {released:?}");
    let bucket = fleet.bucket();
    assert!(released.iter().all(|c| !bucket.contains_key(*c)));
}
