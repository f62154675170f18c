//! The per-row (and per-column) passes to the bit against their definition written out one
//! element at a time: a piece's sums are its products added one by one in flat order, from
//! zero, into their vector's slot, then added to the tensor's; an output element is 0 + b_r Θ0 + Σ c_ri y_i,
//! added in that order and rounded once. The kernels keep sums in registers, coefficients
//! per run of a row, and count columns on; none of that may change a bit.

use super::*;

/// The deltas (or values) of a piece as the kernels see them: F32 differences taken in f32.
fn ys(dtype: FloatDtype, x: &[f64], base: &[f64], deltas: bool) -> Vec<f64> {
    x.iter()
        .zip(base)
        .map(|(&x, &b)| match (deltas, dtype) {
            (false, _) => x,
            (true, FloatDtype::F32) => (x as f32 - b as f32) as f64,
            (true, _) => x - b,
        })
        .collect()
}

#[test]
fn row_sums_and_outputs_are_the_one_element_at_a_time_definition_to_the_bit() {
    let mut rng = Rng::new(18);
    let (r, c) = (Lines::Rows, Lines::Columns);
    for (k, lines, numel, piece) in [
        (2usize, r(1), 40usize, 7usize),
        (3, r(3), 1000, 256),
        (3, r(255), 2000, 300),
        (3, r(256), 1024, 1024),
        (4, r(257), 2570, 1000),
        (5, r(1000), 3000, 777),
        (6, r(4096), 9000, 4096),
        (2, c(1), 40, 7),
        (2, c(3), 999, 256),
        (2, c(255), 2040, 300),
        (3, c(256), 2048, 1000),
        (2, c(300), 3000, 4096),
        (2, c(5000), 10000, 777),
    ] {
        for dtype in [FloatDtype::F32, FloatDtype::F64] {
            // Spread magnitudes, so that the order of the adds shows in the sums' bits.
            let mut draw = || (rng.normal() * (2.0f64).powi((rng.below(40) as i32) - 20)) as f32;
            let xs: Vec<Vec<f64>> = (0..k)
                .map(|_| (0..numel).map(|_| draw() as f64).collect())
                .collect();
            let base: Vec<f64> = (0..numel).map(|_| draw() as f64).collect();
            let (xb, bb): (Vec<Vec<u8>>, Vec<u8>) = (
                xs.iter().map(|x| enc(dtype, x)).collect(),
                enc(dtype, &base),
            );
            let rows = lines.count(numel as u64) as usize;
            let vector = |e: usize| lines.index(e as u64) as usize;
            let p = k * (k + 1) / 2;
            let (mut total, mut want) = (vec![0.0; rows * p], vec![0.0; rows * p]);
            let step = piece * dtype.size();
            for s in (0..numel * dtype.size()).step_by(step) {
                let end = (s + step).min(numel * dtype.size());
                let (e0, e1) = (s / dtype.size(), end / dtype.size());
                let ins: Vec<&[u8]> = xb.iter().map(|x| &x[s..end]).collect();
                let mut rg = RowGram::new(Space::Deltas, k, lines, e0 as u64);
                rg.feed(dtype, &ins, Some(&bb[s..end])).unwrap();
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

            // The output pass, on deltas (model_stock) and on values with no base.
            for deltas in [true, false] {
                let m = k + 1;
                let per_row: Vec<f64> = (0..rows * m)
                    .map(|i| {
                        if !deltas && i % m == 0 {
                            0.0
                        } else {
                            rng.normal()
                        }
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
                    let b = deltas.then_some(&bb[s..end]);
                    combine_rows(dtype, r, &ins, b, &mut out[s..end]).unwrap();
                }
                let y: Vec<Vec<f64>> = xs.iter().map(|x| ys(dtype, x, &base, deltas)).collect();
                let expect: Vec<f64> = (0..numel)
                    .map(|e| {
                        let coef = &c.per_row[vector(e) * m..][..m];
                        let mut v = 0.0;
                        if deltas {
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
                assert_eq!(bits(&got), bits(&expect), "output, deltas {deltas}, {what}");
            }
        }
    }
}
