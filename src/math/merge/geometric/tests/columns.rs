//! `nuslerp` with `nuslerp_row_wise` (and `nuslerp_flatten: false`) against mergekit's
//! definition written out here: transpose dims 0 and −1, slerp each row of the last
//! dimension ([`ref_nuslerp`] on it), transpose back.

use super::*;

/// mergekit's `transpose(0, -1)` of a row-major 3-D tensor [d0, d1, d2]: [d2, d1, d0].
fn transpose3(v: &[f64], [d0, d1, d2]: [usize; 3]) -> Vec<f64> {
    let mut out = vec![0.0; v.len()];
    for i0 in 0..d0 {
        for i1 in 0..d1 {
            for i2 in 0..d2 {
                out[(i2 * d1 + i1) * d0 + i0] = v[(i0 * d1 + i1) * d2 + i2];
            }
        }
    }
    out
}

/// mergekit's nuslerp(t, v0, v1, dim=0, flatten=False) of [d0, d1, d2] tensors.
fn ref_nuslerp_dim0(t: f64, v0: &[f64], v1: &[f64], shape: [usize; 3]) -> Vec<f64> {
    let [d0, d1, d2] = shape;
    let (a, b) = (transpose3(v0, shape), transpose3(v1, shape));
    let mut res = Vec::with_capacity(v0.len());
    for r in (0..a.len()).step_by(d0) {
        res.extend(ref_nuslerp(t, &a[r..r + d0], &b[r..r + d0]));
    }
    // Transposing [d2, d1, d0] back is the same map with the dims reversed.
    transpose3(&res, [d2, d1, d0])
}

#[test]
fn nuslerp_row_wise_slerps_each_column_along_dim_0_whatever_the_chunking() {
    let shape = [13usize, 7, 5];
    let (d0, stride) = (shape[0], shape[1] * shape[2]);
    let n = d0 * stride;
    let (base, mut xs) = family(2, n);
    // Column 4: the second entry twice the first along it (colinear: the linear branch).
    // Column 9: both entries equal the base (zero deltas: on deltas, the base).
    for i0 in 0..d0 {
        let e = i0 * stride + 4;
        xs[1][e] = 2.0 * xs[0][e];
        let e = i0 * stride + 9;
        xs[0][e] = base[e];
        xs[1][e] = base[e];
    }
    let w = [0.25, 0.75];
    let shape_u64 = shape.map(|d| d as u64);
    for on_base in [false, true] {
        let g = Geometric::NuslerpColumns { on_base };
        for dtype in [FloatDtype::F32, FloatDtype::F64] {
            // Chunks of the whole tensor, longer than a row of dim 0, one row, shorter (the
            // columns wrap inside chunks and parts), and a few elements.
            for chunk in [n, 100, stride, 17, 3] {
                let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(dtype, x)).collect();
                let bb = enc(dtype, &base);
                let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
                let b = on_base.then_some(&bb[..]);
                let got = merge_rows(dtype, &g, &shape_u64, &ins, &w, b, chunk).unwrap();
                let out = dec(dtype, &got);
                let x: Vec<Vec<f64>> = xb.iter().map(|x| dec(dtype, x)).collect();
                let b = dec(dtype, &bb);
                let exact = if on_base {
                    let s = ref_nuslerp_dim0(0.75, &minus(&x[0], &b), &minus(&x[1], &b), shape);
                    plus(&s, &b)
                } else {
                    ref_nuslerp_dim0(0.75, &x[0], &x[1], shape)
                };
                let what = format!("{dtype:?} on_base {on_base} chunk {chunk}");
                assert_within(&out, &exact, &[&x[0], &x[1], &b], &what);
                for i0 in 0..d0 {
                    if on_base {
                        let e = i0 * stride + 9;
                        assert_eq!(out[e], b[e], "{what}: a zero column is the base");
                    } else {
                        // The colinear column takes the linear branch.
                        let e = i0 * stride + 4;
                        let lin = 0.25 * x[0][e] + 0.75 * x[1][e];
                        assert!((out[e] - lin).abs() <= 1e-6 * lin.abs().max(1.0), "{what}");
                    }
                }
            }
        }
    }
}

#[test]
fn nuslerp_row_wise_is_not_per_row_and_a_1d_tensor_is_one_vector() {
    let (rows, cols) = (11usize, 23usize);
    let (_, xs) = family(2, rows * cols);
    let w = [0.5, 0.5];
    let xb: Vec<Vec<u8>> = xs.iter().map(|x| enc(FloatDtype::F64, x)).collect();
    let ins: Vec<&[u8]> = xb.iter().map(|x| x.as_slice()).collect();
    let shape = [rows as u64, cols as u64];
    let run = |g: Geometric, shape: &[u64]| {
        dec(
            FloatDtype::F64,
            &merge_rows(FloatDtype::F64, &g, shape, &ins, &w, None, 50).unwrap(),
        )
    };
    let columns = run(Geometric::NuslerpColumns { on_base: false }, &shape);
    let rows_out = run(Geometric::NuslerpRows { on_base: false }, &shape);
    // A [R, C] tensor has C columns of R: the reference on [R, C, 1].
    let exact = ref_nuslerp_dim0(0.5, &xs[0], &xs[1], [rows, cols, 1]);
    assert_within(&columns, &exact, &[&xs[0], &xs[1]], "2-D columns");
    assert!(columns
        .iter()
        .zip(&rows_out)
        .any(|(a, b)| (a - b).abs() > 1e-9));
    // A 1-D tensor: dims 0 and −1 are one, so one vector, the flattened nuslerp.
    let flat = run(
        Geometric::NuslerpColumns { on_base: false },
        &[(rows * cols) as u64],
    );
    let exact = ref_nuslerp(0.5, &xs[0], &xs[1]);
    assert_within(&flat, &exact, &[&xs[0], &xs[1]], "1-D");
    assert_eq!(column_stride(&[2, 3, 5]), 15);
    assert_eq!(column_stride(&[7]), 1);
    assert_eq!(column_stride(&[]), 1);
    assert_eq!(Lines::Columns(15).count(30), 15);
    assert_eq!(Lines::Columns(15).index(31), 1);
}
