//! The per-row (and per-column) passes to the bit against their definition written out one
//! element at a time: a piece's sums are its products added one by one in flat order, from
//! zero, into their vector's slot, then added to the tensor's; an output element is
//! 0 + b_r Θ0 + Σ c_ri y_i, added in that order (without a base, no b_r Θ0 term) and rounded
//! once. The kernels keep sums in registers, coefficients per run of a row, and count columns
//! on; none of that may change a bit.

use super::*;

/// The deltas (or values) of a piece as the kernels see them: F32 and BF16 differences taken
/// in f32.
fn ys(dtype: FloatDtype, x: &[f64], base: &[f64], deltas: bool) -> Vec<f64> {
    x.iter()
        .zip(base)
        .map(|(&x, &b)| match (deltas, dtype) {
            (false, _) => x,
            (true, FloatDtype::F64) => x - b,
            (true, _) => (x as f32 - b as f32) as f64,
        })
        .collect()
}

#[test]
fn row_sums_and_outputs_are_the_one_element_at_a_time_definition_to_the_bit() {
    let mut rng = Rng::new(18);
    let (r, c) = (Lines::Rows, Lines::Columns);
    // K from 2 to 8: 3, 6, 10, 15, 21, 28 and 36 pairs, every remainder of 4 and none.
    for (k, lines, numel, piece) in [
        (2usize, r(1), 40usize, 7usize),
        (3, r(3), 1000, 256),
        (3, r(255), 2000, 300),
        (3, r(256), 1024, 1024),
        (4, r(257), 2570, 1000),
        (5, r(1000), 3000, 777),
        (6, r(4096), 9000, 4096),
        (7, r(300), 3000, 1000),
        (7, r(1), 50, 13),
        (8, r(97), 970, 500),
        (2, c(1), 40, 7),
        (2, c(3), 999, 256),
        (2, c(255), 2040, 300),
        (3, c(256), 2048, 1000),
        (2, c(300), 3000, 4096),
        (2, c(5000), 10000, 777),
        (7, c(40), 1200, 333),
    ] {
        for dtype in [FloatDtype::F32, FloatDtype::F64, FloatDtype::BF16] {
            // Spread magnitudes, so that the order of the adds shows in the sums' bits; signed
            // zeros, and values equal to the base's (zero deltas).
            let mut draw = || match rng.below(20) {
                0 => 0.0,
                1 => -0.0,
                _ => rng.normal() * (2.0f64).powi((rng.below(40) as i32) - 20),
            };
            let base: Vec<f64> = (0..numel).map(|_| draw()).collect();
            let xs: Vec<Vec<f64>> = (0..k)
                .map(|_| {
                    let mut x: Vec<f64> = (0..numel).map(|_| draw()).collect();
                    for e in (0..numel).step_by(11) {
                        x[e] = base[e];
                    }
                    x
                })
                .collect();
            // The values as stored.
            let (xb, bb): (Vec<Vec<u8>>, Vec<u8>) = (
                xs.iter().map(|x| enc(dtype, x)).collect(),
                enc(dtype, &base),
            );
            let xs: Vec<Vec<f64>> = xb.iter().map(|x| dec(dtype, x)).collect();
            let base = dec(dtype, &bb);
            let rows = lines.count(numel as u64) as usize;
            let vector = |e: usize| lines.index(e as u64) as usize;
            let p = k * (k + 1) / 2;
            let (mut total, mut want) = (vec![0.0; rows * p], vec![0.0; rows * p]);
            let step = piece * dtype.size();
            for s in (0..numel * dtype.size()).step_by(step) {
                let end = (s + step).min(numel * dtype.size());
                let (e0, e1) = (s / dtype.size(), end / dtype.size());
                // One RowGram per piece, fed in parts of 97 elements, as the server feeds a
                // chunk's pieces.
                let mut rg = RowGram::new(Space::Deltas, k, lines, e0 as u64);
                for f in (s..end).step_by(97 * dtype.size()) {
                    let g = (f + 97 * dtype.size()).min(end);
                    let ins: Vec<&[u8]> = xb.iter().map(|x| &x[f..g]).collect();
                    rg.feed(dtype, &ins, Some(&bb[f..g])).unwrap();
                }
                rg.add_to(&mut total);
                let d: Vec<Vec<f64>> = xs
                    .iter()
                    .map(|x| ys(dtype, &x[e0..e1], &base[e0..e1], true))
                    .collect();
                let mut piece_sums = vec![0.0; rows * p];
                let mut at = 0;
                for a in 0..k {
                    for b in a..k {
                        for e in e0..e1 {
                            piece_sums[vector(e) * p + at] += d[a][e - e0] * d[b][e - e0];
                        }
                        at += 1;
                    }
                }
                for (w, s) in want.iter_mut().zip(&piece_sums) {
                    *w += s;
                }
            }
            let what = format!("k {k} {lines:?} piece {piece} {dtype:?}");
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&total), bits(&want), "row sums, {what}");

            // The output pass: on deltas with the base (nuslerp on deltas), on values with
            // the base (filter-wise model_stock), on values without one (nuslerp).
            for (deltas, with_base) in [(true, true), (false, true), (false, false)] {
                let m = k + 1;
                let per_row: Vec<f64> = (0..rows * m)
                    .map(|i| match i % m {
                        0 if !with_base => 0.0,
                        _ if i % 7 == 3 => -0.0,
                        _ => rng.normal(),
                    })
                    .collect();
                let c = RowCoefficients { per_row, deltas };
                let mut out = vec![0u8; numel * dtype.size()];
                for s in (0..out.len()).step_by(step) {
                    let end = (s + step).min(out.len());
                    let ins: Vec<&[u8]> = xb.iter().map(|x| &x[s..end]).collect();
                    let r = RowChunk {
                        coefficients: &c,
                        lines,
                        first: (s / dtype.size()) as u64,
                    };
                    let b = with_base.then_some(&bb[s..end]);
                    combine_rows(dtype, r, &ins, b, &mut out[s..end]).unwrap();
                }
                let y: Vec<Vec<f64>> = xs.iter().map(|x| ys(dtype, x, &base, deltas)).collect();
                let expect: Vec<f64> = (0..numel)
                    .map(|e| {
                        let coef = &c.per_row[vector(e) * m..][..m];
                        let mut v = 0.0;
                        if with_base {
                            v += coef[0] * base[e];
                        }
                        for (i, y) in y.iter().enumerate() {
                            v += coef[1 + i] * y[e];
                        }
                        v
                    })
                    .collect();
                let expect = dec(dtype, &enc(dtype, &expect));
                let got = dec(dtype, &out);
                let what = format!("output, deltas {deltas}, base {with_base}, {what}");
                assert_eq!(bits(&got), bits(&expect), "{what}");
            }
        }
    }
}
