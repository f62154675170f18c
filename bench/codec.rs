//! One core's throughput of the chunk codec (`store::codec`) and of its parts, on a 4 MiB F32
//! chunk moved by 1e-5 of itself from its reference: zstd alone, decoding into reused buffers
//! (as the server does) and into fresh ones, a chain of frames as the newest entry of a run
//! reads it, and encoding. `cargo run --release --example bench_codec` (thread CPU time, GiB/s
//! of decoded bytes; the best and the median of 7 trials: the machine is shared; `ONLY=zstd`
//! runs only the parts whose name contains `zstd`).
use codemerge::store::{codec, ChunkId};

/// This thread's CPU time in seconds (time spent descheduled does not count).
fn cpu() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid clock id and a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Best and median GiB/s of `bytes` per call of `f`, over 7 trials of `reps` calls.
fn rate(bytes: usize, reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    let mut rates: Vec<f64> = (0..7)
        .map(|_| {
            let t = cpu();
            for _ in 0..reps {
                f();
            }
            (bytes * reps) as f64 / (cpu() - t) / (1u64 << 30) as f64
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    (rates[6], rates[3])
}

/// Whether to run the part called `name`: all of them, or those whose name contains `ONLY`
/// (for a profile of one part).
fn wanted(name: &str) -> bool {
    std::env::var("ONLY").map_or(true, |only| name.contains(&only))
}

fn show(name: &str, reps: usize, bytes: usize, f: impl FnMut()) {
    if wanted(name) {
        let (best, median) = rate(bytes, reps, f);
        println!("{name:<34} {best:6.2} GiB/s (median {median:5.2})");
    }
}

fn main() {
    let n = 1 << 20;
    let reps = 10;
    let mut rng = codemerge::math::rng::Rng::new(1);
    // A base and four steps of a random walk, each weight moved by 1e-5 of itself per step.
    let mut chain: Vec<Vec<f32>> = vec![(0..n).map(|_| rng.normal() as f32 * 0.05).collect()];
    for _ in 0..4 {
        let last = chain.last().unwrap();
        let next = last
            .iter()
            .map(|x| x * (1.0 + 1e-5 * rng.normal() as f32))
            .collect();
        chain.push(next);
    }
    let bytes: Vec<Vec<u8>> = chain
        .iter()
        .map(|v| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let len = bytes[0].len();
    // Frames as the store writes them: the base alone, each step against the one before.
    let ids: Vec<ChunkId> = bytes.iter().map(|b| ChunkId::of(b)).collect();
    let mut frames = vec![codec::encode(&bytes[0], 4, None)];
    for i in 1..bytes.len() {
        let deps: Vec<ChunkId> = ids[..i - 1].iter().rev().copied().collect();
        let r = codec::Reference {
            id: ids[i - 1],
            bytes: &bytes[i - 1],
            deps: &deps,
        };
        frames.push(codec::encode(&bytes[i], 4, Some(&r)));
    }
    let payload = |f: &[u8]| {
        let info = codec::parse(f).unwrap();
        f[info.payload_at..].to_vec()
    };
    let (delta, planes) = (&frames[1], &frames[0]);
    println!(
        "frames: planes {:.3}, delta {:.3} of the bytes",
        planes.len() as f64 / len as f64,
        delta.len() as f64 / len as f64
    );

    let mut dctx = zstd::bulk::Decompressor::new().unwrap();
    let mut buf = Vec::with_capacity(len + 1);
    for (name, f) in [("zstd alone, delta", delta), ("zstd alone, planes", planes)] {
        let p = payload(f);
        show(name, reps, len, || {
            buf.clear();
            dctx.decompress_to_buffer(&p, &mut buf).unwrap();
            std::hint::black_box(&buf);
        });
    }

    let mut scratch = codec::Scratch::default();
    let mut out = Vec::new();
    let reference = Some(bytes[0].as_slice());
    for (name, f, r) in [
        ("decode_into reused, delta", delta, reference),
        ("decode_into reused, planes", planes, None),
    ] {
        show(name, reps, len, || {
            codec::decode_into(f, r, &mut scratch, &mut out).unwrap();
            std::hint::black_box(&out);
        });
    }
    codec::decode_into(delta, reference, &mut scratch, &mut out).unwrap();
    assert!(out == bytes[1]);
    for (name, f, r) in [
        ("decode fresh, delta", delta, reference),
        ("decode fresh, planes", planes, None),
    ] {
        show(name, reps, len, || {
            std::hint::black_box(codec::decode(f, r).unwrap());
        });
    }

    // The newest of five: the base's planes, then four deltas, each against the one before.
    let mut outs: Vec<Vec<u8>> = vec![Vec::new(); frames.len()];
    show(
        "chain of 5 frames, per frame",
        reps,
        len * frames.len(),
        || {
            codec::decode_into(&frames[0], None, &mut scratch, &mut outs[0]).unwrap();
            for i in 1..frames.len() {
                let (before, after) = outs.split_at_mut(i);
                let r = Some(before[i - 1].as_slice());
                codec::decode_into(&frames[i], r, &mut scratch, &mut after[0]).unwrap();
            }
        },
    );
    for (i, f) in frames.iter().enumerate() {
        let r = (i > 0).then(|| bytes[i - 1].as_slice());
        assert!(codec::decode(f, r).unwrap() == bytes[i]);
    }

    let r = codec::Reference {
        id: ids[0],
        bytes: &bytes[0],
        deps: &[],
    };
    for (name, against) in [("encode, delta", Some(&r)), ("encode, planes", None)] {
        show(name, reps, len, || {
            std::hint::black_box(codec::encode(&bytes[1], 4, against));
        });
    }
}
