//! Per-element merge kernels (spec §3.4) over chunks of one tensor, plus the bounded-memory
//! trimming that `ties` needs.
//!
//! The server streams a tensor in element-aligned chunks (at most 4 MiB) and calls
//! [`merge_chunk`] once per chunk with the K selected inputs for the same element range, in
//! selection order. All arithmetic is f64 (the spec allows >= f32; f64 makes F32 results
//! essentially exact before the single final round-to-nearest-even into the tensor's dtype).
//! The one exception is the `ties` difference δ = Θ_i − Θ0, which is taken in the dtype's
//! working precision as torch/mergekit do: f32 for F32, F16 and BF16 (for F16/BF16 operands
//! that is exact unless their exponents are very far apart, and then correctly rounded f32), f64
//! for F64. Trimming ranks exactly those δ, so both passes see the same numbers.
//!
//! Trimming (density < 1) keeps, per tensor and checkpoint, the floor(density * numel) largest
//! |δ|, equal magnitudes at the cut going to the lower flat index. [`TrimFinder`] finds the cut
//! without holding the tensor: |δ| is mapped to the bits of its IEEE magnitude (non-negative
//! floats order like their bit patterns), a u32 key for F32/F16/BF16 and a u64 key for F64, and
//! an exact radix select runs one pass over the tensor per 16 key bits — 2 passes (u32) or 4
//! (u64), each a 65,536-bucket histogram of the next 16 bits among the elements whose higher
//! bits equal the prefix found so far. The result, a [`TrimState`], is the threshold key and how
//! many elements *equal* to it are still to keep; it advances as the chunks are merged in order.

use super::dtype::{load_one, store_one, FloatDtype};
use super::MathError;

/// A merge rule of spec §3.4.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// The paper's rule on the weights themselves.
    SignConsistent { renormalize: bool },
    /// Weighted sum.
    Linear,
    /// TIES-merging with mergekit's semantics; needs a base.
    Ties {
        density: f64,
        scale: f64,
        renormalize: bool,
    },
}

fn check_density(density: f64) -> Result<(), MathError> {
    if !(density > 0.0 && density <= 1.0) {
        return Err(MathError::InvalidParameter {
            name: "density",
            value: density.to_string(),
            expected: "density must be in (0, 1]",
        });
    }
    Ok(())
}

/// δ = input − base in the dtype's working precision (see the module docs), and the radix key of
/// |δ|. Shared by [`TrimFinder`] and [`merge_chunk`] so both rank identical numbers.
#[inline]
fn delta_and_key(dtype: FloatDtype, x: &[u8], b: &[u8]) -> (f64, u64) {
    match dtype {
        FloatDtype::F64 => {
            let d = load_one(dtype, x) - load_one(dtype, b);
            (d, d.abs().to_bits())
        }
        _ => {
            // Every narrower dtype widens to f32 exactly.
            let d = load_one(dtype, x) as f32 - load_one(dtype, b) as f32;
            (d as f64, d.abs().to_bits() as u64)
        }
    }
}

fn key_bits(dtype: FloatDtype) -> u32 {
    if dtype == FloatDtype::F64 {
        64
    } else {
        32
    }
}

/// Which δ of one checkpoint survive trimming, consumed element by element in flat order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrimState {
    keep_all: bool,
    threshold: u64,
    equal_left: u64,
}

impl TrimState {
    /// Density 1: every δ is kept.
    pub fn keep_all() -> TrimState {
        TrimState {
            keep_all: true,
            threshold: 0,
            equal_left: 0,
        }
    }

    fn keep_none() -> TrimState {
        // Finite magnitudes never have key u64::MAX, so nothing is above or equal to it.
        TrimState {
            keep_all: false,
            threshold: u64::MAX,
            equal_left: 0,
        }
    }

    /// Decides the next element in flat order.
    #[inline]
    fn keep(&mut self, key: u64) -> bool {
        if self.keep_all || key > self.threshold {
            return true;
        }
        if key == self.threshold && self.equal_left > 0 {
            self.equal_left -= 1;
            return true;
        }
        false
    }
}

/// Exact multi-pass radix select of the trimming cut for one checkpoint of one tensor.
///
/// ```text
/// let mut f = TrimFinder::new(dtype, numel, density)?;
/// while f.pass_needed() {
///     for each chunk in order { f.feed(input_chunk, base_chunk)?; }
///     f.end_pass()?;
/// }
/// let state = f.finish()?;
/// ```
#[derive(Clone, Debug)]
pub struct TrimFinder {
    dtype: FloatDtype,
    numel: u64,
    key_bits: u32,
    passes_done: u32,
    /// The high `16 * passes_done` bits of the threshold key.
    prefix: u64,
    /// How many elements still to keep among those whose key starts with `prefix`.
    need: u64,
    fed: u64,
    hist: Vec<u64>,
    done: Option<TrimState>,
}

impl TrimFinder {
    /// A finder for a tensor of `numel` elements; density must be in (0, 1].
    pub fn new(dtype: FloatDtype, numel: u64, density: f64) -> Result<TrimFinder, MathError> {
        check_density(density)?;
        // floor(density * numel), never above numel even if the product rounds up.
        let keep = ((density * numel as f64).floor() as u64).min(numel);
        let done = if keep == numel {
            Some(TrimState::keep_all())
        } else if keep == 0 {
            Some(TrimState::keep_none())
        } else {
            None
        };
        Ok(TrimFinder {
            dtype,
            numel,
            key_bits: key_bits(dtype),
            passes_done: 0,
            prefix: 0,
            need: keep,
            fed: 0,
            hist: if done.is_some() {
                Vec::new()
            } else {
                vec![0; 1 << 16]
            },
            done,
        })
    }

    /// Whether another pass over the tensor is needed.
    pub fn pass_needed(&self) -> bool {
        self.done.is_none()
    }

    /// One chunk of this checkpoint and the matching chunk of the base, chunks in order.
    pub fn feed(&mut self, input: &[u8], base: &[u8]) -> Result<(), MathError> {
        if self.done.is_some() {
            return Err(MathError::Protocol(
                "TrimFinder::feed called when no pass is needed",
            ));
        }
        let size = self.dtype.size();
        if input.len() != base.len() || input.len() % size != 0 {
            return Err(MathError::LengthMismatch {
                what: "ties trim chunk (input and base bytes, element-aligned)",
                expected: base.len(),
                actual: input.len(),
            });
        }
        let high_shift = self.key_bits - 16 * self.passes_done;
        let low_shift = high_shift - 16;
        for (x, b) in input.chunks_exact(size).zip(base.chunks_exact(size)) {
            let (_, key) = delta_and_key(self.dtype, x, b);
            // `checked_shr` makes the first pass (shift by the full width) match everything.
            if key.checked_shr(high_shift).unwrap_or(0) == self.prefix {
                self.hist[((key >> low_shift) & 0xFFFF) as usize] += 1;
            }
        }
        self.fed += (input.len() / size) as u64;
        Ok(())
    }

    /// Ends a pass over the whole tensor and narrows the threshold by 16 bits.
    pub fn end_pass(&mut self) -> Result<(), MathError> {
        if self.done.is_some() {
            return Err(MathError::Protocol(
                "TrimFinder::end_pass called when no pass is needed",
            ));
        }
        if self.fed != self.numel {
            return Err(MathError::Protocol(
                "TrimFinder pass did not see exactly numel elements",
            ));
        }
        // Largest bucket first: the cut is in the bucket where the running count reaches `need`.
        let mut above = 0u64;
        let mut found = None;
        for bucket in (0..self.hist.len()).rev() {
            let count = self.hist[bucket];
            if above + count >= self.need {
                found = Some(bucket as u64);
                break;
            }
            above += count;
        }
        let bucket = found.ok_or(MathError::Protocol(
            "TrimFinder: the tensor changed between passes",
        ))?;
        self.need -= above;
        self.prefix = (self.prefix << 16) | bucket;
        self.passes_done += 1;
        self.fed = 0;
        self.hist.iter_mut().for_each(|h| *h = 0);
        if 16 * self.passes_done == self.key_bits {
            self.done = Some(TrimState {
                keep_all: false,
                threshold: self.prefix,
                equal_left: self.need,
            });
            self.hist = Vec::new();
        }
        Ok(())
    }

    /// The trim state, once no pass is needed.
    pub fn finish(self) -> Result<TrimState, MathError> {
        self.done.ok_or(MathError::Protocol(
            "TrimFinder::finish called before all passes were made",
        ))
    }
}

fn class(v: f64) -> i8 {
    if v > 0.0 {
        1
    } else if v < 0.0 {
        -1
    } else {
        // ±0 (and NaN, which uploads reject) count as zero.
        0
    }
}

/// Merges one chunk: `inputs` (selection order, equal lengths, element-aligned) with `weights`
/// into `out`. `base` is needed by `ties`; `trims` (one per input, advanced by this call) is
/// needed by `ties` with density < 1 and must be fed the chunks of a tensor in order.
pub fn merge_chunk(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    trims: Option<&mut [TrimState]>,
    out: &mut [u8],
) -> Result<(), MathError> {
    let k = inputs.len();
    if k == 0 {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: "0 checkpoints".into(),
            expected: "a merge needs at least one selected checkpoint",
        });
    }
    if weights.len() != k {
        return Err(MathError::LengthMismatch {
            what: "merge weights (one per selected checkpoint)",
            expected: k,
            actual: weights.len(),
        });
    }
    if let Some(index) = weights.iter().position(|w| !w.is_finite()) {
        return Err(MathError::NonFinite {
            what: "merge weights",
            index,
        });
    }
    let size = dtype.size();
    if out.len() % size != 0 {
        return Err(MathError::LengthMismatch {
            what: "output chunk bytes (a whole number of elements)",
            expected: out.len() - out.len() % size,
            actual: out.len(),
        });
    }
    for input in inputs.iter().chain(base.iter()) {
        if input.len() != out.len() {
            return Err(MathError::LengthMismatch {
                what: "merge input chunk bytes (every input, base and output alike)",
                expected: out.len(),
                actual: input.len(),
            });
        }
    }
    let mut vals = vec![0.0f64; k];
    let numel = out.len() / size;
    match *method {
        Method::SignConsistent { renormalize } => {
            blocked(dtype, inputs, numel, out, |xs, n, merged| {
                sign_consistent_block(xs, n, weights, renormalize, merged)
            })?;
        }
        Method::Linear => {
            blocked(dtype, inputs, numel, out, |xs, n, merged| {
                linear_block(xs, n, weights, merged)
            })?;
        }
        Method::Ties {
            density,
            scale,
            renormalize,
        } => {
            check_density(density)?;
            if !scale.is_finite() {
                return Err(MathError::InvalidParameter {
                    name: "scale",
                    value: scale.to_string(),
                    expected: "scale must be a finite number (default 1.0)",
                });
            }
            let base = base.ok_or(MathError::MissingBase)?;
            let mut keep_all_states;
            let trims: &mut [TrimState] = match trims {
                Some(t) => t,
                None if density >= 1.0 => {
                    keep_all_states = vec![TrimState::keep_all(); k];
                    &mut keep_all_states
                }
                None => {
                    return Err(MathError::Protocol(
                        "ties with density < 1 needs one TrimState per input (from TrimFinder)",
                    ))
                }
            };
            if trims.len() != k {
                return Err(MathError::LengthMismatch {
                    what: "trim states (one per selected checkpoint)",
                    expected: k,
                    actual: trims.len(),
                });
            }
            let mut kept = vec![false; k];
            for e in 0..numel {
                let r = e * size..(e + 1) * size;
                let b = &base[r.clone()];
                let mut elected_sum = 0.0;
                for i in 0..k {
                    let (d, key) = delta_and_key(dtype, &inputs[i][r.clone()], b);
                    vals[i] = d;
                    // Every state must see every element, kept or not, to stay in step.
                    kept[i] = trims[i].keep(key);
                    if kept[i] {
                        elected_sum += weights[i] * d;
                    }
                }
                // An exact zero sum elects +.
                let elected: i8 = if elected_sum >= 0.0 { 1 } else { -1 };
                let (mut mixed, mut kept_w, mut any) = (0.0, 0.0, false);
                for i in 0..k {
                    if kept[i] && class(vals[i]) == elected {
                        mixed += weights[i] * vals[i];
                        kept_w += weights[i];
                        any = true;
                    }
                }
                if !any {
                    // Nothing survives: Θ0 exactly, bit for bit (−0.0 included).
                    out[r.clone()].copy_from_slice(b);
                    continue;
                }
                if renormalize && kept_w != 0.0 {
                    mixed /= kept_w;
                }
                let merged = load_one(dtype, b) + scale * mixed;
                store_one(dtype, merged, &mut out[r]);
            }
        }
    }
    Ok(())
}

/// Elements per block of the blocked kernels: K blocks of f64 stay in L1/L2 cache.
const BLOCK: usize = 1024;

/// Runs `kernel` over the chunk in blocks: each input's block is decoded to f64 once (the dtype
/// dispatch is per block, not per element), the kernel fills `merged`, which is encoded once.
fn blocked(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    numel: usize,
    out: &mut [u8],
    mut kernel: impl FnMut(&[Vec<f64>], usize, &mut [f64]),
) -> Result<(), MathError> {
    let size = dtype.size();
    let mut xs = vec![vec![0.0f64; BLOCK]; inputs.len()];
    let mut merged = vec![0.0f64; BLOCK];
    let mut start = 0;
    while start < numel {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        for (x, input) in xs.iter_mut().zip(inputs) {
            super::dtype::load(dtype, &input[bytes.clone()], &mut x[..n])?;
        }
        kernel(&xs, n, &mut merged[..n]);
        super::dtype::store(dtype, &merged[..n], &mut out[bytes])?;
        start += n;
    }
    Ok(())
}

/// True when every input holds the same bits at `e` (decoding to f64 is injective on the
/// finite values uploads allow, −0.0 included, so comparing f64 bits compares the inputs).
#[inline]
fn identical_at(xs: &[Vec<f64>], e: usize) -> bool {
    let first = xs[0][e].to_bits();
    xs[1..].iter().all(|x| x[e].to_bits() == first)
}

fn sign_consistent_block(
    xs: &[Vec<f64>],
    n: usize,
    weights: &[f64],
    renormalize: bool,
    merged: &mut [f64],
) {
    // Laid out for the vectoriser: every loop runs over the elements of the block with the
    // checkpoint index outside, and nothing in it branches on the data (real weights have near
    // random signs; a mispredicted branch per input per element would cost more than the maths).
    let k = xs.len() as f64;
    let mut pos = [0.0f64; BLOCK];
    let mut neg = [0.0f64; BLOCK];
    // Selection-order index of the first positive / negative / zero input, k if none.
    let mut first_pos = [k; BLOCK];
    let mut first_neg = [k; BLOCK];
    let mut first_zero = [k; BLOCK];
    let (pos, neg) = (&mut pos[..n], &mut neg[..n]);
    let (first_pos, first_neg, first_zero) = (
        &mut first_pos[..n],
        &mut first_neg[..n],
        &mut first_zero[..n],
    );
    for (i, x) in xs.iter().enumerate().rev() {
        let fi = i as f64;
        // Slices of length n: the bounds checks go, and the loop vectorises. Conditions become
        // 0/1 factors (LLVM otherwise emits a branch for some of these selects).
        let x = &x[..n];
        for e in 0..n {
            let v = x[e];
            let p = (v > 0.0) as u8 as f64;
            let q = (v < 0.0) as u8 as f64;
            let z = 1.0 - p - q;
            pos[e] += p;
            neg[e] += q;
            first_pos[e] += p * (fi - first_pos[e]);
            first_neg[e] += q * (fi - first_neg[e]);
            first_zero[e] += z * (fi - first_zero[e]);
        }
    }
    // The majority sign has the largest count; among equal counts the one whose first
    // checkpoint comes first in selection order (the spec's tie rule) — one comparison key:
    // count·(k+1) + (k − first).
    let mut maj = [0.0f64; BLOCK];
    let maj = &mut maj[..n];
    for e in 0..n {
        let kp = pos[e] * (k + 1.0) + (k - first_pos[e]);
        let kn = neg[e] * (k + 1.0) + (k - first_neg[e]);
        let kz = (k - pos[e] - neg[e]) * (k + 1.0) + (k - first_zero[e]);
        let p_wins = (kp > kn) as u8 as f64;
        let best = kn + p_wins * (kp - kn);
        let s = 2.0 * p_wins - 1.0;
        let z_wins = (kz > best) as u8 as f64;
        maj[e] = (1.0 - z_wins) * s;
    }
    let mut kept_w = [0.0f64; BLOCK];
    let kept_w = &mut kept_w[..n];
    merged.fill(0.0);
    for (x, &w) in xs.iter().zip(weights) {
        let x = &x[..n];
        for e in 0..n {
            let v = x[e];
            let sign = (v > 0.0) as u8 as f64 - (v < 0.0) as u8 as f64;
            let keep = (sign == maj[e]) as u8 as f64;
            merged[e] += keep * (w * v);
            kept_w[e] += keep * w;
        }
    }
    if renormalize {
        for e in 0..n {
            merged[e] = if kept_w[e] != 0.0 {
                merged[e] / kept_w[e]
            } else {
                0.0
            };
        }
    }
    // The bit-identical rule; re-encoding a value decoded from the dtype gives back its bits.
    let first = &xs[0][..n];
    for x in &xs[1..] {
        let x = &x[..n];
        for e in 0..n {
            // Marks differing elements with NaN in a scratch copy would cost more; compare bits.
            pos[e] = if x[e].to_bits() == first[e].to_bits() {
                pos[e]
            } else {
                f64::NAN
            };
        }
    }
    for e in 0..n {
        merged[e] = if pos[e].is_nan() { merged[e] } else { first[e] };
    }
}

fn linear_block(xs: &[Vec<f64>], n: usize, weights: &[f64], merged: &mut [f64]) {
    for e in 0..n {
        if identical_at(xs, e) {
            merged[e] = xs[0][e];
            continue;
        }
        merged[e] = xs.iter().zip(weights).map(|(x, &w)| w * x[e]).sum();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::dtype::{load, store};
    use crate::math::rng::Rng;

    fn enc(dtype: FloatDtype, v: &[f64]) -> Vec<u8> {
        let mut b = vec![0u8; v.len() * dtype.size()];
        store(dtype, v, &mut b).unwrap();
        b
    }
    fn dec(dtype: FloatDtype, b: &[u8]) -> Vec<f64> {
        let mut v = vec![0.0; b.len() / dtype.size()];
        load(dtype, b, &mut v).unwrap();
        v
    }

    /// Runs a whole tensor through TrimFinder and merge_chunk in chunks of `chunk` elements.
    fn merge_tensor(
        dtype: FloatDtype,
        method: &Method,
        inputs: &[Vec<u8>],
        weights: &[f64],
        base: Option<&[u8]>,
        chunk: usize,
    ) -> Vec<u8> {
        let size = dtype.size();
        let n = inputs[0].len();
        let numel = (n / size) as u64;
        let mut trims: Option<Vec<TrimState>> = None;
        if let (Method::Ties { density, .. }, Some(base)) = (method, base) {
            let mut states = Vec::new();
            for input in inputs {
                let mut f = TrimFinder::new(dtype, numel, *density).unwrap();
                while f.pass_needed() {
                    for (x, b) in input.chunks(chunk * size).zip(base.chunks(chunk * size)) {
                        f.feed(x, b).unwrap();
                    }
                    f.end_pass().unwrap();
                }
                states.push(f.finish().unwrap());
            }
            trims = Some(states);
        }
        let mut out = vec![0u8; n];
        let mut start = 0;
        while start < n {
            let end = (start + chunk * size).min(n);
            let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[start..end]).collect();
            merge_chunk(
                dtype,
                method,
                &ins,
                weights,
                base.map(|b| &b[start..end]),
                trims.as_deref_mut(),
                &mut out[start..end],
            )
            .unwrap();
            start = end;
        }
        out
    }

    #[test]
    fn worked_examples_of_spec_3_6() {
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
        for dtype in [
            FloatDtype::F64,
            FloatDtype::F32,
            FloatDtype::F16,
            FloatDtype::BF16,
        ] {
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
        let r = merge_chunk(FloatDtype::F32, &m, &[&x], &[1.0], None, None, &mut out);
        assert_eq!(r, Err(MathError::MissingBase));
        let m = Method::Ties {
            density: 0.0,
            scale: 1.0,
            renormalize: true,
        };
        assert!(merge_chunk(FloatDtype::F32, &m, &[&x], &[1.0], Some(&x), None, &mut out).is_err());
        let m = Method::Ties {
            density: 0.5,
            scale: 1.0,
            renormalize: true,
        };
        assert!(merge_chunk(FloatDtype::F32, &m, &[&x], &[1.0], Some(&x), None, &mut out).is_err());
        assert!(merge_chunk(
            FloatDtype::F32,
            &Method::Linear,
            &[&x],
            &[],
            None,
            None,
            &mut out
        )
        .is_err());
        assert!(merge_chunk(
            FloatDtype::F32,
            &Method::Linear,
            &[&x[..2]],
            &[1.0],
            None,
            None,
            &mut out
        )
        .is_err());
        assert!(TrimFinder::new(FloatDtype::F32, 10, 1.5).is_err());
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
        for dtype in [
            FloatDtype::F64,
            FloatDtype::F32,
            FloatDtype::F16,
            FloatDtype::BF16,
        ] {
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
                let mut f = TrimFinder::new(dtype, n as u64, density).unwrap();
                let chunk = 1 + r.below(50) as usize;
                let mut passes = 0;
                while f.pass_needed() {
                    for (a, b) in x
                        .chunks(chunk * dtype.size())
                        .zip(base.chunks(chunk * dtype.size()))
                    {
                        f.feed(a, b).unwrap();
                    }
                    f.end_pass().unwrap();
                    passes += 1;
                }
                if keep > 0 && keep < n {
                    assert_eq!(passes, if dtype == FloatDtype::F64 { 4 } else { 2 });
                }
                let mut state = f.finish().unwrap();
                let decoded = dec(dtype, &x);
                let got: Vec<bool> = decoded
                    .iter()
                    .map(|v| {
                        let key = if dtype == FloatDtype::F64 {
                            v.abs().to_bits()
                        } else {
                            (v.abs() as f32).to_bits() as u64
                        };
                        state.keep(key)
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
}
