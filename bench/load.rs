//! Serving load (issue 5 item 7): starts a server binary on a temporary data directory, fills
//! a codebook with N entries (d' = 1024 fingerprints, tiny checkpoints), then runs C concurrent
//! clients for S seconds per phase. Each client sends a share of uploads and otherwise one kind
//! of query per phase: `GET .../leverage?k=5` (every score: the inspection path) and
//! `POST .../select {"k": 5}` (the top-K path of the serving target in docs/PERFORMANCE.md:
//! p99 <= 50 ms for 64 clients on a 1,000-entry codebook). Prints throughput and latency
//! percentiles per phase and request kind. Run it through `scripts/load_test.sh`, which builds
//! a release server first.
//!
//! Usage: load SERVER_BIN [--entries N] [--clients C] [--seconds S] [--upload-share F]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use reqwest::multipart::{Form, Part};

const DIM: usize = 1024;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn checkpoint(i: u64) -> Vec<u8> {
    // A safetensors file with one F32 tensor `w` of 16 values, written by hand.
    let data: Vec<u8> = (0..16)
        .flat_map(|j| ((i * 16 + j) as f32).to_le_bytes())
        .collect();
    let mut header = format!(
        r#"{{"w":{{"dtype":"F32","shape":[16],"data_offsets":[0,{}]}}}}"#,
        data.len()
    )
    .into_bytes();
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header);
    out.extend(data);
    out
}

fn form(rng: &mut StdRng, i: u64) -> Form {
    let scale = 1.0 / (DIM as f32).sqrt();
    let fp: Vec<u8> = (0..DIM)
        .flat_map(|_| {
            // N(0, 1/d') by Box-Muller.
            let (u, v): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
            ((-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos() * scale).to_le_bytes()
        })
        .collect();
    Form::new()
        .part(
            "fingerprint",
            Part::bytes(fp)
                .mime_str("application/octet-stream")
                .unwrap(),
        )
        .part(
            "checkpoint",
            Part::bytes(checkpoint(i))
                .file_name("c.safetensors")
                .mime_str("application/octet-stream")
                .unwrap(),
        )
}

#[derive(Default)]
struct Stats {
    /// (kind, milliseconds)
    samples: Vec<(&'static str, f64)>,
    errors: Vec<String>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let bin = args
        .get(1)
        .cloned()
        .expect("usage: load SERVER_BIN [options]");
    let entries: u64 = arg(&args, "--entries", 1000);
    let clients: usize = arg(&args, "--clients", 64);
    let seconds: f64 = arg(&args, "--seconds", 20.0);
    let upload_share: f64 = arg(&args, "--upload-share", 0.05);

    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(&bin)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .args(["--max-concurrent-uploads", "128"])
        .env("CODEMERGE_LOG", "warn,codemerge=info")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("the server starts");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut tx = Some(tx);
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let (Some(t), Some(rest)) = (&tx, line.split("listen=").nth(1)) {
                let _ = t.send(rest.split_whitespace().next().unwrap_or("").to_string());
                tx = None;
            } else if tx.is_none() {
                eprintln!("server: {line}");
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the server reports its address");
    let base = format!("http://{addr}/v1/codebooks/load");
    let c = reqwest::Client::builder().no_proxy().build().unwrap();
    let r = c
        .put(&base)
        .json(&serde_json::json!({"fingerprint_dim": DIM, "capacity": entries}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "create: {}", r.status());

    // Fill: 16 uploads at a time.
    let t0 = Instant::now();
    let next = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let fill: Vec<_> = (0..16)
        .map(|w| {
            let (c, base, next) = (c.clone(), base.clone(), next.clone());
            tokio::spawn(async move {
                let mut rng = StdRng::seed_from_u64(w);
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if i >= entries {
                        break;
                    }
                    let r = c
                        .post(format!("{base}/entries"))
                        .multipart(form(&mut rng, i))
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

    for (phase, query) in [
        ("leverage", "GET leverage?k=5"),
        ("select", "POST select k=5"),
    ] {
        let stats = Arc::new(Mutex::new(Stats::default()));
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        let tasks: Vec<_> = (0..clients)
            .map(|k| {
                let (c, base, stats) = (c.clone(), base.clone(), stats.clone());
                tokio::spawn(async move {
                    let mut rng = StdRng::seed_from_u64(1000 + k as u64);
                    let mut i = entries + 1_000_000 * (k as u64 + 1);
                    while Instant::now() < deadline {
                        let upload = rng.gen_bool(upload_share);
                        let t = Instant::now();
                        let (kind, r) = if upload {
                            i += 1;
                            (
                                "upload",
                                c.post(format!("{base}/entries"))
                                    .multipart(form(&mut rng, i))
                                    .send()
                                    .await,
                            )
                        } else if phase == "leverage" {
                            ("query", c.get(format!("{base}/leverage?k=5")).send().await)
                        } else {
                            (
                                "query",
                                c.post(format!("{base}/select"))
                                    .json(&serde_json::json!({"k": 5}))
                                    .send()
                                    .await,
                            )
                        };
                        let ok = match r {
                            Ok(r) if r.status().is_success() => {
                                r.bytes().await.map_err(|e| e.to_string())
                            }
                            Ok(r) => Err(format!("{kind}: {}", r.status())),
                            Err(e) => Err(format!("{kind}: {e}")),
                        };
                        let ms = t.elapsed().as_secs_f64() * 1e3;
                        let mut s = stats.lock().unwrap();
                        match ok {
                            Ok(_) => s.samples.push((kind, ms)),
                            Err(e) => s.errors.push(e),
                        }
                    }
                })
            })
            .collect();
        let started = Instant::now();
        for t in tasks {
            t.await.unwrap();
        }
        let wall = started.elapsed().as_secs_f64();
        let s = stats.lock().unwrap();
        println!("phase {phase}: {clients} clients, {wall:.1} s, queries = {query}, upload share {upload_share}");
        for kind in ["query", "upload"] {
            let mut v: Vec<f64> = s
                .samples
                .iter()
                .filter(|x| x.0 == kind)
                .map(|x| x.1)
                .collect();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            println!(
                "  {kind:6}: {:6} done, {:7.1}/s, p50 {:7.2} ms, p99 {:7.2} ms, max {:7.2} ms",
                v.len(),
                v.len() as f64 / wall,
                percentile(&v, 0.5),
                percentile(&v, 0.99),
                v[v.len() - 1]
            );
        }
        if !s.errors.is_empty() {
            println!("  errors: {} (first: {})", s.errors.len(), s.errors[0]);
        }
    }
    let _ = child.kill();
    let _ = child.wait();
}
