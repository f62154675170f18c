//! The serving phases: fill one codebook with N entries (tiny checkpoints), then for S seconds
//! per phase C clients each send a share of uploads and otherwise one kind of query:
//! `GET .../leverage?k=5` (every score: the inspection path), then `POST .../select {"k": 5}`
//! (the top-K path).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::model::{entry_form, fingerprint, tiny_checkpoint, DIM};
use crate::stats::Summary;

pub struct ServingArgs {
    pub entries: u64,
    pub clients: usize,
    pub seconds: f64,
    pub upload_share: f64,
}

#[derive(Default)]
struct Stats {
    /// (kind, milliseconds)
    samples: Vec<(&'static str, f64)>,
    errors: Vec<String>,
}

pub async fn run(c: &reqwest::Client, base: &str, a: &ServingArgs) {
    if held(c, base).await == Some(a.entries) {
        // A kept data directory from an earlier run: its first all-scores read is timed apart.
        let t = Instant::now();
        let r = c.get(format!("{base}/leverage?k=5")).send().await.unwrap();
        assert!(r.status().is_success(), "leverage: {}", r.status());
        let first_s = t.elapsed().as_secs_f64();
        println!("reused the {} entries already held; first GET leverage?k=5 after the start {first_s:.2} s", a.entries);
    } else {
        let r = c
            .put(base)
            .json(&serde_json::json!({"fingerprint_dim": DIM, "capacity": a.entries}))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "create: {}", r.status());
        fill(c, base, a.entries).await;
    }
    for (phase, query) in [
        ("leverage", "GET leverage?k=5"),
        ("select", "POST select k=5"),
    ] {
        let stats = Arc::new(Mutex::new(Stats::default()));
        let deadline = Instant::now() + Duration::from_secs_f64(a.seconds);
        let started = Instant::now();
        let tasks: Vec<_> = (0..a.clients)
            .map(|k| {
                let client = Client {
                    c: c.clone(),
                    base: base.to_string(),
                    stats: stats.clone(),
                };
                tokio::spawn(client.run(phase, k, a.entries, a.upload_share, deadline))
            })
            .collect();
        for t in tasks {
            t.await.unwrap();
        }
        let wall = started.elapsed().as_secs_f64();
        println!(
            "phase {phase}: {} clients, {wall:.1} s, queries = {query}, upload share {}",
            a.clients, a.upload_share
        );
        report(&stats.lock().unwrap(), wall);
    }
}

/// How many entries the codebook holds, if it exists.
async fn held(c: &reqwest::Client, base: &str) -> Option<u64> {
    let r = c.get(base).send().await.unwrap();
    if !r.status().is_success() {
        return None;
    }
    let v: serde_json::Value = r.json().await.unwrap();
    v["stats"]["entries"].as_u64()
}

/// N uploads, 16 at a time.
async fn fill(c: &reqwest::Client, base: &str, entries: u64) {
    let t0 = Instant::now();
    let next = Arc::new(AtomicU64::new(0));
    let fill: Vec<_> = (0..16)
        .map(|w| {
            let (c, base, next) = (c.clone(), base.to_string(), next.clone());
            tokio::spawn(async move {
                let mut rng = StdRng::seed_from_u64(w);
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= entries {
                        break;
                    }
                    let form = entry_form(fingerprint(&mut rng), tiny_checkpoint(i));
                    let r = c
                        .post(format!("{base}/entries"))
                        .multipart(form)
                        .send()
                        .await
                        .unwrap();
                    assert_eq!(r.status().as_u16(), 201);
                }
            })
        })
        .collect();
    for t in fill {
        t.await.unwrap();
    }
    let fill_s = t0.elapsed().as_secs_f64();
    println!(
        "filled {entries} entries (d' = {DIM}) in {fill_s:.1} s ({:.0} uploads/s)",
        entries as f64 / fill_s
    );
}

/// One client of a phase.
struct Client {
    c: reqwest::Client,
    base: String,
    stats: Arc<Mutex<Stats>>,
}

impl Client {
    async fn run(self, phase: &str, k: usize, entries: u64, upload_share: f64, deadline: Instant) {
        let mut rng = StdRng::seed_from_u64(1000 + k as u64);
        let mut i = entries + 1_000_000 * (k as u64 + 1);
        while Instant::now() < deadline {
            let upload = rng.gen_bool(upload_share);
            let t = Instant::now();
            let (kind, r) = if upload {
                i += 1;
                let form = entry_form(fingerprint(&mut rng), tiny_checkpoint(i));
                let url = format!("{}/entries", self.base);
                ("upload", self.c.post(url).multipart(form).send().await)
            } else if phase == "leverage" {
                let url = format!("{}/leverage?k=5", self.base);
                ("query", self.c.get(url).send().await)
            } else {
                let url = format!("{}/select", self.base);
                let body = serde_json::json!({"k": 5});
                ("query", self.c.post(url).json(&body).send().await)
            };
            let ok = match r {
                Ok(r) if r.status().is_success() => r.bytes().await.map_err(|e| e.to_string()),
                Ok(r) => Err(format!("{kind}: {}", r.status())),
                Err(e) => Err(format!("{kind}: {e}")),
            };
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let mut s = self.stats.lock().unwrap();
            match ok {
                Ok(_) => s.samples.push((kind, ms)),
                Err(e) => s.errors.push(e),
            }
        }
    }
}

fn report(s: &Stats, wall: f64) {
    for kind in ["query", "upload"] {
        let ms = s.samples.iter().filter(|x| x.0 == kind).map(|x| x.1);
        let Some(v) = Summary::of(ms.collect()) else {
            continue;
        };
        println!(
            "  {kind:6}: {:6} done, {:7.1}/s, p50 {:7.2} ms, p99 {:7.2} ms, max {:7.2} ms",
            v.n,
            v.n as f64 / wall,
            v.p50,
            v.p99,
            v.max
        );
    }
    if !s.errors.is_empty() {
        println!("  errors: {} (first: {})", s.errors.len(), s.errors[0]);
    }
}
