//! The fleet (issue 12): W training jobs at once, each step pushing one checkpoint of M MiB
//! and then pulling the merged teacher of K = 5 (`GET .../merged?k=5`, read to its end), each
//! job on a codebook of its own or all on one (`--shared`), while Q query clients loop
//! `GET .../leverage?k=5`. The codebooks keep 8 entries (eviction `oldest`), so the disk holds
//! a bounded amount whatever the number of steps, and start with K - 1 entries, so that every
//! timed merge reads K inputs. The figures are printed against references measured in the same
//! run (`refs`: the disk's write and read rates) and against one upload and one merge of the
//! same size on the idle server, before the fleet starts (the "step within 1.3x of upload
//! alone + merge alone" target).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::model::{entry_form, fingerprint, Model, DIM};
use crate::refs::{self, Disk};
use crate::server::Server;
use crate::stats::{load_average, median, Summary};

pub struct FleetArgs {
    pub workers: usize,
    pub model_mib: usize,
    pub steps: usize,
    pub shared: bool,
    pub query_clients: usize,
}

const K: usize = 5;
const CAPACITY: u64 = 8;
/// Checkpoint ids: the first K - 1 entries of every codebook (the same files everywhere, so
/// they are stored once), the idle server's uploads, and worker w's step s, 1 + w * STEP_IDS + s.
const PREFILL_ID: u64 = 1_000_000;
const IDLE_ID: u64 = 2_000_000;
const STEP_IDS: u64 = 10_000;

/// One step: its upload's and its merge's wall time, and the bytes the upload stored.
#[derive(Clone, Copy)]
struct Step {
    upload_s: f64,
    merge_s: f64,
    stored: u64,
}

impl Step {
    fn total_s(&self) -> f64 {
        self.upload_s + self.merge_s
    }
}

/// What the fleet did: each worker's steps, the wall time of them all, and the query clients'
/// latencies (ms) and errors.
struct Run {
    steps: Vec<Vec<Step>>,
    wall_s: f64,
    queries: Vec<f64>,
    query_errors: usize,
}

pub async fn run(server: &Server, c: &reqwest::Client, a: &FleetArgs) {
    let model = Arc::new(Model::new(a.model_mib));
    let disk = refs::measure(server.data_dir(), &model, K);
    let idle = idle_reference(server, c, &model).await;
    let books = codebooks(server, c, a, &model).await;
    let cache_before = cache_stats(c, server).await;
    let load_before = load_average();
    let run = drive(c, &books, &model, a).await;
    let cache_after = cache_stats(c, server).await;
    println!(
        "fleet: {} workers on {}, {:.1} MiB F32 checkpoints, {} steps each, {} query clients \
         (load average before {load_before}, after {})",
        a.workers,
        if a.shared {
            "one shared codebook"
        } else {
            "a codebook each"
        },
        model.mib(),
        a.steps,
        a.query_clients,
        load_average()
    );
    report_references(&disk, &idle, model.mib());
    report_run(&run, &disk, &idle, model.mib());
    println!(
        "  merge cache during the fleet: {} hits, {} misses",
        cache_after.0 - cache_before.0,
        cache_after.1 - cache_before.1
    );
}

/// On codebook `idle`, K - 1 entries and then three steps of upload + merge, nothing else
/// running: the median step.
async fn idle_reference(server: &Server, c: &reqwest::Client, model: &Model) -> Step {
    let book = server.codebook("idle");
    create(c, &book, model).await;
    let mut rng = StdRng::seed_from_u64(99);
    let mut steps = Vec::new();
    for i in 0..3 {
        steps.push(step(c, &book, model, IDLE_ID + i, &mut rng).await);
    }
    Step {
        upload_s: median(steps.iter().map(|s| s.upload_s).collect()),
        merge_s: median(steps.iter().map(|s| s.merge_s).collect()),
        stored: 0,
    }
}

/// The fleet's codebooks, made and given their first K - 1 entries.
async fn codebooks(
    server: &Server,
    c: &reqwest::Client,
    a: &FleetArgs,
    model: &Model,
) -> Vec<String> {
    let n = if a.shared { 1 } else { a.workers };
    let mut books = Vec::new();
    for b in 0..n {
        let book = server.codebook(&format!("fleet-{b}"));
        create(c, &book, model).await;
        books.push(book);
    }
    books
}

/// Creates `book` and uploads the K - 1 prefill checkpoints.
async fn create(c: &reqwest::Client, book: &str, model: &Model) {
    let config = serde_json::json!({
        "fingerprint_dim": DIM, "capacity": CAPACITY, "eviction": "oldest",
    });
    let r = c.put(book).json(&config).send().await.unwrap();
    assert!(r.status().is_success(), "create {book}: {}", r.status());
    let mut rng = StdRng::seed_from_u64(1);
    for i in 0..K as u64 - 1 {
        let file = model.checkpoint(PREFILL_ID + i);
        push(c, book, fingerprint(&mut rng), file).await;
    }
}

/// The workers' steps, with the query clients running until the last worker is done.
async fn drive(c: &reqwest::Client, books: &[String], model: &Arc<Model>, a: &FleetArgs) -> Run {
    let done = Arc::new(AtomicBool::new(false));
    let latencies = Arc::new(Mutex::new((Vec::new(), 0)));
    let queries: Vec<_> = (0..a.query_clients)
        .map(|q| {
            let url = format!("{}/leverage?k={K}", books[q % books.len()]);
            tokio::spawn(query(c.clone(), url, done.clone(), latencies.clone()))
        })
        .collect();
    let started = Instant::now();
    let workers: Vec<_> = (0..a.workers)
        .map(|w| {
            let (c, book, model) = (c.clone(), books[w % books.len()].clone(), model.clone());
            let steps = a.steps;
            tokio::spawn(async move {
                let mut rng = StdRng::seed_from_u64(100 + w as u64);
                let mut out = Vec::with_capacity(steps);
                for s in 0..steps as u64 {
                    let id = 1 + w as u64 * STEP_IDS + s;
                    out.push(step(&c, &book, &model, id, &mut rng).await);
                }
                out
            })
        })
        .collect();
    let mut steps = Vec::new();
    for t in workers {
        steps.push(t.await.unwrap());
    }
    let wall_s = started.elapsed().as_secs_f64();
    done.store(true, Ordering::SeqCst);
    for t in queries {
        t.await.unwrap();
    }
    let (queries, query_errors) = std::mem::take(&mut *latencies.lock().unwrap());
    Run {
        steps,
        wall_s,
        queries,
        query_errors,
    }
}

/// One query client: `url` again and again until `done`, each latency (ms) or error counted.
async fn query(
    c: reqwest::Client,
    url: String,
    done: Arc<AtomicBool>,
    out: Arc<Mutex<(Vec<f64>, usize)>>,
) {
    while !done.load(Ordering::SeqCst) {
        let t = Instant::now();
        let ok = match c.get(&url).send().await {
            Ok(r) if r.status().is_success() => r.bytes().await.is_ok(),
            _ => false,
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let mut out = out.lock().unwrap();
        if ok {
            out.0.push(ms);
        } else {
            out.1 += 1;
        }
    }
}

/// Push checkpoint `id`, then read the merged teacher of K to its end.
async fn step(c: &reqwest::Client, book: &str, model: &Model, id: u64, rng: &mut StdRng) -> Step {
    let (fp, file) = (fingerprint(rng), model.checkpoint(id));
    let (upload_s, stored) = push(c, book, fp, file).await;
    let merge_s = merged(c, book).await;
    Step {
        upload_s,
        merge_s,
        stored,
    }
}

/// Uploads one entry; its wall time (to the 201's last byte) and the bytes it stored.
async fn push(c: &reqwest::Client, book: &str, fp: Vec<u8>, file: Vec<u8>) -> (f64, u64) {
    let t = Instant::now();
    let r = c
        .post(format!("{book}/entries"))
        .multipart(entry_form(fp, file))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201, "upload into {book}");
    let body: serde_json::Value = r.json().await.unwrap();
    (
        t.elapsed().as_secs_f64(),
        body["stored_bytes"].as_u64().unwrap(),
    )
}

/// `GET .../merged?k=K` streamed to nowhere; its wall time to the last byte.
async fn merged(c: &reqwest::Client, book: &str) -> f64 {
    let t = Instant::now();
    let mut r = c.get(format!("{book}/merged?k={K}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200, "merge of {book}");
    let mut bytes = 0;
    while let Some(chunk) = r.chunk().await.unwrap() {
        bytes += chunk.len();
    }
    assert!(bytes > 0, "an empty merge");
    t.elapsed().as_secs_f64()
}

/// The merge cache's (hits, misses) so far, from `/metrics`.
async fn cache_stats(c: &reqwest::Client, server: &Server) -> (u64, u64) {
    let url = format!("{}/metrics", server.base);
    let text = c.get(url).send().await.unwrap().text().await.unwrap();
    let series = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
            .unwrap_or(0)
    };
    (
        series("codemerge_merge_cache_hits_total "),
        series("codemerge_merge_cache_misses_total "),
    )
}

fn report_references(disk: &Disk, idle: &Step, mib: f64) {
    println!("  references, same run and disk (median of 3):");
    let rate = |label: &str, s: f64, mib: f64| {
        println!("    {label:<55} {:7.1} ms, {:6.0} MiB/s", s * 1e3, mib / s);
    };
    rate(
        "dd bs=4M conv=fsync, one checkpoint into the data dir:",
        disk.write_s,
        mib,
    );
    let cat = format!("cat of {K} checkpoints to /dev/null:");
    rate(&cat, disk.read_s, K as f64 * mib);
    println!(
        "    idle server: upload {:.1} ms ({:.2} of dd), merged?k={K} {:.1} ms ({:.2} of cat), \
         sum {:.1} ms",
        idle.upload_s * 1e3,
        disk.write_s / idle.upload_s,
        idle.merge_s * 1e3,
        disk.read_s / idle.merge_s,
        idle.total_s() * 1e3
    );
}

fn report_run(run: &Run, disk: &Disk, idle: &Step, mib: f64) {
    let all: Vec<Step> = run.steps.iter().flatten().copied().collect();
    let uploaded = all.len() as f64 * mib;
    let stored = all.iter().map(|s| s.stored).sum::<u64>() as f64 / (1 << 20) as f64;
    let ingest = uploaded / run.wall_s;
    println!(
        "  {} steps in {:.1} s; {uploaded:.0} MiB uploaded, {stored:.0} MiB of it new to the \
         store; ingest {ingest:.0} MiB/s = {:.2} of dd (target >= 0.5)",
        all.len(),
        run.wall_s,
        ingest * disk.write_s / mib
    );
    let ms = |f: fn(&Step) -> f64| Summary::of(all.iter().map(|s| f(s) * 1e3).collect()).unwrap();
    let (step, upload, merge) = (ms(Step::total_s), ms(|s| s.upload_s), ms(|s| s.merge_s));
    let line = |kind: &str, v: &Summary, ratio: String| {
        println!(
            "  {kind:6}: p50 {:8.1} ms, p99 {:8.1} ms, max {:8.1} ms; {ratio}",
            v.p50, v.p99, v.max
        );
    };
    let vs_idle = step.p50 / (idle.total_s() * 1e3);
    line(
        "step",
        &step,
        format!("p50 {vs_idle:.2}x idle upload + merge (target <= 1.3x)"),
    );
    line(
        "upload",
        &upload,
        format!("p50 {:.2} of dd", disk.write_s * 1e3 / upload.p50),
    );
    line(
        "merge",
        &merge,
        format!("p50 {:.2} of cat", disk.read_s * 1e3 / merge.p50),
    );
    // Every worker's checkpoint of a round goes to the one disk: no step can be shorter than
    // W of them written at dd's rate, whatever the server does.
    let floor_ms = run.steps.len() as f64 * disk.write_s * 1e3;
    println!(
        "  disk floor of a step ({} checkpoints at dd's rate): {floor_ms:.1} ms = {:.2}x idle \
         upload + merge; step p50 {:.2}x the floor",
        run.steps.len(),
        floor_ms / (idle.total_s() * 1e3),
        step.p50 / floor_ms
    );
    let per_worker: Vec<String> = (run.steps.iter().enumerate())
        .map(|(w, steps)| {
            let v = Summary::of(steps.iter().map(|s| s.total_s() * 1e3).collect()).unwrap();
            format!("{w}: {:.0}/{:.0}", v.p50, v.p99)
        })
        .collect();
    println!("  step p50/p99 ms per worker: {}", per_worker.join(", "));
    if let Some(q) = Summary::of(run.queries.clone()) {
        println!(
            "  query : {} GET leverage?k={K}, {:.1}/s, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, \
             {} errors",
            q.n,
            q.n as f64 / run.wall_s,
            q.p50,
            q.p99,
            q.max,
            run.query_errors
        );
    }
}
