//! The one pass over Z that every update makes: dot products of each f32 fingerprint row with
//! one or two f64 vectors, accumulated in f64.
//!
//! An insert into a full codebook also takes, in its pass, the dots a likely removal will need
//! ([`dot_rows4`]: four vectors), so that an insert and its eviction read Z once.
//!
//! The baseline copies keep sixteen independent accumulators per row, which lets the compiler
//! vectorise them; the order of the sums is fixed. With AVX2 and FMA the passes of two and four
//! dots are written with intrinsics ([`dot_rows_k_avx2`]: one widened register of the row's
//! values multiplied into one accumulator register per vector): the compiled generic bodies
//! spilled their accumulators and ran at a third of the memory's rate (at 100,000 x 1024, two
//! passes of two dots took 106 to 162 ms before and 40 to 74 ms after, `bench_kernels`). The
//! FMA copies fuse each multiply and add (one rounding instead of two), so their results can
//! differ from the baseline's in the last bits; both are far inside the engine's 1e-9 checks,
//! and a test holds each to a plain f64 sum.
//!
//! Past a few MB of rows ([`PARALLEL_VALUES`]) the pass runs on every core, each on a band of
//! rows ([`dot_rows_par`], [`dot_rows2_par`]): at 100,000 rows of d' = 1024 it reads 400 MB per
//! update, and one core cannot take in memory at the rate the cores together can. Each row's
//! sums are computed as on one thread, so the results are the same bits.

use super::Row;
use crate::math::simd;

simd::dispatch! {
    /// `out[i] = z_i · u` for the f32 rows `z` (each of `u.len()` values), accumulated in f64:
    /// one pass over Z.
    pub fn dot_rows(z: &[Row], u: &[f64], out: &mut [f64]);
    ["avx2", "fma"] => dot_rows_body::<true>,
    _ => dot_rows_body::<false>,
}

simd::dispatch! {
    /// Two dot products per row in the same pass: `a[i] = z_i · u`, `b[i] = z_i · v`.
    pub fn dot_rows2(z: &[Row], u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]);
    ["avx2", "fma"] => dot_rows2_avx2,
    _ => dot_rows2_body::<false>,
}

simd::dispatch! {
    /// Four dot products per row in one pass: `out[i][k] = z_i · vs[k]`.
    pub fn dot_rows4(z: &[Row], vs: &[&[f64]; 4], out: &mut [[f64; 4]]);
    ["avx2", "fma"] => dot_rows_k_avx2::<4>,
    _ => dot_rows_k_body::<4, false>,
}

/// [`dot_rows4`] on every core for a large Z.
pub fn dot_rows4_par(z: &[Row], vs: &[&[f64]; 4], out: &mut [[f64; 4]]) {
    in_bands(z, vs[0].len(), out, |zb, ob| dot_rows4(zb, vs, ob));
}

const LANES: usize = 16;

/// Values of Z (rows times their length) from which a pass is split over the cores: 4 Mi f32
/// values (16 MB), a few milliseconds of dots, against a few tens of microseconds to start a
/// thread.
pub const PARALLEL_VALUES: usize = 1 << 22;

/// How many bands a pass over `values` values of Z is cut into.
fn bands(rows: usize, values: usize) -> usize {
    if values < PARALLEL_VALUES {
        return 1;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    cores.min(values / PARALLEL_VALUES).min(rows).max(1)
}

/// [`dot_rows`] on every core for a large Z.
pub fn dot_rows_par(z: &[Row], u: &[f64], out: &mut [f64]) {
    in_bands(z, u.len(), out, |zb, ob| dot_rows(zb, u, ob));
}

/// Runs `pass` over bands of rows of `z` (each of `d` values) and the matching bands of
/// `out`, one thread each, or over all of them on this thread when Z is small.
fn in_bands<T: Send>(z: &[Row], d: usize, out: &mut [T], pass: impl Fn(&[Row], &mut [T]) + Sync) {
    let n = bands(z.len(), z.len() * d);
    if n == 1 {
        return pass(z, out);
    }
    let band = z.len().div_ceil(n);
    let pass = &pass;
    std::thread::scope(|s| {
        for (zb, ob) in z.chunks(band).zip(out.chunks_mut(band)) {
            s.spawn(move || pass(zb, ob));
        }
    });
}

/// [`dot_rows2`] on every core for a large Z.
pub fn dot_rows2_par(z: &[Row], u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]) {
    let n = bands(z.len(), z.len() * u.len());
    if n == 1 {
        return dot_rows2(z, u, v, a, b);
    }
    let band = z.len().div_ceil(n);
    std::thread::scope(|s| {
        let outs = a.chunks_mut(band).zip(b.chunks_mut(band));
        for (zb, (ab, bb)) in z.chunks(band).zip(outs) {
            s.spawn(move || dot_rows2(zb, u, v, ab, bb));
        }
    });
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f64, x: f64, y: f64) -> f64 {
    if FMA {
        x.mul_add(y, acc)
    } else {
        acc + x * y
    }
}

#[inline(always)]
pub(super) fn dot_rows_body<const FMA: bool>(z: &[Row], u: &[f64], out: &mut [f64]) {
    assert!(z.len() == out.len() && z.iter().all(|r| r.len() == u.len()));
    for (row, o) in z.iter().zip(out.iter_mut()) {
        let mut acc = [0.0f64; LANES];
        let rc = row.chunks_exact(LANES);
        let uc = u.chunks_exact(LANES);
        let (rt, ut) = (rc.remainder(), uc.remainder());
        for (r, w) in rc.zip(uc) {
            for l in 0..LANES {
                acc[l] = madd::<FMA>(acc[l], r[l] as f64, w[l]);
            }
        }
        let mut s = 0.0;
        for (r, w) in rt.iter().zip(ut) {
            s = madd::<FMA>(s, *r as f64, *w);
        }
        *o = acc.iter().sum::<f64>() + s;
    }
}

#[inline(always)]
fn dot_rows2_body<const FMA: bool>(z: &[Row], u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]) {
    let d = u.len();
    assert!(v.len() == d && z.len() == a.len() && a.len() == b.len());
    assert!(z.iter().all(|r| r.len() == d));
    const H: usize = LANES / 2;
    for ((row, oa), ob) in z.iter().zip(a.iter_mut()).zip(b.iter_mut()) {
        let mut acc_a = [0.0f64; H];
        let mut acc_b = [0.0f64; H];
        // Zipped exact chunks, not indexing: no bounds checks, so the loop vectorises.
        let rc = row.chunks_exact(H);
        let uc = u.chunks_exact(H);
        let vc = v.chunks_exact(H);
        let (rt, ut, vt) = (rc.remainder(), uc.remainder(), vc.remainder());
        for ((r, wu), wv) in rc.zip(uc).zip(vc) {
            for l in 0..H {
                let x = r[l] as f64;
                acc_a[l] = madd::<FMA>(acc_a[l], x, wu[l]);
                acc_b[l] = madd::<FMA>(acc_b[l], x, wv[l]);
            }
        }
        let (mut sa, mut sb) = (0.0, 0.0);
        for ((r, wu), wv) in rt.iter().zip(ut).zip(vt) {
            let x = *r as f64;
            sa = madd::<FMA>(sa, x, *wu);
            sb = madd::<FMA>(sb, x, *wv);
        }
        *oa = acc_a.iter().sum::<f64>() + sa;
        *ob = acc_b.iter().sum::<f64>() + sb;
    }
}

/// K dots per row, each value of the row read once for all K vectors.
#[inline(always)]
pub(super) fn dot_rows_k_body<const K: usize, const FMA: bool>(
    z: &[Row],
    vs: &[&[f64]; K],
    out: &mut [[f64; K]],
) {
    const H: usize = 4;
    let d = vs[0].len();
    assert!(vs.iter().all(|v| v.len() == d) && z.len() == out.len());
    assert!(z.iter().all(|r| r.len() == d));
    let whole = d - d % H;
    for (row, o) in z.iter().zip(out.iter_mut()) {
        let mut acc = [[0.0f64; H]; K];
        for j in (0..whole).step_by(H) {
            let r: &[f32; H] = row[j..j + H].try_into().expect("H values");
            for (a, v) in acc.iter_mut().zip(vs) {
                let w: &[f64; H] = v[j..j + H].try_into().expect("H values");
                for l in 0..H {
                    a[l] = madd::<FMA>(a[l], r[l] as f64, w[l]);
                }
            }
        }
        for ((ok, a), v) in o.iter_mut().zip(&acc).zip(vs) {
            let mut tail = 0.0;
            for j in whole..d {
                tail = madd::<FMA>(tail, row[j] as f64, v[j]);
            }
            *ok = a.iter().sum::<f64>() + tail;
        }
    }
}

/// [`dot_rows4`] with AVX2 and FMA, written out: LLVM spills the generic body's 4 K
/// accumulators of one lane instead of keeping K registers of four. Four values of a row
/// are widened once and multiplied into one accumulator per vector; the tail and the final
/// sums are those of [`dot_rows_k_body`]'s FMA copy, lane for lane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2", enable = "fma")]
fn dot_rows_k_avx2<const K: usize>(z: &[Row], vs: &[&[f64]; K], out: &mut [[f64; K]]) {
    use std::arch::x86_64::*;
    const H: usize = 4;
    let d = vs[0].len();
    assert!(vs.iter().all(|v| v.len() == d) && z.len() == out.len());
    assert!(z.iter().all(|r| r.len() == d));
    let whole = d - d % H;
    for (row, o) in z.iter().zip(out.iter_mut()) {
        let mut acc = [_mm256_setzero_pd(); K];
        for j in (0..whole).step_by(H) {
            // SAFETY: j + H <= whole <= d = row.len() = v.len(): four in-bounds values each.
            let r = _mm256_cvtps_pd(unsafe { _mm_loadu_ps(row.as_ptr().add(j)) });
            for (a, v) in acc.iter_mut().zip(vs) {
                let w = unsafe { _mm256_loadu_pd(v.as_ptr().add(j)) };
                *a = _mm256_fmadd_pd(r, w, *a);
            }
        }
        for ((ok, a), v) in o.iter_mut().zip(&acc).zip(vs) {
            let mut lanes = [0.0f64; H];
            // SAFETY: `lanes` holds four f64, one unaligned 256-bit store.
            unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), *a) };
            let mut tail = 0.0;
            for j in whole..d {
                tail = madd::<true>(tail, row[j] as f64, v[j]);
            }
            *ok = lanes.iter().sum::<f64>() + tail;
        }
    }
}

/// [`dot_rows2`] with AVX2 and FMA: [`dot_rows_k_avx2`] for two vectors, a block of rows at a
/// time (the generic body vectorises across the row's values but keeps half the registers
/// idle; this one reads Z at the memory's rate).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2", enable = "fma")]
fn dot_rows2_avx2(z: &[Row], u: &[f64], v: &[f64], a: &mut [f64], b: &mut [f64]) {
    const BLOCK: usize = 256;
    assert!(z.len() == a.len() && a.len() == b.len());
    let mut out = [[0.0f64; 2]; BLOCK];
    let blocks = z
        .chunks(BLOCK)
        .zip(a.chunks_mut(BLOCK))
        .zip(b.chunks_mut(BLOCK));
    for ((zb, ab), bb) in blocks {
        let out = &mut out[..zb.len()];
        dot_rows_k_avx2::<2>(zb, &[u, v], out);
        for ((o, ai), bi) in out.iter().zip(ab).zip(bb) {
            (*ai, *bi) = (o[0], o[1]);
        }
    }
}
