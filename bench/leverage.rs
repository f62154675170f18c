//! Times one adaptation step (insert + top-K query) of the incremental leverage engine, and the
//! floor it is measured against: one pass over Z (the f32 Z times f64 u product every insert
//! needs). Driven by `bench/leverage.py`, which also times the numpy recompute on the
//! same fingerprints; run it rather than this binary.
//!
//! Usage: bench_leverage FILE D N STEPS NORMALIZATION(rows|top_k) K
//! FILE holds at least N + STEPS rows of D little-endian f32. The engine is built on the first N
//! rows; each step inserts the next row and asks for the top K. Prints one JSON object.

use std::time::Instant;

use codemerge::math::incremental::{dot_rows, rows_of, End, Incremental, Row, Tuning};
use codemerge::math::leverage::{LeverageParams, Normalization};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 7 {
        eprintln!("usage: bench_leverage FILE D N STEPS rows|top_k K");
        std::process::exit(2);
    }
    let bytes = std::fs::read(&args[1]).expect("read the fingerprint file");
    let d: usize = args[2].parse().expect("D");
    let n: usize = args[3].parse().expect("N");
    let steps: usize = args[4].parse().expect("STEPS");
    let normalization = match args[5].as_str() {
        "rows" => Normalization::Rows,
        "top_k" => Normalization::TopK,
        other => panic!("normalization {other}"),
    };
    let k: usize = args[6].parse().expect("K");
    let all: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert!(all.len() >= (n + steps) * d, "file too short");
    let params = LeverageParams {
        lambda: 1e-3,
        normalization,
        center: false,
        top_k: k,
    };
    let mut z: Vec<Row> = Vec::with_capacity(n + steps);
    z.extend(rows_of(&all[..n * d], d));

    let t = Instant::now();
    let mut engine = Incremental::new(&z, n, d, &params, Tuning::default()).expect("build");
    let build_s = t.elapsed().as_secs_f64();

    // The floor: one pass over Z computing Z u (the same kernel an insert uses).
    let u: Vec<f64> = (0..d).map(|j| 1.0 / (1.0 + j as f64)).collect();
    let mut out = vec![0.0; n];
    let mut floor = Vec::new();
    for _ in 0..7 {
        let t = Instant::now();
        dot_rows(&z, &u, &mut out);
        floor.push(t.elapsed().as_secs_f64());
    }
    let checksum: f64 = out.iter().sum();

    let mut step = Vec::with_capacity(steps);
    let mut candidates = Vec::with_capacity(steps);
    let before = engine.stats();
    let mut top_seen = 0.0;
    for s in 0..steps {
        z.push(Row::from(&all[(n + s) * d..(n + s + 1) * d]));
        let m = n + s + 1;
        let t = Instant::now();
        engine.insert(&z, m).expect("insert");
        let top = engine.rank(&z, m, k, End::Top, &|_| false).expect("top");
        step.push(t.elapsed().as_secs_f64());
        candidates.push(top.candidates);
        top_seen += top.rows[0].1;
    }
    let after = engine.stats();
    let mean_step = step.iter().sum::<f64>() / steps as f64;

    // What the amortised costs of the schedule are: a rebuild (rows: every ~0.05 n inserts) and
    // a refresh of P (every d updates).
    let m = n + steps;
    let t = Instant::now();
    engine.rebuild(&z, m).expect("rebuild");
    let rebuild_s = t.elapsed().as_secs_f64();
    let refresh_every = d.max(16) as f64;
    let rebuild_every = match normalization {
        Normalization::Rows => (0.05 * m as f64).max(1.0),
        Normalization::TopK => f64::INFINITY,
    };
    let t = Instant::now();
    let mut a = engine.gram().sum_zzt().clone();
    for i in 0..d {
        a[(i, i)] += 1.0;
    }
    let inv = nalgebra::Cholesky::new(a).expect("chol").inverse();
    let refresh_s = t.elapsed().as_secs_f64();

    let median_step = median(&mut step);
    let amortised = median_step + refresh_s / refresh_every + rebuild_s / rebuild_every;
    let mut cands: Vec<f64> = candidates.iter().map(|&c| c as f64).collect();
    println!(
        "{{\"n\":{n},\"d\":{d},\"normalization\":\"{}\",\"steps\":{steps},\"build_s\":{build_s},\
         \"floor_s\":{},\"median_step_s\":{median_step},\"mean_step_s\":{mean_step},\
         \"rebuild_s\":{rebuild_s},\"refresh_s\":{refresh_s},\"amortised_step_s\":{amortised},\
         \"rebuilds_during_steps\":{},\"refreshes_during_steps\":{},\"median_candidates\":{},\
         \"checksum\":{}}}",
        args[5],
        median(&mut floor),
        after.rebuilds - before.rebuilds,
        after.refreshes - before.refreshes,
        median(&mut cands),
        checksum + top_seen + inv[(0, 0)],
    );
}
