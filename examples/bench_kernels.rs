//! One core's throughput of the pieces of an upload and a merge (BLAKE3 over a chunk, f32
//! decode, the merge kernels) and the time of an SRHT projection at the paper's size.
//! `cargo run --release --example bench_kernels`
use codemerge::math::dtype::FloatDtype;
use codemerge::math::merge::{merge_chunk, Method};
use std::time::Instant;

fn main() {
    let n = 1 << 20; // 4 MiB of f32
    let k = 5;
    let mut rng = codemerge::math::rng::Rng::new(1);
    let inputs: Vec<Vec<u8>> = (0..k)
        .map(|_| {
            (0..n)
                .flat_map(|_| (rng.normal() as f32).to_le_bytes())
                .collect()
        })
        .collect();
    let refs: Vec<&[u8]> = inputs.iter().map(|v| v.as_slice()).collect();
    let w = vec![0.2; k];
    let mut out = vec![0u8; n * 4];
    let reps = 20;
    let gib = |secs: f64, bytes: usize| bytes as f64 * reps as f64 / secs / (1u64 << 30) as f64;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(blake3::hash(&inputs[0]));
    }
    println!(
        "blake3            {:6.2} GiB/s",
        gib(t.elapsed().as_secs_f64(), n * 4)
    );
    let t = Instant::now();
    for _ in 0..reps {
        let mut v = vec![0f64; n];
        codemerge::math::dtype::load(FloatDtype::F32, &inputs[0], &mut v).unwrap();
        std::hint::black_box(&v);
    }
    println!(
        "decode f32        {:6.2} GiB/s",
        gib(t.elapsed().as_secs_f64(), n * 4)
    );
    for (name, m) in [
        (
            "sign_consistent",
            Method::SignConsistent { renormalize: false },
        ),
        ("linear", Method::Linear),
        (
            "ties density 1",
            Method::Ties {
                density: 1.0,
                scale: 1.0,
                renormalize: true,
            },
        ),
    ] {
        let t = Instant::now();
        for _ in 0..reps {
            merge_chunk(
                FloatDtype::F32,
                &m,
                &refs,
                &w,
                Some(&inputs[0]),
                None,
                &mut out,
            )
            .unwrap();
        }
        println!(
            "{name:<17} {:6.2} GiB/s of input",
            gib(t.elapsed().as_secs_f64(), n * 4 * k)
        );
    }
    let p = codemerge::math::projection::Projection::new(
        codemerge::math::projection::ProjectionKind::Srht,
        3,
        230_400,
        1024,
        0,
    )
    .unwrap();
    let f: Vec<f32> = (0..230_400).map(|_| rng.normal() as f32).collect();
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(p.project(&f).unwrap());
    }
    println!(
        "srht 230400->1024 {:6.2} ms per projection",
        t.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
}
