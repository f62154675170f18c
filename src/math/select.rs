//! Selection strategies and merge weights (api/openapi.yaml, `Strategy` and `WeightsKind`).
//!
//! Every strategy takes the entries' `seqs` (ascending, parallel to the scores or fingerprint
//! rows) and returns indices into `seqs` **in selection order**, which the merge rules depend on.
//! When n <= k every entry is selected, still in the strategy's own order.

use super::rng::Rng;
use super::MathError;

fn check_k(k: usize) -> Result<(), MathError> {
    if k == 0 {
        return Err(MathError::InvalidParameter {
            name: "k",
            value: "0".into(),
            expected: "k must be at least 1",
        });
    }
    Ok(())
}

/// The k highest scores, highest first; equal scores put the larger seq first.
pub fn top_leverage(seqs: &[u64], scores: &[f64], k: usize) -> Result<Vec<usize>, MathError> {
    check_k(k)?;
    if scores.len() != seqs.len() {
        return Err(MathError::LengthMismatch {
            what: "leverage scores (one per entry)",
            expected: seqs.len(),
            actual: scores.len(),
        });
    }
    if let Some(index) = scores.iter().position(|s| !s.is_finite()) {
        return Err(MathError::NonFinite {
            what: "leverage scores",
            index,
        });
    }
    let mut idx: Vec<usize> = (0..seqs.len()).collect();
    // One comparator keeps the order rule in one place; selecting the k best first makes this
    // O(n + k log k) instead of a full O(n log n) sort (it runs on every leverage query).
    let order = |a: &usize, b: &usize| {
        scores[*b]
            .total_cmp(&scores[*a])
            .then_with(|| seqs[*b].cmp(&seqs[*a]))
    };
    if k < idx.len() {
        idx.select_nth_unstable_by(k, order);
        idx.truncate(k);
    }
    idx.sort_unstable_by(order);
    Ok(idx)
}

/// The k largest seqs, newest first.
pub fn recent(seqs: &[u64], k: usize) -> Result<Vec<usize>, MathError> {
    check_k(k)?;
    let mut idx: Vec<usize> = (0..seqs.len()).collect();
    idx.sort_unstable_by(|&a, &b| seqs[b].cmp(&seqs[a]));
    idx.truncate(k);
    Ok(idx)
}

/// k distinct entries drawn with [`Rng::new`]`(seed)`: a partial Fisher–Yates shuffle of the
/// indices 0..n (step j swaps position j with j + below(n - j)), keeping the first k. The same
/// seed over the same entries always gives the same answer, in the order drawn.
pub fn random(seqs: &[u64], k: usize, seed: u64) -> Result<Vec<usize>, MathError> {
    check_k(k)?;
    let n = seqs.len();
    let k = k.min(n);
    let mut rng = Rng::new(seed);
    let mut idx: Vec<usize> = (0..n).collect();
    for j in 0..k {
        let pick = j + rng.below((n - j) as u64) as usize;
        idx.swap(j, pick);
    }
    idx.truncate(k);
    Ok(idx)
}

/// k-means++ seeding (Arthur and Vassilvitskii 2007) over the fingerprint rows of `z`
/// (row-major, n x d), with [`Rng::new`]`(seed)`: the first centre uniformly, each next one with
/// probability proportional to its squared distance to the nearest chosen centre (f64). When
/// every unchosen row is at distance 0 the next one is drawn uniformly among the unchosen.
pub fn kmeans_pp(
    z: &[f32],
    d: usize,
    seqs: &[u64],
    k: usize,
    seed: u64,
) -> Result<Vec<usize>, MathError> {
    check_k(k)?;
    let n = seqs.len();
    if d == 0 || z.len() != n * d {
        return Err(MathError::LengthMismatch {
            what: "fingerprint block for kmeans++ (one row of d values per entry)",
            expected: n * d,
            actual: z.len(),
        });
    }
    if let Some(index) = z.iter().position(|x| !x.is_finite()) {
        return Err(MathError::NonFinite {
            what: "fingerprint block",
            index,
        });
    }
    let k = k.min(n);
    let mut rng = Rng::new(seed);
    let mut chosen = vec![false; n];
    let mut order = Vec::with_capacity(k);
    let mut dist2 = vec![f64::INFINITY; n];
    let row = |i: usize| &z[i * d..(i + 1) * d];
    while order.len() < k {
        let total: f64 = (0..n).filter(|&i| !chosen[i]).map(|i| dist2[i]).sum();
        let pick = if order.is_empty() || !(total > 0.0 && total.is_finite()) {
            // Uniform among the unchosen (also the first pick).
            let unchosen: Vec<usize> = (0..n).filter(|&i| !chosen[i]).collect();
            unchosen[rng.below(unchosen.len() as u64) as usize]
        } else {
            let target = rng.next_f64() * total;
            let mut acc = 0.0;
            let mut pick = None;
            let mut last_positive = None;
            for i in (0..n).filter(|&i| !chosen[i] && dist2[i] > 0.0) {
                acc += dist2[i];
                last_positive = Some(i);
                if acc > target {
                    pick = Some(i);
                    break;
                }
            }
            // Rounding can leave `acc` a hair below `target` at the end of the scan; the last
            // row with positive weight is then the right pick. `total > 0` guarantees one exists.
            match pick.or(last_positive) {
                Some(i) => i,
                None => return Err(MathError::Protocol("kmeans++ found no candidate")),
            }
        };
        chosen[pick] = true;
        order.push(pick);
        dist2[pick] = 0.0;
        let c = row(pick);
        for i in 0..n {
            if chosen[i] {
                continue;
            }
            let d2: f64 = row(i)
                .iter()
                .zip(c)
                .map(|(&a, &b)| {
                    let t = a as f64 - b as f64;
                    t * t
                })
                .sum();
            if d2 < dist2[i] {
                dist2[i] = d2;
            }
        }
    }
    Ok(order)
}

/// w_i = s_i / sum s over the selected scores (the paper); uniform if the sum is 0.
///
/// Each w_i is rounded to [`WEIGHT_BITS`] significant bits and the weights are then scaled to
/// sum to 1. Servers whose leverage engines reached the same scores by different paths
/// (incremental updates, a rebuild) agree on them to about 1e-15 but not bit for bit; rounded,
/// their weights are the same bits (unless a weight falls within that noise of a rounding
/// boundary: about 2^-12 per weight), and so are their merges.
pub fn leverage_weights(scores_of_selected: &[f64]) -> Vec<f64> {
    let total: f64 = scores_of_selected.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return uniform_weights(scores_of_selected.len());
    }
    let rounded: Vec<f64> = scores_of_selected
        .iter()
        .map(|s| round_to_bits(s / total, WEIGHT_BITS))
        .collect();
    let sum: f64 = rounded.iter().sum();
    rounded.iter().map(|w| w / sum).collect()
}

/// Significant bits kept of a leverage weight: 1e-12 relative, far below what a merge of f32
/// or narrower tensors can show, far above the last-bit noise of the scores.
pub const WEIGHT_BITS: u32 = 40;

/// `x` (finite, >= 0) rounded to `bits` significant bits, to nearest (ties away from 0).
fn round_to_bits(x: f64, bits: u32) -> f64 {
    let drop = 52 - bits;
    let half = 1u64 << (drop - 1);
    f64::from_bits((x.to_bits() + half) & !((1u64 << drop) - 1))
}

/// 1/k each.
pub fn uniform_weights(k: usize) -> Vec<f64> {
    vec![1.0 / k as f64; k]
}

/// Client-given weights scaled to sum to 1.
pub fn normalize_weights(w: &[f64]) -> Result<Vec<f64>, MathError> {
    if let Some(index) = w.iter().position(|x| !x.is_finite()) {
        return Err(MathError::NonFinite {
            what: "weights",
            index,
        });
    }
    if let Some(x) = w.iter().find(|x| **x < 0.0) {
        return Err(MathError::InvalidParameter {
            name: "weights",
            value: x.to_string(),
            expected: "weights must be >= 0 (they are normalised to sum to 1)",
        });
    }
    let total: f64 = w.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return Err(MathError::InvalidParameter {
            name: "weights",
            value: format!("{w:?}"),
            expected: "at least one weight must be > 0 and their sum finite",
        });
    }
    Ok(w.iter().map(|x| x / total).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worked_example_leverage_top_3_and_weights() {
        // The scores of `leverage::tests::worked_example` (rows), seqs 1..5.
        let seqs = [1, 2, 3, 4, 5];
        let s = [2.285206, 1.449733, 2.032392, 1.143591, 2.840213];
        let sel = top_leverage(&seqs, &s, 3).unwrap();
        assert_eq!(sel.iter().map(|&i| seqs[i]).collect::<Vec<_>>(), [5, 1, 3]);
        let w = leverage_weights(&sel.iter().map(|&i| s[i]).collect::<Vec<_>>());
        for (g, want) in w.iter().zip([0.396799, 0.319260, 0.283940]) {
            assert!((g - want).abs() < 1e-6, "{w:?}");
        }
    }

    /// Scores that differ in their last bits give the same weights, bit for bit.
    #[test]
    fn leverage_weights_do_not_carry_the_last_bits_of_the_scores() {
        let s: [f64; 3] = [2.840213, 2.285206, 2.032392];
        let nudged: Vec<f64> = s.iter().map(|x| f64::from_bits(x.to_bits() + 3)).collect();
        let (w, v) = (leverage_weights(&s), leverage_weights(&nudged));
        assert_eq!(w, v);
        for (g, x) in w.iter().zip(s) {
            let want = x / s.iter().sum::<f64>();
            assert!((g - want).abs() <= 2e-12 * want, "{g} vs {want}");
        }
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert_eq!(round_to_bits(1.0 + 2f64.powi(-45), 40), 1.0);
        assert_eq!(
            round_to_bits(1.0 + 2f64.powi(-41), 40),
            1.0 + 2f64.powi(-40)
        );
    }

    #[test]
    fn ties_in_score_put_larger_seq_first_and_small_n_selects_all() {
        let seqs = [3, 7, 9, 12];
        let s = [1.0, 2.0, 1.0, 2.0];
        assert_eq!(top_leverage(&seqs, &s, 3).unwrap(), [3, 1, 2]);
        assert_eq!(top_leverage(&seqs, &s, 10).unwrap(), [3, 1, 2, 0]);
        assert_eq!(recent(&seqs, 2).unwrap(), [3, 2]);
        assert_eq!(recent(&seqs, 9).unwrap(), [3, 2, 1, 0]);
        assert!(top_leverage(&seqs, &s, 0).is_err());
        assert!(recent(&seqs, 0).is_err());
        assert!(random(&seqs, 0, 1).is_err());
        assert!(top_leverage(&seqs, &s[..3], 2).is_err());
    }

    #[test]
    fn random_is_distinct_reproducible_and_roughly_uniform() {
        let seqs: Vec<u64> = (1..=20).collect();
        let mut hits = [0u32; 20];
        for seed in 0..2000 {
            let a = random(&seqs, 5, seed).unwrap();
            assert_eq!(a, random(&seqs, 5, seed).unwrap());
            let mut sorted = a.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), 5);
            for i in a {
                hits[i] += 1;
            }
        }
        // Each index expected 500 times (sd ~19).
        assert!(
            hits.iter().all(|&h| (h as i64 - 500).abs() < 100),
            "{hits:?}"
        );
        let all = random(&seqs[..4], 9, 3).unwrap();
        let mut s = all.clone();
        s.sort();
        assert_eq!(s, [0, 1, 2, 3]);
    }

    #[test]
    fn kmeans_pp_picks_distinct_far_apart_points() {
        // Three tight, far-apart clusters of 4 points: k = 3 picks one from each, essentially
        // always (the probability of a second pick in the same cluster is ~1e-8).
        let mut z = Vec::new();
        for c in 0..3 {
            for j in 0..4 {
                z.extend_from_slice(&[c as f32 * 100.0 + j as f32 * 0.01, -(c as f32) * 50.0]);
            }
        }
        let seqs: Vec<u64> = (1..=12).collect();
        for seed in 0..50 {
            let sel = kmeans_pp(&z, 2, &seqs, 3, seed).unwrap();
            let mut clusters: Vec<usize> = sel.iter().map(|i| i / 4).collect();
            clusters.sort();
            assert_eq!(clusters, [0, 1, 2], "seed {seed}: {sel:?}");
            assert_eq!(sel, kmeans_pp(&z, 2, &seqs, 3, seed).unwrap());
        }
        // Duplicated points: after both distinct ones are chosen all distances are 0, and the
        // remaining picks are uniform among the unchosen, still distinct.
        let dup = [1.0f32, 1.0, 1.0, 2.0];
        let sel = kmeans_pp(&dup, 1, &[1, 2, 3, 4], 4, 7).unwrap();
        let mut s = sel.clone();
        s.sort();
        assert_eq!(s, [0, 1, 2, 3]);
        assert!(kmeans_pp(&dup, 1, &[1, 2, 3], 2, 7).is_err());
    }

    #[test]
    fn weights_normalise_and_reject_bad_input() {
        assert_eq!(uniform_weights(4), [0.25; 4]);
        assert_eq!(leverage_weights(&[0.0, 0.0]), [0.5, 0.5]);
        assert_eq!(normalize_weights(&[1.0, 3.0]).unwrap(), [0.25, 0.75]);
        assert!(normalize_weights(&[1.0, -1.0]).is_err());
        assert!(normalize_weights(&[0.0, 0.0]).is_err());
        assert!(normalize_weights(&[f64::NAN, 1.0]).is_err());
    }
}
