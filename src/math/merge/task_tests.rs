//! The task-vector family (`task_arithmetic`, `dare_linear`, `dare_ties`) against a float64
//! reference written here from the definitions, with the DARE mask v1 recomputed here from its
//! documented recipe; the mask's golden values, its kept fraction, the rescaling, and the
//! independence of the bytes from the chunking.

use super::tests::{dec, enc, FLOATS};
use super::*;
use crate::math::rng::Rng;

/// SplitMix64's output from `state` (Vigna's `splitmix64.c`), transcribed for the reference.
pub(super) fn splitmix_ref(state: u64) -> u64 {
    let mut z = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The DARE mask v1 of the module docs, written again: is element `e` of input `i` kept?
pub(super) fn kept_ref(seed: u64, i: usize, tensor: &str, e: u64, density: f64) -> bool {
    let mut t: u64 = 0xCBF2_9CE4_8422_2325;
    for b in tensor.bytes() {
        t = (t ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    let key = Rng::stream(Rng::stream(seed, i as u64).next_u64(), t).next_u64();
    let u = splitmix_ref(key.wrapping_add(e.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
    ((u >> 11) as f64) * 2f64.powi(-53) < density
}

/// δ as torch takes it: in f32 for the narrow dtypes, in f64 for F64.
pub(super) fn delta_ref(dtype: FloatDtype, x: f64, b: f64) -> f64 {
    match dtype {
        FloatDtype::F64 => x - b,
        _ => (x as f32 - b as f32) as f64,
    }
}

/// mergekit's generalised task arithmetic in f64, element by element, from its definition.
fn reference(
    dtype: FloatDtype,
    tv: &TaskVector,
    tensor: &str,
    xs: &[Vec<f64>],
    base: &[f64],
    w: &[f64],
) -> Vec<f64> {
    let n = base.len();
    let mut ds: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| (0..n).map(|e| delta_ref(dtype, x[e], base[e])).collect())
        .collect();
    if let Sparsify::Dare {
        density,
        rescale,
        seed,
    } = tv.sparsify
    {
        for (i, d) in ds.iter_mut().enumerate().filter(|_| density < 1.0) {
            let before: f64 = d.iter().map(|v| v.abs()).sum();
            for (e, v) in d.iter_mut().enumerate() {
                if !kept_ref(seed, i, tensor, e as u64, density) {
                    *v = 0.0;
                }
            }
            let after: f64 = d.iter().map(|v| v.abs()).sum();
            if rescale && before >= 1e-7 && after >= 1e-7 {
                d.iter_mut().for_each(|v| *v *= before / after);
            }
        }
    }
    combine_ref(tv, &ds, base, w)
}

/// The weighting, election, normalisation and scale of the family, on sparsified deltas.
pub(super) fn combine_ref(tv: &TaskVector, ds: &[Vec<f64>], base: &[f64], w: &[f64]) -> Vec<f64> {
    (0..base.len())
        .map(|e| {
            let wd: Vec<f64> = ds.iter().zip(w).map(|(d, w)| w * d[e]).collect();
            let (mixed, divisor) = if tv.consensus {
                let up = wd.iter().sum::<f64>() >= 0.0;
                let agree: Vec<bool> = wd.iter().map(|v| *v != 0.0 && (*v > 0.0) == up).collect();
                let mixed: f64 = wd.iter().zip(&agree).filter(|p| *p.1).map(|p| p.0).sum();
                let kept: f64 = w.iter().zip(&agree).filter(|p| *p.1).map(|p| p.0).sum();
                (mixed, if kept == 0.0 { 1.0 } else { kept })
            } else {
                let s: f64 = w.iter().sum();
                (wd.iter().sum(), if s.abs() < 1e-8 { 1.0 } else { s })
            };
            let mixed = if tv.normalize { mixed / divisor } else { mixed };
            base[e] + tv.scale * mixed
        })
        .collect()
}

/// The spacing of `dtype`'s values around `x`.
pub(super) fn ulp(dtype: FloatDtype, x: f64) -> f64 {
    let bits = match dtype {
        FloatDtype::F64 => 52,
        FloatDtype::F32 => 23,
        FloatDtype::F16 => 10,
        FloatDtype::BF16 => 7,
    };
    let floor = 2f64.powi(-(bits + 14));
    2f64.powi(x.abs().max(floor).log2().floor() as i32 - bits)
}

fn dare(density: f64, rescale: bool, seed: u64) -> Sparsify {
    Sparsify::Dare {
        density,
        rescale,
        seed,
    }
}

fn task(sparsify: Sparsify, consensus: bool, scale: f64, normalize: bool) -> Method {
    Method::TaskVector(TaskVector {
        sparsify,
        consensus,
        scale,
        normalize,
    })
}

/// Random inputs near a base, with zero deltas and sign disagreements.
pub(super) fn inputs(r: &mut Rng, k: usize, n: usize) -> (Vec<Vec<f64>>, Vec<f64>) {
    let base: Vec<f64> = (0..n).map(|_| r.normal() * 0.05).collect();
    let xs = (0..k)
        .map(|_| {
            base.iter()
                .map(|b| match r.below(10) {
                    0 => *b,
                    _ => b + r.normal() * 0.01,
                })
                .collect()
        })
        .collect();
    (xs, base)
}

fn merged(
    dtype: FloatDtype,
    m: &Method,
    xs: &[Vec<u8>],
    w: &[f64],
    base: &[u8],
    chunk: usize,
) -> Vec<u8> {
    let ins: Vec<&[u8]> = xs.iter().map(|x| &x[..]).collect();
    merge_tensor(dtype, m, "layer.weight", &ins, w, Some(base), chunk).unwrap()
}

#[test]
fn every_task_vector_method_matches_the_float64_reference() {
    let mut r = Rng::new(31);
    let sparsities = [
        Sparsify::None,
        dare(0.3, true, 7),
        dare(0.5, false, 1),
        dare(1.0, true, 3),
    ];
    for dtype in [FloatDtype::F64, FloatDtype::F32, FloatDtype::BF16] {
        for (round, sparsify) in sparsities.into_iter().enumerate() {
            for consensus in [false, true] {
                let (k, n) = (1 + round % 3 + consensus as usize, 700);
                let (xs, base) = inputs(&mut r, k, n);
                // Round-trip through the dtype, so the reference sees the stored values.
                let xs: Vec<Vec<f64>> = xs.iter().map(|x| dec(dtype, &enc(dtype, x))).collect();
                let base = dec(dtype, &enc(dtype, &base));
                let w: Vec<f64> = (0..k).map(|i| [0.5, 1.0, 0.25, 2.0][i]).collect();
                for (scale, normalize) in [(1.0, false), (0.7, true)] {
                    let tv = TaskVector {
                        sparsify,
                        consensus,
                        scale,
                        normalize,
                    };
                    let want = reference(dtype, &tv, "layer.weight", &xs, &base, &w);
                    let bytes: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
                    let out = merged(
                        dtype,
                        &Method::TaskVector(tv),
                        &bytes,
                        &w,
                        &enc(dtype, &base),
                        300,
                    );
                    for (e, (g, x)) in dec(dtype, &out).iter().zip(&want).enumerate() {
                        // One rounding to the dtype; for F64, the reference's own rounding.
                        let tol = match dtype {
                            FloatDtype::F64 => 1e-14 * (1.0 + x.abs()),
                            _ => ulp(dtype, *x),
                        };
                        assert!(
                            (g - x).abs() <= tol,
                            "{dtype:?} {tv:?} element {e}: got {g}, reference {x}"
                        );
                    }
                }
            }
        }
    }
}

/// Any chunking gives the same bytes, and so does the same request again; another seed
/// another output.
#[test]
fn dare_bytes_depend_on_the_seed_and_not_on_the_chunking() {
    let mut r = Rng::new(5);
    for dtype in FLOATS {
        let (xs, base) = inputs(&mut r, 3, 1000);
        let xs: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
        let base = enc(dtype, &base);
        let w = [0.5, 0.3, 0.2];
        for consensus in [false, true] {
            let m = task(dare(0.4, true, 11), consensus, 1.0, false);
            let whole = merged(dtype, &m, &xs, &w, &base, 1000);
            for chunk in [1, 7, 256, 333] {
                assert_eq!(
                    merged(dtype, &m, &xs, &w, &base, chunk),
                    whole,
                    "{dtype:?} {chunk}"
                );
            }
            assert_eq!(merged(dtype, &m, &xs, &w, &base, 1000), whole);
            let other = task(dare(0.4, true, 12), consensus, 1.0, false);
            assert_ne!(
                merged(dtype, &other, &xs, &w, &base, 1000),
                whole,
                "{dtype:?}"
            );
        }
    }
}

#[test]
fn dare_keeps_the_density_share_within_binomial_tolerance() {
    let n = 100_000u64;
    let (density, mask) = (0.3, DareMask::new(9, 1, "model.embed_tokens.weight"));
    let threshold = keep_threshold(density);
    let kept = (0..n).filter(|&e| mask.keeps(e, threshold)).count() as f64;
    // Binomial(100000, 0.3): sd 144.9; 5 sd.
    assert!((kept - 30_000.0).abs() < 725.0, "kept {kept}");
    // The same through a merge: one input, δ = 1 everywhere, no rescaling.
    let dtype = FloatDtype::F32;
    let (base, x) = (
        enc(dtype, &vec![0.0; n as usize]),
        enc(dtype, &vec![1.0; n as usize]),
    );
    let m = task(dare(density, false, 9), false, 1.0, false);
    let out = dec(dtype, &merged(dtype, &m, &[x], &[1.0], &base, 4096));
    let ones = out.iter().filter(|v| **v == 1.0).count() as f64;
    assert_eq!(
        ones as usize + out.iter().filter(|v| **v == 0.0).count(),
        n as usize
    );
    assert!((ones - 30_000.0).abs() < 725.0, "kept {ones}");
}

/// With `rescale` the kept δ carry the L1 norm of the whole δ (mergekit's rescaling), about
/// 1/density times each kept value; without it they are δ itself.
#[test]
fn dare_rescaling_restores_the_l1_norm() {
    let mut r = Rng::new(8);
    let dtype = FloatDtype::F64;
    let (xs, base) = inputs(&mut r, 1, 50_000);
    let delta: Vec<f64> = xs[0].iter().zip(&base).map(|(x, b)| x - b).collect();
    let (x, b) = (enc(dtype, &xs[0]), enc(dtype, &base));
    let l1 = |v: &[f64]| v.iter().map(|x| x.abs()).sum::<f64>();
    for rescale in [true, false] {
        let m = task(dare(0.25, rescale, 2), false, 1.0, false);
        let out = dec(
            dtype,
            &merged(dtype, &m, std::slice::from_ref(&x), &[1.0], &b, 5000),
        );
        let got: Vec<f64> = out.iter().zip(&base).map(|(o, b)| o - b).collect();
        let kept: Vec<(f64, f64)> = got
            .iter()
            .zip(&delta)
            .filter(|(g, _)| **g != 0.0)
            .map(|(g, d)| (*g, *d))
            .collect();
        let ratio = kept.iter().map(|(g, d)| g / d).sum::<f64>() / kept.len() as f64;
        if rescale {
            assert!((l1(&got) - l1(&delta)).abs() < 1e-9 * l1(&delta));
            // The factor is ‖δ‖₁ / ‖kept δ‖₁, near 1/density for many elements.
            assert!((ratio - 4.0).abs() < 0.1, "ratio {ratio}");
        } else {
            assert!((ratio - 1.0).abs() < 1e-9, "ratio {ratio}");
        }
    }
}

/// Density 1 drops nothing: `dare_linear` is `task_arithmetic` and `dare_ties` is `ties`
/// (positive weights), bit for bit.
#[test]
fn density_one_is_task_arithmetic_and_ties() {
    let mut r = Rng::new(12);
    for dtype in FLOATS {
        let (xs, base) = inputs(&mut r, 3, 600);
        let xs: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
        let base = enc(dtype, &base);
        let w = [0.6, 0.3, 0.1];
        for normalize in [false, true] {
            let plain = task(Sparsify::None, false, 0.8, normalize);
            let dare_linear = task(dare(1.0, true, 4), false, 0.8, normalize);
            let a = merged(dtype, &plain, &xs, &w, &base, 100);
            assert_eq!(merged(dtype, &dare_linear, &xs, &w, &base, 100), a);
            let ties = Method::Ties {
                density: 1.0,
                scale: 0.8,
                renormalize: normalize,
            };
            let dare_ties = task(dare(1.0, true, 4), true, 0.8, normalize);
            assert_eq!(
                merged(dtype, &dare_ties, &xs, &w, &base, 100),
                merged(dtype, &ties, &xs, &w, &base, 100),
                "{dtype:?} {normalize}"
            );
        }
    }
}

#[test]
fn nothing_kept_returns_the_base_bits_including_negative_zero() {
    let dtype = FloatDtype::BF16;
    let base = enc(dtype, &[-0.0, 1.0, -2.5]);
    for consensus in [false, true] {
        for sparsify in [Sparsify::None, dare(0.5, true, 1)] {
            let m = task(sparsify, consensus, 2.0, true);
            let out = merged(
                dtype,
                &m,
                &[base.clone(), base.clone()],
                &[0.5, 0.5],
                &base,
                2,
            );
            assert_eq!(out, base);
        }
    }
}

#[test]
fn dare_needs_its_chunk_state_and_a_base() {
    let x = enc(FloatDtype::F32, &[1.0, 2.0]);
    let mut out = vec![0u8; 8];
    let m = task(dare(0.5, true, 0), false, 1.0, false);
    let state = ChunkState::default;
    let r = merge_chunk(
        FloatDtype::F32,
        &m,
        &[&x],
        &[1.0],
        Some(&x),
        state(),
        &mut out,
    );
    assert!(matches!(r, Err(MathError::Protocol(_))), "{r:?}");
    let r = merge_chunk(FloatDtype::F32, &m, &[&x], &[1.0], None, state(), &mut out);
    assert_eq!(r, Err(MathError::MissingBase));
    let bad = task(dare(0.0, true, 0), false, 1.0, false);
    let r = merge_chunk(
        FloatDtype::F32,
        &bad,
        &[&x],
        &[1.0],
        Some(&x),
        state(),
        &mut out,
    );
    assert!(matches!(
        r,
        Err(MathError::InvalidParameter {
            name: "density",
            ..
        })
    ));
}

/// The exact norms do not depend on the order of the values, at either width.
#[test]
fn l1_sums_are_exact_in_any_order() {
    let mut r = Rng::new(3);
    let values: Vec<f64> = (0..10_000)
        .map(|i| r.normal() * [1e-30, 1.0, 1e20, 1e-310][i % 4])
        .collect();
    for width in [32, 64] {
        let m: Vec<u64> = values
            .iter()
            .map(|v| match width {
                32 => (v.abs() as f32).to_bits() as u64,
                _ => v.abs().to_bits(),
            })
            .collect();
        let sum_of = |bits: &[u64], reversed: bool| {
            let mut s = L1Sum::new(width);
            let mut add = |b: &u64| s.add_bits(*b);
            if reversed {
                bits.iter().rev().for_each(&mut add);
            } else {
                bits.iter().for_each(&mut add);
            }
            s
        };
        let forward = sum_of(&m, false);
        assert_eq!(forward, sum_of(&m, true));
        let mut halves = sum_of(&m[..5000], true);
        halves.absorb(&sum_of(&m[5000..], false));
        assert_eq!(forward, halves);
        let plain: f64 = match width {
            32 => m.iter().map(|b| f32::from_bits(*b as u32) as f64).sum(),
            _ => m.iter().map(|b| f64::from_bits(*b)).sum(),
        };
        assert!((forward.value() - plain).abs() <= 1e-12 * plain, "{width}");
    }
    let mut tiny = L1Sum::new(64);
    tiny.add_bits(3);
    tiny.add_bits(f64::MIN_POSITIVE.to_bits());
    assert_eq!(tiny.value(), f64::from_bits(3) + f64::MIN_POSITIVE);
    let mut tiny32 = L1Sum::new(32);
    tiny32.add_bits(1);
    tiny32.add_bits(1.5f32.to_bits() as u64);
    assert_eq!(tiny32.value(), f32::from_bits(1) as f64 + 1.5);
}

/// GOLDEN VALUES of the DARE mask v1 (computed once by this implementation, and reproduced by
/// an independent Python transcription of FNV-1a, SplitMix64 and xoshiro256** when they were
/// pinned; `kept_ref` is the recipe of the module docs written again): they may never change,
/// or every seeded DARE merge changes. A new mask is a new version (`DARE_MASK`).
#[test]
fn golden_values_pin_the_dare_mask_v1() {
    assert_eq!(name_hash(""), 0xCBF2_9CE4_8422_2325);
    assert_eq!(name_hash("a"), 0xAF63_DC4C_8601_EC8C); // FNV-1a's published vector
    let mask = DareMask::new(42, 2, "model.layers.0.mlp.up_proj.weight");
    let draws: Vec<u64> = (0..3).map(|e| mask.draw(e)).collect();
    assert_eq!(draws, GOLDEN_DRAWS);
    let kept: String = (0..40)
        .map(|e| {
            if mask.keeps(e, keep_threshold(0.3)) {
                '1'
            } else {
                '0'
            }
        })
        .collect();
    assert_eq!(kept, GOLDEN_KEPT);
    for e in 0..2000 {
        let want = kept_ref(42, 2, "model.layers.0.mlp.up_proj.weight", e, 0.3);
        assert_eq!(mask.keeps(e, keep_threshold(0.3)), want, "element {e}");
    }
    assert_eq!(DARE_MASK, "dare-mask/1");
}

/// The norms pass's ‖δ‖₁ and ‖kept δ‖₁ over F32 inputs (fed in two pieces) are the float64
/// sums of the same |δ| (δ taken in f32, as the kernels take it), split by the mask's own
/// per-element answer: zeros, subnormals and magnitudes over seven decades.
#[test]
fn dare_norms_of_f32_deltas_are_their_sums() {
    let mut r = Rng::new(21);
    let (n, dtype) = (5000usize, FloatDtype::F32);
    let x: Vec<f64> = (0..n)
        .map(|e| match e % 5 {
            0 => 0.0,
            1 => 1e-40 * r.normal(),
            _ => r.normal() * 10f64.powi((e % 7) as i32 - 3),
        })
        .collect();
    let base: Vec<f64> = (0..n)
        .map(|e| if e % 3 == 0 { x[e] } else { r.normal() })
        .collect();
    let (xb, bb) = (enc(dtype, &x), enc(dtype, &base));
    let (xs, bs) = (dec(dtype, &xb), dec(dtype, &bb));
    let (mask, threshold) = (DareMask::new(3, 1, "w"), keep_threshold(0.3));
    let mut norms = DareNorms::new(dtype);
    let cut = 1234 * 4;
    norms
        .feed(dtype, &mask, threshold, 0, &xb[..cut], &bb[..cut])
        .unwrap();
    norms
        .feed(dtype, &mask, threshold, 1234, &xb[cut..], &bb[cut..])
        .unwrap();
    let (all, kept) = norms.sums();
    let (mut want_all, mut want_kept) = (0.0f64, 0.0f64);
    for e in 0..n {
        let d = ((xs[e] as f32) - (bs[e] as f32)).abs() as f64;
        want_all += d;
        if mask.keeps(e as u64, threshold) {
            want_kept += d;
        }
    }
    assert!(want_kept > 0.0 && want_kept < want_all);
    for (got, want) in [(all.value(), want_all), (kept.value(), want_kept)] {
        assert!((got - want).abs() <= 1e-12 * want, "{got} against {want}");
    }
}

/// The block draw (AVX2 on machines that have it) answers as the per-element definition, at
/// every threshold from none kept to all kept, and where the element index wraps.
#[test]
fn block_draws_keep_what_single_draws_keep() {
    let mut r = Rng::new(5);
    for round in 0..300 {
        let mask = DareMask::new(r.next_u64(), round % 4, &format!("t{round}"));
        let first = [0, r.next_u64() >> 8, u64::MAX - 100, r.next_u64()][round % 4];
        let density = [1e-9, 0.3, 0.5, 0.999, 1.0][round % 5];
        let threshold = [keep_threshold(density), 0, u64::MAX][round % 11 % 3];
        let mut kept = [false; BLOCK];
        mask.keep_block(first, threshold, &mut kept);
        for (e, &k) in kept.iter().enumerate() {
            let want = mask.keeps(first.wrapping_add(e as u64), threshold);
            assert_eq!(k, want, "round {round} first {first} element {e}");
        }
    }
}

const GOLDEN_DRAWS: [u64; 3] = [
    4136661030684992373,
    11229559027440429153,
    11624613931265103194,
];
const GOLDEN_KEPT: &str = "1000000100110001001000000100001101101000";
