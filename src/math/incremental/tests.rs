//! The engine against [`exact_scores`] after every operation of random insert/delete
//! sequences, its forced paths (wide drift, near-singular deletes, caught drift), and the dots.

use super::dots::dot_rows_body;
use super::*;
use crate::math::leverage::exact_scores;

fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
    assert!(
        (got - want).abs() <= tol * want.abs(),
        "{what}: got {got}, want {want} (rel {:e})",
        (got - want).abs() / want.abs()
    );
}

#[test]
fn the_passes_over_every_core_give_the_bits_of_one() {
    let mut r = Rng::new(11);
    let d = 1024;
    // Past the threshold, with a row count no core count divides evenly.
    let n = super::dots::PARALLEL_VALUES / d * 3 + 7;
    let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
    let rows = rows_of(&z, d);
    let u: Vec<f64> = (0..d).map(|_| r.normal()).collect();
    let v: Vec<f64> = (0..d).map(|_| r.normal()).collect();
    let (mut a, mut b, mut pa, mut pb) = (vec![0.0; n], vec![0.0; n], vec![1.0; n], vec![1.0; n]);
    dot_rows2(&rows, &u, &v, &mut a, &mut b);
    dot_rows2_par(&rows, &u, &v, &mut pa, &mut pb);
    // Rows on both sides of the kernels' blocks of 256 are each their own row's dots.
    for i in [0, 255, 256, 257, 511, 512, n - 1] {
        for (w, got) in [(&u, a[i]), (&v, b[i])] {
            let terms = (0..d).map(|j| z[i * d + j] as f64 * w[j]);
            let want: f64 = terms.clone().sum();
            let scale: f64 = terms.map(f64::abs).sum();
            assert!((got - want).abs() <= 1e-14 * scale, "row {i}");
        }
    }
    assert!(a.iter().zip(&pa).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(b.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()));
    let (mut one, mut par) = (vec![0.0; n], vec![1.0; n]);
    dot_rows(&rows, &u, &mut one);
    dot_rows_par(&rows, &u, &mut par);
    assert!(one
        .iter()
        .zip(&par)
        .all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn dot_rows_matches_a_plain_f64_sum_on_both_cpu_paths() {
    let mut r = Rng::new(3);
    for d in [1, 7, 16, 37, 64] {
        let n = 5;
        let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
        let u: Vec<f64> = (0..d).map(|_| r.normal()).collect();
        let v: Vec<f64> = (0..d).map(|_| r.normal()).collect();
        let want =
            |w: &[f64], i: usize| -> f64 { (0..d).map(|j| z[i * d + j] as f64 * w[j]).sum() };
        let (mut a, mut a2, mut b2, mut g) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let rows = rows_of(&z, d);
        dot_rows(&rows, &u, &mut a);
        dot_rows2(&rows, &u, &v, &mut a2, &mut b2);
        dot_rows_body::<false>(&rows, &u, &mut g);
        for i in 0..n {
            let scale: f64 = (0..d).map(|j| (z[i * d + j] as f64 * u[j]).abs()).sum();
            for got in [a[i], a2[i], g[i]] {
                assert!((got - want(&u, i)).abs() <= 1e-14 * scale, "d={d}");
            }
            let scale_v: f64 = (0..d).map(|j| (z[i * d + j] as f64 * v[j]).abs()).sum();
            assert!((b2[i] - want(&v, i)).abs() <= 1e-14 * scale_v);
        }
    }
}

#[test]
fn dot_rows4_matches_a_plain_f64_sum_on_both_cpu_paths_and_every_core() {
    let mut r = Rng::new(5);
    for (d, n) in [(1, 3), (7, 5), (64, 4), (1027, 9)] {
        let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
        let vs: Vec<Vec<f64>> = (0..8)
            .map(|_| (0..d).map(|_| r.normal()).collect())
            .collect();
        let refs: [&[f64]; 4] = std::array::from_fn(|k| vs[k].as_slice());
        let rows = rows_of(&z, d);
        let (mut fast, mut base) = (vec![[0.0; 4]; n], vec![[0.0; 4]; n]);
        dot_rows4(&rows, &refs, &mut fast);
        super::dots::dot_rows_k_body::<4, false>(&rows, &refs, &mut base);
        for i in 0..n {
            for k in 0..4 {
                let terms = (0..d).map(|j| z[i * d + j] as f64 * vs[k][j]);
                let want: f64 = terms.clone().sum();
                let scale: f64 = terms.map(f64::abs).sum();
                for got in [fast[i][k], base[i][k]] {
                    assert!((got - want).abs() <= 1e-14 * scale, "d={d} i={i} k={k}");
                }
            }
        }
    }
    let d = 1024;
    let n = super::dots::PARALLEL_VALUES / d * 3 + 7;
    let z: Vec<f32> = (0..n * d).map(|_| r.normal() as f32).collect();
    let rows = rows_of(&z, d);
    let vs: Vec<Vec<f64>> = (0..8)
        .map(|_| (0..d).map(|_| r.normal()).collect())
        .collect();
    let refs: [&[f64]; 4] = std::array::from_fn(|k| vs[k].as_slice());
    let (mut one, mut par) = (vec![[0.0; 4]; n], vec![[1.0; 4]; n]);
    dot_rows4(&rows, &refs, &mut one);
    dot_rows4_par(&rows, &refs, &mut par);
    let bits = |x: &[[f64; 4]]| x.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one), bits(&par));
}

#[test]
fn best_k_orders_like_top_leverage_and_bottom_reverses_it() {
    let key = [1.0, 3.0, 3.0, 0.5, 2.0, 3.0];
    let all: Vec<usize> = (0..key.len()).collect();
    let seqs: Vec<u64> = (0..key.len() as u64).map(|i| 10 + 3 * i).collect();
    let everything = crate::math::select::top_leverage(&seqs, &key, key.len()).unwrap();
    for k in 1..=key.len() + 1 {
        let want = crate::math::select::top_leverage(&seqs, &key, k).unwrap();
        assert_eq!(best_k(&all, &key, k), want, "k={k}");
        let reversed: Vec<usize> = everything.iter().rev().take(k).copied().collect();
        assert_eq!(End::Bottom.best(&all, &key, k), reversed, "bottom k={k}");
    }
}

/// Random fingerprints, some scaled up so that deleting them is a large, high-leverage
/// downdate, and some exact duplicates (ties at the cut).
fn random_row(r: &mut Rng, d: usize, step: usize) -> Vec<f32> {
    let scale = if step % 7 == 3 { 8.0 } else { 1.0 };
    (0..d).map(|_| (r.normal() * scale) as f32 + 0.2).collect()
}

fn check_against_exact(
    e: &mut Incremental,
    z: &[Row],
    n: usize,
    d: usize,
    k: usize,
    tol: f64,
    what: &str,
) {
    let want = exact_scores(&flatten(z), n, d, e.params()).unwrap();
    let seqs: Vec<u64> = (0..n as u64).collect();
    let want_top = crate::math::select::top_leverage(&seqs, &want, k).unwrap();
    let got_top = e.top(z, n, k).unwrap();
    assert_eq!(got_top.len(), want_top.len(), "{what}");
    for (&(i, s), &w) in got_top.iter().zip(&want_top) {
        // Near-ties may legitimately swap within the tolerance; the scores must still agree.
        if i != w {
            assert_close(want[i], want[w], 1e-9, &format!("{what}: order near a tie"));
        }
        assert_close(s, want[i], tol, &format!("{what}: top score of row {i}"));
    }
    // The eviction choice: the lowest, never the newest row, lowest first (equal scores:
    // earlier row first), exactly as reversing the selection order of every row.
    let newest = n - 1;
    let want_bottom: Vec<usize> = crate::math::select::top_leverage(&seqs, &want, n)
        .unwrap()
        .into_iter()
        .rev()
        .filter(|&i| i != newest)
        .take(2)
        .collect();
    let got_bottom = e.bottom(z, n, 2, &|i| i == newest).unwrap();
    assert_eq!(got_bottom.len(), want_bottom.len(), "{what}");
    for (&(i, s), &w) in got_bottom.iter().zip(&want_bottom) {
        if i != w {
            assert_close(
                want[i],
                want[w],
                1e-9,
                &format!("{what}: bottom near a tie"),
            );
        }
        assert_close(s, want[i], tol, &format!("{what}: bottom score of row {i}"));
    }
    if e.params().normalization == Normalization::TopK {
        // top_k keeps every score current: compare them all without a rebuild.
        let rebuilds = e.stats().rebuilds;
        let all = e.scores(z, n).unwrap();
        assert_eq!(e.stats().rebuilds, rebuilds);
        for i in 0..n {
            assert_close(all[i], want[i], tol, &format!("{what}: score {i}"));
        }
    }
}

fn run_sequence(
    norm: Normalization,
    seed: u64,
    d: usize,
    steps: usize,
    tuning: Tuning,
) -> EngineStats {
    run_with_refreshes(norm, seed, d, steps, tuning, None)
}

/// [`run_sequence`], with refreshes handed out and taken in `delay` operations later (None:
/// the engine refreshes inline), as a codebook's thread does.
fn run_with_refreshes(
    norm: Normalization,
    seed: u64,
    d: usize,
    steps: usize,
    tuning: Tuning,
    delay: Option<usize>,
) -> EngineStats {
    let mut r = Rng::new(seed);
    let params = LeverageParams {
        lambda: 1e-2,
        normalization: norm,
        center: false,
        top_k: 3,
    };
    let mut z: Vec<Row> = Vec::new();
    for step in 0..3 {
        z.push(random_row(&mut r, d, step).into());
    }
    let mut n = 3;
    let mut e = Incremental::new(&z, n, d, &params, tuning).unwrap();
    let mut out: Option<(RefreshJob, usize)> = None;
    for step in 0..steps {
        let delete = n > 4 && r.below(3) == 0;
        if delete {
            // Half the deletes take the current best row: the largest downdates.
            let i = if r.below(2) == 0 {
                e.top(&z, n, 1).unwrap()[0].0
            } else {
                r.below(n as u64) as usize
            };
            let row = z.remove(i);
            n -= 1;
            e.remove(&z, n, i, &row).unwrap();
        } else {
            let row = if step % 11 == 5 {
                z[0].to_vec()
            } else {
                random_row(&mut r, d, step)
            };
            z.push(row.into());
            n += 1;
            e.insert(&z, n).unwrap();
        }
        if let Some(delay) = delay {
            match out.take() {
                Some((job, at)) if step >= at + delay => {
                    // The replay leaves P agreeing with the kept values: no spot check fails.
                    let rebuilds = e.stats().rebuilds;
                    e.finish_refresh(job.run(), &z, n).unwrap();
                    assert_eq!(e.stats().rebuilds, rebuilds, "seed {seed} step {step}");
                }
                Some(held) => out = Some(held),
                None => out = e.start_refresh().map(|job| (job, step)),
            }
        }
        let what = format!("{norm:?} seed {seed} step {step} n {n}");
        check_against_exact(&mut e, &z, n, d, 3, 1e-9, &what);
    }
    e.stats()
}

#[test]
fn random_insert_delete_sequences_match_exact_scores_after_every_operation() {
    for norm in [Normalization::TopK, Normalization::Rows] {
        for (seed, d) in [(1, 5), (2, 12), (3, 24)] {
            run_sequence(norm, seed, d, 150, Tuning::default());
        }
    }
}

#[test]
fn refreshes_computed_elsewhere_and_taken_in_later_keep_every_score_exact() {
    // A wide shift drift: with `rows` the small codebook would otherwise rebuild (and so
    // reset the refresh count) every few operations.
    let tuning = Tuning {
        refresh_every: 7,
        refresh_elsewhere: true,
        max_shift_drift: 0.6,
        ..Tuning::default()
    };
    for norm in [Normalization::TopK, Normalization::Rows] {
        for (seed, d, delay) in [(4, 6, 0), (5, 12, 3), (6, 9, 11)] {
            let stats = run_with_refreshes(norm, seed, d, 150, tuning, Some(delay));
            // 150 operations with a refresh due every 7: most are taken in from elsewhere
            // (rebuilds reset the count, and with a delay of 11 some run inline, overdue).
            assert!(stats.refreshes >= 5, "{norm:?} seed {seed}: {stats:?}");
        }
    }
}

#[test]
fn wide_shift_drift_and_rare_refreshes_still_give_exact_top_scores() {
    // Few rebuilds: the `rows` bounds are wide, many candidates, refinement does the work.
    let tuning = Tuning {
        refresh_every: 1000,
        max_shift_drift: 0.6,
        ..Tuning::default()
    };
    let stats = run_sequence(Normalization::Rows, 9, 10, 200, tuning);
    assert!(stats.rebuilds < 20, "{stats:?}");
}

#[test]
fn a_delete_of_a_row_that_holds_its_direction_alone_rebuilds() {
    // d = 3, lambda tiny: the third row is the only one along e3, so t = y^T P y ~ 1.
    let params = LeverageParams {
        lambda: 1e-9,
        normalization: Normalization::TopK,
        center: false,
        top_k: 2,
    };
    let mut z = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0];
    let mut e = Incremental::new(&rows_of(&z, 3), 4, 3, &params, Tuning::default()).unwrap();
    let before = e.stats().rebuilds;
    let row: Vec<f32> = z.drain(6..9).collect();
    e.remove(&rows_of(&z, 3), 3, 2, &row).unwrap();
    assert_eq!(e.stats().rebuilds, before + 1);
    let want = exact_scores(&z, 3, 3, &params).unwrap();
    let got = e.scores(&rows_of(&z, 3), 3).unwrap();
    for i in 0..3 {
        assert_close(got[i], want[i], 1e-9, "after near-singular delete");
    }
}

#[test]
fn drift_past_the_spot_tolerance_is_caught_and_rebuilt() {
    let params = LeverageParams {
        lambda: 1e-2,
        normalization: Normalization::TopK,
        center: false,
        top_k: 3,
    };
    let mut r = Rng::new(4);
    let d = 6;
    let mut z: Vec<f32> = (0..10 * d).map(|_| r.normal() as f32).collect();
    let tuning = Tuning {
        refresh_every: 1,
        spot_checks: 10,
        ..Tuning::default()
    };
    let mut e = Incremental::new(&rows_of(&z, d), 10, d, &params, tuning).unwrap();
    // Corrupt every kept score as drift would; the next refresh must notice.
    for m in &mut e.m1 {
        *m *= 1.0 + 1e-6;
    }
    let before = e.stats().rebuilds;
    z.extend((0..d).map(|_| r.normal() as f32));
    e.insert(&rows_of(&z, d), 11).unwrap();
    assert_eq!(e.stats().rebuilds, before + 1);
    let want = exact_scores(&z, 11, d, &params).unwrap();
    let got = e.scores(&rows_of(&z, d), 11).unwrap();
    for i in 0..11 {
        assert_close(got[i], want[i], 1e-9, "after drift rebuild");
    }
}

#[test]
fn centred_parameters_are_refused() {
    let params = LeverageParams {
        lambda: 1e-2,
        normalization: Normalization::Rows,
        center: true,
        top_k: 3,
    };
    assert!(matches!(
        Incremental::new(&rows_of(&[1.0, 2.0], 2), 1, 2, &params, Tuning::default()),
        Err(MathError::Protocol(_))
    ));
}

/// A full codebook: every insert prepares its eviction, then the lowest row (never the new
/// one) is removed, or now and then another row; refreshes are taken in between. Every score
/// against the exact ones after each operation, and most removals folded into their insert.
#[test]
fn an_insert_and_its_eviction_in_one_pass_keep_every_score_exact() {
    // At capacity 12 each insert moves the `rows` shift by 1/13, past the 5% that rebuilds at
    // the new shift: the prepared dots are of the P before it and must go unused.
    for (seed, d, cap) in [(21, 6, 30), (22, 16, 40), (23, 24, 25), (24, 6, 12)] {
        let mut r = Rng::new(seed);
        let params = LeverageParams {
            lambda: 1e-2,
            normalization: Normalization::Rows,
            center: false,
            top_k: 3,
        };
        let tuning = Tuning {
            refresh_elsewhere: true,
            ..Tuning::default()
        };
        let mut z: Vec<Row> = (0..cap).map(|s| random_row(&mut r, d, s).into()).collect();
        let mut e = Incremental::new(&z, cap, d, &params, tuning).unwrap();
        let mut out = None;
        let steps = 200;
        for step in 0..steps {
            z.push(random_row(&mut r, d, step).into());
            let n = cap + 1;
            let pinned = r.below(cap as u64) as usize;
            e.insert_preparing(&z, n, &|i| i == pinned).unwrap();
            let what = format!("seed {seed} step {step}");
            check_against_exact(&mut e, &z, n, d, 3, 1e-9, &format!("{what} inserted"));
            if step % 9 == 4 {
                out = e.start_refresh().or(out);
            }
            if step % 9 == 6 {
                if let Some(job) = out.take() {
                    e.finish_refresh(job.run(), &z, n).unwrap();
                }
            }
            let i = match step % 13 {
                0 => r.below(cap as u64) as usize,
                _ => e.bottom(&z, n, 1, &|i| i == cap || i == pinned).unwrap()[0].0,
            };
            let row = z.remove(i);
            e.remove(&z, cap, i, &row).unwrap();
            check_against_exact(&mut e, &z, cap, d, 3, 1e-9, &format!("{what} removed {i}"));
            // Back at the shift of its row count: every kept score is read, none recomputed.
            assert!(e.scores_are_kept(), "{what}");
            let want = exact_scores(&flatten(&z), cap, d, &params).unwrap();
            for (j, (got, want)) in e.scores(&z, cap).unwrap().iter().zip(&want).enumerate() {
                assert_close(*got, *want, 1e-9, &format!("{what}: score {j}"));
            }
        }
        let folded = e.stats().folded;
        if cap == 12 {
            assert_eq!(folded, 0, "seed {seed}: dots of another P used");
            continue;
        }
        assert!(
            folded > steps / 2,
            "seed {seed}: {folded} of {steps} removals folded"
        );
        assert!(
            folded < steps,
            "seed {seed}: some removals must take the pass of their own"
        );
    }
}
