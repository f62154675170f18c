//! The trimming cuts against sorting, both ways of finding them, and the in-memory select.

#[cfg(target_arch = "x86_64")]
use super::band::compress_avx512;
use super::band::{inside_by_mask, select_desc};
use super::*;
use crate::math::merge::tests::{dec, enc, FLOATS};
use crate::math::rng::Rng;

/// Decides the next element in flat order, one at a time: the reference for [`TrimState`]'s
/// block mask.
fn keeps(state: &mut TrimState, key: u64) -> bool {
    let key = key as i64;
    if key > state.threshold {
        return true;
    }
    if key == state.threshold && state.equal_left > 0 {
        state.equal_left -= 1;
        return true;
    }
    false
}

/// Reference trimming by sorting (independent of the radix select): indices kept.
fn kept_by_sorting(mags: &[f64], keep: usize) -> Vec<bool> {
    let mut idx: Vec<usize> = (0..mags.len()).collect();
    idx.sort_by(|&a, &b| mags[b].total_cmp(&mags[a]).then(a.cmp(&b)));
    let mut kept = vec![false; mags.len()];
    for &i in &idx[..keep] {
        kept[i] = true;
    }
    kept
}

#[test]
fn trim_finder_matches_sorting_across_chunks_with_ties_at_the_cut() {
    let mut r = Rng::new(2);
    for dtype in FLOATS {
        for trial in 0..20 {
            let n = 1 + r.below(300) as usize;
            // Small integers give many equal magnitudes (ties at the cut); others are
            // continuous with a wide exponent range.
            let vals: Vec<f64> = (0..n)
                .map(|_| {
                    if trial % 2 == 0 {
                        r.below(7) as f64 - 3.0
                    } else {
                        r.normal() * 2f64.powi(r.below(20) as i32 - 10)
                    }
                })
                .collect();
            let x = enc(dtype, &vals);
            let base = enc(dtype, &vec![0.0; n]);
            let density = [0.01, 0.3, 0.5, 0.7, 0.99][trial % 5];
            let keep = (density * n as f64).floor() as usize;
            let mut f = TrimFinder::new(key_bits(dtype), n as u64, density).unwrap();
            let chunk = 1 + r.below(50) as usize;
            let mut passes = 0;
            while f.pass_needed() {
                for (a, b) in x
                    .chunks(chunk * dtype.size())
                    .zip(base.chunks(chunk * dtype.size()))
                {
                    f.feed(dtype, a, b).unwrap();
                }
                f.end_pass().unwrap();
                passes += 1;
            }
            if keep > 0 && keep < n {
                // 63 or 31 significant key bits, 11 per pass.
                assert_eq!(passes, if dtype == FloatDtype::F64 { 6 } else { 3 });
            }
            let mut state = f.finish().unwrap().state(0);
            let decoded = dec(dtype, &x);
            let got: Vec<bool> = decoded
                .iter()
                .map(|v| {
                    let key = if dtype == FloatDtype::F64 {
                        v.abs().to_bits()
                    } else {
                        (v.abs() as f32).to_bits() as u64
                    };
                    keeps(&mut state, key)
                })
                .collect();
            let mags: Vec<f64> = decoded.iter().map(|v| v.abs()).collect();
            assert_eq!(
                got,
                kept_by_sorting(&mags, keep),
                "{dtype:?} n={n} density={density}"
            );
        }
    }
}

/// Runs a [`TrimBand`] pass over `x` (base 0) cut in chunks of `chunk` elements, the chunks
/// whose values are all 0 fed as chunks equal to the base; returns the kept flags, or None
/// when the band missed the cut.
fn band_kept(
    dtype: FloatDtype,
    x: &[u8],
    chunk: usize,
    density: f64,
    sample: Option<&mut [i64]>,
) -> Option<Vec<bool>> {
    let size = dtype.size();
    let n = x.len() / size;
    let zero = vec![0u8; x.len()];
    let base = enc(dtype, &vec![0.0; n]);
    let band = match TrimBand::plan(n as u64, density, sample).unwrap() {
        TrimPlan::Cut(cut) => {
            let mut state = cut.state(0);
            let mut key = vec![];
            trim_keys(dtype, x, &base, &mut key).unwrap();
            return Some(key.iter().map(|&k| keeps(&mut state, k as u64)).collect());
        }
        TrimPlan::Band(band) => band,
    };
    let mut above = 0;
    let mut lists: Vec<(Vec<i64>, u64)> = vec![];
    for (a, b) in x.chunks(chunk * size).zip(base.chunks(chunk * size)) {
        if a == &zero[..a.len()] {
            let z = if band.holds_zero() {
                (a.len() / size) as u64
            } else {
                0
            };
            lists.push((vec![], z));
        } else {
            let mut kept = vec![];
            above += band.collect(dtype, a, b, &mut kept).unwrap();
            lists.push((kept, 0));
        }
    }
    let view: Vec<(&[i64], u64)> = lists.iter().map(|(k, z)| (&k[..], *z)).collect();
    let (cut, equal) = band.resolve(above, &view)?;
    let mut before = 0;
    let mut got = vec![];
    for ((a, b), eq) in x
        .chunks(chunk * size)
        .zip(base.chunks(chunk * size))
        .zip(equal)
    {
        let mut state = cut.state(before);
        before += eq;
        let mut key = vec![];
        trim_keys(dtype, a, b, &mut key).unwrap();
        got.extend(key.iter().map(|&k| keeps(&mut state, k as u64)));
    }
    Some(got)
}

#[test]
fn trim_band_matches_sorting_or_says_it_missed() {
    let mut r = Rng::new(3);
    let mut misses = 0;
    for dtype in FLOATS {
        for trial in 0..40 {
            let n = 1 + r.below(4000) as usize;
            // Small integers: many equal magnitudes, and runs of zeros fed as chunks equal
            // to the base; else continuous values over a wide exponent range.
            let vals: Vec<f64> = (0..n)
                .map(|i| match trial % 3 {
                    0 => r.below(7) as f64 - 3.0,
                    1 if (i / 64) % 3 == 0 => 0.0,
                    1 => r.below(5) as f64 - 2.0,
                    _ => r.normal() * 2f64.powi(r.below(20) as i32 - 10),
                })
                .collect();
            let x = enc(dtype, &vals);
            let density = [0.01, 0.3, 0.5, 0.7, 0.99][trial % 5];
            let keep = (density * n as f64).floor() as usize;
            let mags: Vec<f64> = dec(dtype, &x).iter().map(|v| v.abs()).collect();
            let want = kept_by_sorting(&mags, keep);
            let chunk = 64 * (1 + r.below(8) as usize);
            let label = format!("{dtype:?} n={n} density={density} chunk={chunk}");
            let mut all = vec![];
            trim_keys(dtype, &x, &enc(dtype, &vec![0.0; n]), &mut all).unwrap();
            // No sample: the band holds everything.
            assert_eq!(
                band_kept(dtype, &x, chunk, density, None).as_ref(),
                Some(&want),
                "{label}"
            );
            // A sample of every 5th element: representative, so the band holds the cut.
            let mut sample: Vec<i64> = all.iter().step_by(5).copied().collect();
            assert_eq!(
                band_kept(dtype, &x, chunk, density, Some(&mut sample)).as_ref(),
                Some(&want),
                "{label}"
            );
            // A sample of the smallest keys only: the band sits below the cut.
            let mut small = all.clone();
            small.sort();
            small.truncate(n / 3 + 1);
            if keep > 0 && keep < n && small.len() > 40 && small.last() < all.iter().max() {
                let got = band_kept(dtype, &x, chunk, density, Some(&mut small));
                assert!(got.is_none() || got.as_ref() == Some(&want), "{label}");
                misses += got.is_none() as usize;
            }
        }
    }
    // The unrepresentative samples do make bands that miss (and say so).
    assert!(misses >= 40, "{misses} misses");
}

/// The two ways of picking the keys inside a band agree (only one of them runs in the band
/// pass on a given CPU).
#[test]
fn band_compress_and_mask_pick_the_same_keys() {
    let mut r = Rng::new(5);
    for n in [BLOCK, BLOCK - 1, 17, 16, 1] {
        for _ in 0..20 {
            let mut key = [0i32; BLOCK];
            for k in key[..n].iter_mut() {
                *k = r.below(1000) as i32;
            }
            let (lo, hi) = (r.below(1000) as i32, r.below(1000) as i32);
            let (lo, hi) = (lo.min(hi), lo.max(hi));
            let want: Vec<i64> = key[..n]
                .iter()
                .filter(|&&k| k >= lo && k <= hi)
                .map(|&k| k as i64)
                .collect();
            let mut by_mask = vec![];
            inside_by_mask(&key, n, lo, hi, &mut by_mask);
            assert_eq!(by_mask, want);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                let mut compressed = vec![];
                // SAFETY: the CPU has AVX-512F.
                unsafe { compress_avx512(&key[..n], lo, hi, &mut compressed) };
                assert_eq!(compressed, want);
            }
        }
    }
}

#[test]
fn select_desc_matches_sorting() {
    let mut r = Rng::new(4);
    for trial in 0..50 {
        let lists: Vec<(Vec<i64>, u64)> = (0..1 + r.below(5))
            .map(|_| {
                let len = r.below(200) as usize;
                let keys = (0..len)
                    .map(|_| match trial % 3 {
                        0 => r.below(4) as i64,
                        1 => r.below(1 << 40) as i64,
                        _ => (r.below(1 << 62) | (1 << 61)) as i64,
                    })
                    .collect();
                (keys, r.below(3))
            })
            .collect();
        let mut all: Vec<i64> = lists
            .iter()
            .flat_map(|(k, z)| k.iter().copied().chain((0..*z).map(|_| 0)))
            .collect();
        all.sort_by(|a, b| b.cmp(a));
        let view: Vec<(&[i64], u64)> = lists.iter().map(|(k, z)| (&k[..], *z)).collect();
        for rank in 1..=all.len() {
            assert_eq!(
                select_desc(&view, rank as u64),
                all[rank - 1],
                "trial {trial} rank {rank}"
            );
        }
    }
}
