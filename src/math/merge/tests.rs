//! The merge rules on small hand-checked cases, and the kernels' special paths against the
//! general ones.

use super::*;
use crate::math::dtype::{load, store};
use crate::math::rng::Rng;

pub(super) const FLOATS: [FloatDtype; 4] = [
    FloatDtype::F64,
    FloatDtype::F32,
    FloatDtype::F16,
    FloatDtype::BF16,
];

pub(super) fn enc(dtype: FloatDtype, v: &[f64]) -> Vec<u8> {
    let mut b = vec![0u8; v.len() * dtype.size()];
    store(dtype, v, &mut b).unwrap();
    b
}
pub(super) fn dec(dtype: FloatDtype, b: &[u8]) -> Vec<f64> {
    let mut v = vec![0.0; b.len() / dtype.size()];
    load(dtype, b, &mut v).unwrap();
    v
}

fn merge_tensor(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[Vec<u8>],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk: usize,
) -> Vec<u8> {
    let ins: Vec<&[u8]> = inputs.iter().map(|x| x.as_slice()).collect();
    super::merge_tensor(dtype, method, "t", &ins, weights, base, chunk).unwrap()
}

#[test]
fn worked_examples_of_every_method() {
    let base = [0.5, -0.5, 1.0, 0.0, 2.0, -1.0];
    let ins = [
        [1.0, -1.0, 1.0, 0.5, 2.0, -1.5],
        [0.0, -0.25, 1.5, -0.5, 2.0, -0.5],
        [0.75, 0.5, 0.5, 0.25, 2.0, -2.0],
    ];
    let w = [0.5, 0.3, 0.2];
    let cases: [(Method, [f64; 6]); 6] = [
        (
            Method::SignConsistent { renormalize: false },
            [0.65, -0.575, 1.05, 0.3, 2.0, -1.3],
        ),
        (
            Method::SignConsistent { renormalize: true },
            [0.928571, -0.71875, 1.05, 0.428571, 2.0, -1.3],
        ),
        (Method::Linear, [0.65, -0.475, 1.05, 0.15, 2.0, -1.3]),
        (
            Method::Ties {
                density: 1.0,
                scale: 1.0,
                renormalize: true,
            },
            [0.928571, 0.05, 1.5, 0.428571, 2.0, -1.642857],
        ),
        (
            Method::Ties {
                density: 0.5,
                scale: 1.0,
                renormalize: true,
            },
            [1.0, -1.0, 1.5, 0.5, 2.0, -2.0],
        ),
        (
            Method::Ties {
                density: 0.5,
                scale: 0.85,
                renormalize: false,
            },
            [0.7125, -0.7125, 1.1275, 0.2125, 2.0, -1.17],
        ),
    ];
    for dtype in [FloatDtype::F64, FloatDtype::F32] {
        let inputs: Vec<Vec<u8>> = ins.iter().map(|x| enc(dtype, x)).collect();
        let b = enc(dtype, &base);
        for (method, want) in &cases {
            for chunk in [1, 2, 6] {
                let got = dec(
                    dtype,
                    &merge_tensor(dtype, method, &inputs, &w, Some(&b), chunk),
                );
                for (g, x) in got.iter().zip(want) {
                    assert!(
                        (g - x).abs() < 1e-6,
                        "{dtype:?} {method:?} chunk {chunk}: {got:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn sign_ties_go_to_the_first_checkpoint_among_the_tied_and_negative_zero_is_zero() {
    let dtype = FloatDtype::F64;
    let m = Method::SignConsistent { renormalize: false };
    let w = [0.25; 4];
    // Element 0: +,−,+,− tie → first is +: (1 + 3)/4. Element 1: 0,−,−,+ → − wins 2 votes.
    // Element 2: −0, −1, +1, 0: zero has 2 votes (−0.0 counts as zero) → 0.
    // Element 3: 0, +, −, 0 → zero; element 4: −, 0, +, + → +.
    let ins = [
        [1.0, 0.0, -0.0, 0.0, -1.0],
        [-2.0, -1.0, -1.0, 2.0, 0.0],
        [3.0, -3.0, 1.0, -2.0, 4.0],
        [-4.0, 5.0, 0.0, 0.0, 8.0],
    ];
    let inputs: Vec<Vec<u8>> = ins.iter().map(|x| enc(dtype, x)).collect();
    let got = dec(dtype, &merge_tensor(dtype, &m, &inputs, &w, None, 5));
    assert_eq!(got, [1.0, -1.0, 0.0, 0.0, 3.0]);
    // A three-way tie (+, 0, −) goes to the first checkpoint's sign.
    let tri = [enc(dtype, &[-2.0]), enc(dtype, &[0.0]), enc(dtype, &[5.0])];
    let got = dec(
        dtype,
        &merge_tensor(dtype, &m, &tri, &[0.5, 0.25, 0.25], None, 1),
    );
    assert_eq!(got, [-1.0]);
}

#[test]
fn bit_identical_elements_come_out_exactly() {
    // 0.1 with weights summing to 1 would not survive w1*x + w2*x + w3*x exactly.
    for dtype in FLOATS {
        let x = enc(dtype, &[0.1, -0.0, 3.3, 7.0]);
        let y = enc(dtype, &[0.1, -0.0, 3.3, 7.5]);
        let inputs = vec![x.clone(), x.clone(), y];
        let w = [0.3, 0.3, 0.3];
        for m in [
            Method::Linear,
            Method::SignConsistent { renormalize: false },
        ] {
            let out = merge_tensor(dtype, &m, &inputs, &w, None, 4);
            let s = dtype.size();
            assert_eq!(out[..3 * s], x[..3 * s], "{dtype:?} {m:?}");
            let last = dec(dtype, &out[3 * s..])[0];
            assert!((last - 0.3 * 21.5).abs() < 0.05, "{dtype:?} {m:?} {last}");
        }
    }
}

#[test]
fn ties_without_base_or_bad_parameters_is_an_error() {
    let x = enc(FloatDtype::F32, &[1.0]);
    let mut out = vec![0u8; 4];
    let m = Method::Ties {
        density: 1.0,
        scale: 1.0,
        renormalize: true,
    };
    let r = merge_chunk(
        FloatDtype::F32,
        &m,
        &[&x],
        &[1.0],
        None,
        ChunkState::default(),
        &mut out,
    );
    assert_eq!(r, Err(MathError::MissingBase));
    let m = Method::Ties {
        density: 0.0,
        scale: 1.0,
        renormalize: true,
    };
    assert!(merge_chunk(
        FloatDtype::F32,
        &m,
        &[&x],
        &[1.0],
        Some(&x),
        ChunkState::default(),
        &mut out
    )
    .is_err());
    let m = Method::Ties {
        density: 0.5,
        scale: 1.0,
        renormalize: true,
    };
    assert!(merge_chunk(
        FloatDtype::F32,
        &m,
        &[&x],
        &[1.0],
        Some(&x),
        ChunkState::default(),
        &mut out
    )
    .is_err());
    assert!(merge_chunk(
        FloatDtype::F32,
        &Method::Linear,
        &[&x],
        &[],
        None,
        ChunkState::default(),
        &mut out
    )
    .is_err());
    assert!(merge_chunk(
        FloatDtype::F32,
        &Method::Linear,
        &[&x[..2]],
        &[1.0],
        None,
        ChunkState::default(),
        &mut out
    )
    .is_err());
    assert!(TrimFinder::new(32, 10, 1.5).is_err());
    assert!(TrimFinder::new(16, 10, 0.5).is_err());
}

#[test]
fn ties_with_nothing_kept_returns_base_bits_including_negative_zero() {
    let dtype = FloatDtype::F32;
    let base = enc(dtype, &[-0.0, 1.0]);
    // δ = 0 everywhere: never matches a sign, so Θ0 comes back bit for bit.
    let inputs = vec![base.clone(), base.clone()];
    let m = Method::Ties {
        density: 1.0,
        scale: 0.5,
        renormalize: false,
    };
    let out = merge_tensor(dtype, &m, &inputs, &[0.5, 0.5], Some(&base), 2);
    assert_eq!(out, base);
}

/// Density 1 runs its own kernel (no trim masks); it must give the bits of the trimming
/// kernel keeping everything.
#[test]
fn untrimmed_ties_kernel_matches_the_trimming_one_keeping_everything() {
    let mut r = Rng::new(6);
    for dtype in FLOATS {
        for n in [1, 15, 16, 300, 1000] {
            let k = 1 + r.below(5) as usize;
            // Small integers: zero deltas, sign ties and sums of exactly 0 are common.
            let value = |r: &mut Rng| match r.below(3) {
                0 => r.below(5) as f64 - 2.0,
                1 => -0.0,
                _ => r.normal() * 3.0,
            };
            let inputs: Vec<Vec<u8>> = (0..k)
                .map(|_| enc(dtype, &(0..n).map(|_| value(&mut r)).collect::<Vec<_>>()))
                .collect();
            let base = enc(dtype, &(0..n).map(|_| value(&mut r)).collect::<Vec<_>>());
            let refs: Vec<&[u8]> = inputs.iter().map(|v| &v[..]).collect();
            let weights: Vec<f64> = (0..k).map(|_| r.normal()).collect();
            for renormalize in [true, false] {
                let method = Method::Ties {
                    density: 1.0,
                    scale: 0.7,
                    renormalize,
                };
                let mut untrimmed = vec![0u8; base.len()];
                merge_chunk(
                    dtype,
                    &method,
                    &refs,
                    &weights,
                    Some(&base),
                    ChunkState::default(),
                    &mut untrimmed,
                )
                .unwrap();
                let mut all = vec![TrimCut::all().state(0); k];
                let mut trimmed = vec![0u8; base.len()];
                merge_chunk(
                    dtype,
                    &method,
                    &refs,
                    &weights,
                    Some(&base),
                    ChunkState::trims(&mut all),
                    &mut trimmed,
                )
                .unwrap();
                assert_eq!(untrimmed, trimmed, "{dtype:?} n={n} k={k} {renormalize}");
            }
        }
    }
}

/// The AVX2 copy of the kernels (AVX2 blocks for `sign_consistent` and untrimmed `ties` on
/// 32-bit bits, and for the task vectors that drop nothing on F32) must give the bytes of the
/// portable kernels, on the cases where they could part: zeros of both signs, subnormals, sign ties, elements equal in every input (and to
/// the base), zero and negative weights, kept weights summing to 0, partial blocks.
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_blocks_give_the_bytes_of_the_portable_kernels() {
    assert!(
        std::arch::is_x86_feature_detected!("avx2"),
        "this test runs the AVX2 kernels: it needs an AVX2 CPU, as CI's machines have"
    );
    let mut r = Rng::new(17);
    let value = |r: &mut Rng| match r.below(5) {
        0 => r.below(5) as f64 - 2.0,
        1 => -0.0,
        2 => 1e-42 * (r.below(3) as f64 - 1.0),
        _ => r.normal() * 3.0,
    };
    for round in 0..200 {
        let dtype = [FloatDtype::F32, FloatDtype::BF16, FloatDtype::F16][round % 3];
        // Every dtype meets every length (the lengths cycle at a third of the dtypes' pace),
        // so F32's in-place blocks are compared beyond the first block and before a tail.
        let (k, n) = (
            1 + r.below(7) as usize,
            [256, 1, 13, 100, 300, 1000, 512, 1013][(round / 3) % 8],
        );
        // A third of the elements hold the same value in every input; a sixth of the base's
        // equal the first input's.
        let shared: Vec<f64> = (0..n).map(|_| value(&mut r)).collect();
        let input = |r: &mut Rng| -> Vec<f64> {
            let own = |e: usize| {
                if e.is_multiple_of(3) {
                    shared[e]
                } else {
                    value(r)
                }
            };
            (0..n).map(own).collect()
        };
        let values: Vec<Vec<f64>> = (0..k).map(|_| input(&mut r)).collect();
        let base: Vec<f64> = (0..n)
            .map(|e| {
                if e % 6 == 0 {
                    values[0][e]
                } else {
                    value(&mut r)
                }
            })
            .collect();
        let (inputs, base) = (
            values.iter().map(|v| enc(dtype, v)).collect::<Vec<_>>(),
            enc(dtype, &base),
        );
        let refs: Vec<&[u8]> = inputs.iter().map(|x| &x[..]).collect();
        let weight = |r: &mut Rng| [0.0, 1.0, -1.0, r.normal()][r.below(4) as usize];
        let weights: Vec<f64> = (0..k).map(|_| weight(&mut r)).collect();
        let scale = [1.0, 0.5, -2.0][round % 3];
        for renormalize in [true, false] {
            let ties = Method::Ties {
                density: 1.0,
                scale,
                renormalize,
            };
            // The task vectors that drop nothing: the plain sum (normalised or not) and
            // TIES's election on the w_i δ_i (`dare_ties` at density 1).
            let task = |consensus| {
                Method::TaskVector(TaskVector {
                    sparsify: Sparsify::None,
                    consensus,
                    scale,
                    normalize: renormalize,
                })
            };
            for method in [
                Method::SignConsistent { renormalize },
                ties,
                task(false),
                task(true),
            ] {
                let mut fast = vec![0u8; base.len()];
                merge_chunk(
                    dtype,
                    &method,
                    &refs,
                    &weights,
                    Some(&base),
                    ChunkState::default(),
                    &mut fast,
                )
                .unwrap();
                let kernel =
                    Kernel::new(&method, k, &weights, Some(&base), ChunkState::default()).unwrap();
                let mut portable = vec![0u8; base.len()];
                super::kernels::run_portable(dtype, kernel, &refs, &weights, &mut portable);
                assert_eq!(
                    fast, portable,
                    "round {round}: {dtype:?} {method:?} k {k} n {n} weights {weights:?}"
                );
            }
        }
    }
}
