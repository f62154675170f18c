//! One core's throughput of the pieces of an upload and a merge (BLAKE3 over a chunk, f32
//! decode, the merge kernels) and the time of an SRHT projection at the paper's size.
//! `cargo run --release --example bench_kernels` (thread CPU time; `HOT=1` merges the same
//! L2-resident pieces over and over: the arithmetic alone)
use codemerge::math::dtype::FloatDtype;
use codemerge::math::merge::{
    combine_rows, keep_threshold, merge_chunk, ChunkState, DareChunk, DareMask, DareNorms,
    Geometric, Gram, Lines, Method, RowChunk, RowGram, Sparsify, TaskVector,
};

/// This thread's CPU time: on a shared machine it varies less than the wall clock (time spent
/// descheduled does not count).
struct Instant(f64);

impl Instant {
    fn now() -> Instant {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: a valid clock id and a valid out-pointer.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        Instant(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
    }
    fn elapsed(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(Instant::now().0 - self.0)
    }
}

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
    let piece_bytes = 128 << 10;
    // As the server works: 128 KiB pieces of each input, which stay in the L2 cache; with
    // HOT=1 the same piece over and over (L2-resident inputs, pure compute).
    let hot = std::env::var_os("HOT").is_some();
    let pieces = || {
        (0..n * 4)
            .step_by(piece_bytes)
            .map(move |off| if hot { 0 } else { off })
            .map(move |off| off..off + piece_bytes)
    };
    let gib = |secs: f64, bytes: usize| bytes as f64 * reps as f64 / secs / (1u64 << 30) as f64;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(blake3::hash(&inputs[0]));
    }
    println!(
        "blake3            {:6.2} GiB/s",
        gib(t.elapsed().as_secs_f64(), n * 4)
    );
    codec(&inputs[0], reps);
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
    let dare = Sparsify::Dare {
        density: 0.3,
        rescale: true,
        seed: 1,
    };
    let task = |sparsify| {
        Method::TaskVector(TaskVector {
            sparsify,
            consensus: false,
            scale: 1.0,
            normalize: false,
        })
    };
    let (masks, factors) = (DareMask::per_input(1, k, "bench"), vec![1.25; k]);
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
        ("task_arithmetic", task(Sparsify::None)),
        ("dare_linear 0.3", task(dare)),
    ] {
        let t = Instant::now();
        for _ in 0..reps {
            for r in pieces() {
                let ins: Vec<&[u8]> = refs.iter().map(|x| &x[r.clone()]).collect();
                let state = ChunkState {
                    trims: None,
                    dare: Some(DareChunk {
                        masks: &masks,
                        factors: &factors,
                        first: (r.start / 4) as u64,
                    }),
                    ..Default::default()
                };
                merge_chunk(
                    FloatDtype::F32,
                    &m,
                    &ins,
                    &w,
                    Some(&inputs[0][r.clone()]),
                    state,
                    &mut out[r],
                )
                .unwrap();
            }
        }
        println!(
            "{name:<17} {:6.2} GiB/s of input",
            gib(t.elapsed().as_secs_f64(), n * 4 * k)
        );
    }
    // DARE's norms pass: every input's |δ| summed, and the kept ones (density 0.3).
    let t = Instant::now();
    let mut norms = DareNorms::new(FloatDtype::F32);
    for _ in 0..reps {
        for r in pieces() {
            for (x, mask) in refs.iter().zip(&masks) {
                let (first, b) = ((r.start / 4) as u64, &inputs[0][r.clone()]);
                let threshold = keep_threshold(0.3);
                norms
                    .feed(FloatDtype::F32, mask, threshold, first, &x[r.clone()], b)
                    .unwrap();
            }
        }
    }
    std::hint::black_box(norms.factor());
    println!(
        "DARE norms pass   {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4 * k)
    );
    // model_stock's two passes over 3 inputs and their base: the exact Gram sums of the
    // deltas (6 pairs), then the output's combination.
    let stock = Geometric::ModelStock;
    let t = Instant::now();
    let mut gram = Gram::new(stock.space(), 3);
    for _ in 0..reps {
        for r in pieces() {
            let ins: Vec<&[u8]> = refs[1..4].iter().map(|x| &x[r.clone()]).collect();
            gram.feed(FloatDtype::F32, &ins, Some(&inputs[0][r]))
                .unwrap();
        }
    }
    println!(
        "model_stock Gram  {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4 * 3)
    );
    let c = stock.coefficients(&gram.matrix(), &[1.0 / 3.0; 3]).unwrap();
    let m = Method::Geometric(stock);
    let t = Instant::now();
    for _ in 0..reps {
        for r in pieces() {
            let ins: Vec<&[u8]> = refs[1..4].iter().map(|x| &x[r.clone()]).collect();
            let b = &inputs[0][r.clone()];
            let state = ChunkState {
                geometric: Some(&c),
                ..Default::default()
            };
            merge_chunk(
                FloatDtype::F32,
                &m,
                &ins,
                &w[..3],
                Some(b),
                state,
                &mut out[r],
            )
            .unwrap();
        }
    }
    println!(
        "model_stock out   {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4 * 3)
    );
    // Filter-wise model_stock's two passes, rows of 4,096 (a 4096 x 1024 projection's
    // rows): each row's Gram sums in f64, then each element's row combination.
    let rows = Geometric::ModelStockRows;
    let lines = Lines::Rows(4096);
    let mut total = vec![0.0; (n / 4096) * 6];
    let t = Instant::now();
    for _ in 0..reps {
        for r in pieces() {
            let ins: Vec<&[u8]> = refs[1..4].iter().map(|x| &x[r.clone()]).collect();
            let mut rg = RowGram::new(rows.space(), 3, lines, (r.start / 4) as u64);
            rg.feed(FloatDtype::F32, &ins, Some(&inputs[0][r])).unwrap();
            rg.add_to(&mut total);
        }
    }
    println!(
        "filter_wise rows  {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4 * 3)
    );
    let c = rows.row_coefficients(&total, &[1.0 / 3.0; 3]).unwrap();
    let t = Instant::now();
    for _ in 0..reps {
        for r in pieces() {
            let ins: Vec<&[u8]> = refs[1..4].iter().map(|x| &x[r.clone()]).collect();
            let chunk = RowChunk {
                coefficients: &c,
                lines,
                first: (r.start / 4) as u64,
            };
            combine_rows(
                FloatDtype::F32,
                chunk,
                &ins,
                Some(&inputs[0][r.clone()]),
                &mut out[r],
            )
            .unwrap();
        }
    }
    println!(
        "filter_wise out   {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4 * 3)
    );
    // One histogram pass of the ties trim (the first: every element counted), as the server
    // runs it on pieces of a chunk and the base's.
    let finder = codemerge::math::merge::TrimFinder::new(32, (n * reps) as u64, 0.5).unwrap();
    let pass = finder.pass().unwrap();
    let mut hist = vec![0u64; codemerge::math::merge::TRIM_BUCKETS];
    let t = Instant::now();
    for _ in 0..reps {
        for r in pieces() {
            pass.histogram(
                FloatDtype::F32,
                &inputs[1][r.clone()],
                &inputs[0][r],
                &mut hist,
            )
            .unwrap();
        }
    }
    println!(
        "trim histogram    {:6.2} GiB/s of input",
        gib(t.elapsed().as_secs_f64(), n * 4)
    );
    // The one-pass trim (TrimBand::collect) with a band placed from a sample of 1 in 128.
    let mut keys = Vec::new();
    codemerge::math::merge::trim_keys(FloatDtype::F32, &inputs[1], &inputs[0], &mut keys).unwrap();
    let mut sample: Vec<i64> = keys.iter().step_by(128).copied().collect();
    let band =
        match codemerge::math::merge::TrimBand::plan(n as u64, 0.5, Some(&mut sample)).unwrap() {
            codemerge::math::merge::TrimPlan::Band(b) => b,
            codemerge::math::merge::TrimPlan::Cut(_) => unreachable!("density 0.5 needs a band"),
        };
    let mut kept = Vec::new();
    let t = Instant::now();
    for _ in 0..reps {
        for r in pieces() {
            kept.clear();
            band.collect(
                FloatDtype::F32,
                &inputs[1][r.clone()],
                &inputs[0][r],
                &mut kept,
            )
            .unwrap();
        }
    }
    println!(
        "trim band pass    {:6.2} GiB/s of input ({:.1}% of the keys inside the band)",
        gib(t.elapsed().as_secs_f64(), n * 4),
        100.0 * kept.len() as f64 / (piece_bytes / 4) as f64
    );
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
    leverage_passes(&mut rng);
}

/// An upload into a full 100,000-entry codebook at d' = 1024 (400 MB of rows): its insert and
/// its eviction as two passes of two dots each (`dot_rows2_par`), against one pass of four
/// (`dot_rows4_par`, the folded step). Wall clock, on every core: the passes are threaded.
/// `LEVERAGE_ROWS=N` changes the row count.
fn leverage_passes(rng: &mut codemerge::math::rng::Rng) {
    use codemerge::math::incremental::{dot_rows2_par, dot_rows4_par, rows_of};
    let n: usize = std::env::var("LEVERAGE_ROWS").map_or(100_000, |v| v.parse().unwrap());
    let d = 1024;
    let z: Vec<f32> = (0..n * d).map(|_| rng.normal() as f32).collect();
    let rows = rows_of(&z, d);
    drop(z);
    let vs: Vec<Vec<f64>> = (0..4)
        .map(|_| (0..d).map(|_| rng.normal()).collect())
        .collect();
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    let reps = 10;
    let (mut two, mut four) = (f64::MAX, f64::MAX);
    let mut out4 = vec![[0.0; 4]; n];
    for _ in 0..reps {
        let t = std::time::Instant::now();
        dot_rows2_par(&rows, &vs[0], &vs[1], &mut a, &mut b);
        dot_rows2_par(&rows, &vs[2], &vs[3], &mut a, &mut b);
        two = two.min(t.elapsed().as_secs_f64());
        let t = std::time::Instant::now();
        let refs4: [&[f64]; 4] = std::array::from_fn(|k| vs[k].as_slice());
        dot_rows4_par(&rows, &refs4, &mut out4);
        four = four.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box((&a, &b, &out4));
    println!(
        "leverage passes   {n} x {d}: two passes of 2 dots {:.1} ms, one of 4 dots {:.1} ms (best of {reps})",
        two * 1e3,
        four * 1e3
    );
}

/// The chunk codec (`store::codec`) on a 4 MiB F32 chunk moved by 1e-5 of itself from its
/// reference: encode and decode, as a delta and as byte planes alone, in GiB/s of chunk bytes.
fn codec(reference: &[u8], reps: usize) {
    use codemerge::store::{codec, ChunkId};
    let mut rng = codemerge::math::rng::Rng::new(2);
    let moved: Vec<u8> = reference
        .chunks_exact(4)
        .flat_map(|b| {
            let x = f32::from_le_bytes(b.try_into().unwrap());
            (x * (1.0 + 1e-5 * rng.normal() as f32)).to_le_bytes()
        })
        .collect();
    let deps: Vec<ChunkId> = Vec::new();
    let r = codec::Reference {
        id: ChunkId::of(reference),
        bytes: reference,
        deps: &deps,
    };
    let gib = |secs: f64| moved.len() as f64 * reps as f64 / secs / (1u64 << 30) as f64;
    for (name, against) in [("delta", Some(&r)), ("planes", None)] {
        let t = Instant::now();
        let mut frame = Vec::new();
        for _ in 0..reps {
            frame = std::hint::black_box(codec::encode(&moved, 4, against));
        }
        let enc = gib(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for _ in 0..reps {
            let back = codec::decode(&frame, against.map(|r| r.bytes)).unwrap();
            assert!(back == moved);
        }
        println!(
            "codec {name:<11} encode {enc:6.2} GiB/s, decode {:6.2} GiB/s ({:.3} of the bytes)",
            gib(t.elapsed().as_secs_f64()),
            frame.len() as f64 / moved.len() as f64
        );
    }
}
