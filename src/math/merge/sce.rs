//! mergekit 0.1.5's SCE (`sce`: select, calculate, erase; "FuseChat: Knowledge Fusion of Chat
//! Models", arXiv 2408.07990), per tensor of n elements, from the base Θ0 and δ_i = x_i − Θ0
//! (i = 1..K, in the working precision as for the task-vector family):
//!
//! 1. Select (`select_topk` < 1): v_e, the population variance over i of δ_i at element e;
//!    of the z elements with v_e ≠ 0, the floor(select_topk · z) with the largest v_e are
//!    kept and every δ_i is zeroed elsewhere (none kept when that is 0). `select_topk` 1
//!    keeps every element, zero variances included.
//! 2. Calculate: w_i = the mean over the tensor of the selected δ_i², normalised to sum 1
//!    (each 1/K when that sum is below 1e-6, as mergekit).
//! 3. Erase: the elected sign at e is that of Σ_i δ_i (+ for an exact 0, the plain sum of the
//!    selected deltas, as mergekit's sign consensus); δ_i of the other sign or 0 is erased.
//! 4. Merge: Θ0 + Σ w_i δ_i / max(Σ w_i, 1e-6), both sums over the δ_i not erased. An element
//!    where nothing survives is Θ0 bit for bit.
//!
//! The selection's weights do not enter: SCE weighs the inputs by their own deltas.
//!
//! Precision and ties: v_e is computed in f64 from the working-precision δ and ranked as the
//! key of the value rounded to f32 (F32, F16, BF16; mergekit computes it in f32 for F32) or as
//! the f64 itself (F64); equal keys at the cut go to the lower flat index. mergekit ranks with
//! torch's `topk`, whose order among equal variances is its own, so at such ties the two may
//! keep different elements, as for TIES. The squares and the output sums are f64, rounded
//! once. The cut is found as `ties`'s trim finds its cuts, fed the variance keys: one
//! [`TrimBand`] pass that also counts z ([`sce_band_cut`]), or where the band misses, a first
//! pass that counts z and then the radix passes ([`TrimFinder`], one per 11 key bits); both
//! give the same cut.

use super::bits::{load_bits32, load_bits64, Bits};
use super::kernels::only;
use super::trim::{key_bits, TrimBand, TrimCut, TrimFinder, TrimShare, TrimState};
use super::BLOCK;
use crate::math::dtype::{encode, FloatDtype};
use crate::math::simd;
use crate::math::MathError;

/// mergekit's floor below which the weights' sum counts as 0 (uniform weights), and below
/// which the agreeing weights' sum is clamped.
const SCE_EPS: f64 = 1e-6;

/// What a chunk of an SCE merge needs: the tensor's weights and the cut's state of this
/// chunk (advanced by the call, pieces in flat order).
#[derive(Debug)]
pub struct SceChunk<'a> {
    /// One per input, from [`sce_weights`].
    pub weights: &'a [f64],
    pub state: &'a mut TrimState,
}

/// `select_topk` in (0, 1].
pub fn check_select_topk(select_topk: f64) -> Result<(), MathError> {
    if !(select_topk > 0.0 && select_topk <= 1.0) {
        return Err(MathError::InvalidParameter {
            name: "select_topk",
            value: select_topk.to_string(),
            expected: "select_topk must be in (0, 1] (the share of elements of largest variance \
                       across the inputs that SCE keeps; 1 keeps all)",
        });
    }
    Ok(())
}

/// How many elements the selection keeps of a tensor with `nonzero` non-zero variances:
/// floor(select_topk · nonzero), as mergekit's `int(nonzero * density)`.
pub fn sce_keep(nonzero: u64, select_topk: f64) -> u64 {
    ((select_topk * nonzero as f64).floor() as u64).min(nonzero)
}

/// The share a [`TrimFinder`] over the variance keys keeps.
pub fn sce_share(nonzero: u64, select_topk: f64) -> TrimShare {
    TrimShare::Count(sce_keep(nonzero, select_topk))
}

/// The cut from a band pass over the variance keys (see [`TrimBand`]) that counted
/// `nonzero` non-zero keys and `above` keys above the band, with per chunk in flat order the
/// keys inside it and the unlisted zeros it holds; and each chunk's count of keys equal to
/// the cut. None when the band missed the cut (the radix passes then find it).
pub fn sce_band_cut(
    band: &TrimBand,
    (nonzero, select_topk): (u64, f64),
    above: u64,
    chunks: &[(&[i64], u64)],
) -> Option<(TrimCut, Vec<u64>)> {
    let keep = sce_keep(nonzero, select_topk);
    if keep == 0 {
        return Some((TrimCut::none(), vec![0; chunks.len()]));
    }
    band.keeping(keep).resolve(above, chunks)
}

/// The weights from each input's sum of selected δ² over a tensor of `numel` elements.
pub fn sce_weights(squares: &[f64], numel: u64) -> Vec<f64> {
    let means: Vec<f64> = squares.iter().map(|s| s / numel.max(1) as f64).collect();
    let total: f64 = means.iter().sum();
    if total.abs() < SCE_EPS {
        return vec![1.0 / means.len().max(1) as f64; means.len()];
    }
    means.iter().map(|m| m / total).collect()
}

/// The K deltas (f64, input-major, `BLOCK` apart) and the base values of one block.
struct Block {
    deltas: Vec<f64>,
    base: [f64; BLOCK],
    keys: [i64; BLOCK],
}

impl Block {
    fn new(k: usize) -> Block {
        Block {
            deltas: vec![0.0; k * BLOCK],
            base: [0.0; BLOCK],
            keys: [0; BLOCK],
        }
    }
}

/// Calls `f` with each block of the chunk (its first element's index and length) after
/// filling `blk` with its deltas, base values and (with `keys`) variance keys.
#[inline(always)]
fn blocks(
    dtype: FloatDtype,
    (inputs, base): (&[&[u8]], &[u8]),
    keys: bool,
    mut f: impl FnMut(usize, usize, &Block),
) -> Result<(), MathError> {
    let size = dtype.size();
    if inputs.is_empty() {
        return Err(MathError::InvalidParameter {
            name: "inputs",
            value: "0 checkpoints".into(),
            expected: "a merge needs at least one selected checkpoint",
        });
    }
    if inputs.iter().any(|x| x.len() != base.len()) || !base.len().is_multiple_of(size) {
        return Err(MathError::LengthMismatch {
            what: "sce chunk bytes (every input and the base alike, element-aligned)",
            expected: base.len(),
            actual: inputs.iter().map(|x| x.len()).max().unwrap_or(0),
        });
    }
    let mut blk = Block::new(inputs.len());
    let numel = base.len() / size;
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        if dtype == FloatDtype::F64 {
            fill::<u64>(inputs, (base, bytes), n, &mut blk, load_bits64);
        } else {
            let load = |b: &[u8], o: &mut [u32]| load_bits32(dtype, b, o);
            fill::<u32>(inputs, (base, bytes), n, &mut blk, load);
        }
        if keys {
            variance_keys(dtype, inputs.len(), n, &mut blk);
        }
        f(start, n, &blk);
    }
    Ok(())
}

#[inline(always)]
fn fill<B: Bits>(
    inputs: &[&[u8]],
    (base, bytes): (&[u8], std::ops::Range<usize>),
    n: usize,
    blk: &mut Block,
    load: impl Fn(&[u8], &mut [B]),
) {
    let mut b = [B::default(); BLOCK];
    let mut x = [B::default(); BLOCK];
    load(&base[bytes.clone()], &mut b[..n]);
    for (v, b) in blk.base[..n].iter_mut().zip(&b[..n]) {
        *v = b.value();
    }
    for (input, d) in inputs.iter().zip(blk.deltas.chunks_exact_mut(BLOCK)) {
        load(&input[bytes.clone()], &mut x[..n]);
        for ((d, x), b) in d[..n].iter_mut().zip(&x[..n]).zip(&b[..n]) {
            *d = x.delta(*b).0;
        }
    }
}

/// The variance key of each element of the block (see the module docs).
#[inline(always)]
fn variance_keys(dtype: FloatDtype, k: usize, n: usize, blk: &mut Block) {
    let mut mean = [0.0f64; BLOCK];
    for d in blk.deltas.chunks_exact(BLOCK) {
        for (m, d) in mean[..n].iter_mut().zip(&d[..n]) {
            *m += d;
        }
    }
    mean[..n].iter_mut().for_each(|m| *m /= k as f64);
    let mut var = [0.0f64; BLOCK];
    for d in blk.deltas.chunks_exact(BLOCK) {
        for ((v, d), m) in var[..n].iter_mut().zip(&d[..n]).zip(&mean[..n]) {
            *v += (d - m) * (d - m);
        }
    }
    for (key, v) in blk.keys[..n].iter_mut().zip(&var[..n]) {
        let v = v / k as f64;
        *key = if dtype == FloatDtype::F64 {
            v.to_bits() as i64
        } else {
            (v as f32).to_bits() as i64
        };
    }
}

simd::dispatch! {
    /// Appends the variance key of every element of the chunk to `out`.
    pub fn sce_keys(
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: &[u8],
        out: &mut Vec<i64>,
    ) -> Result<(), MathError>;
    ["avx2"] => keys_body,
    _ => keys_body,
}

simd::dispatch! {
    /// Adds each input's sum of selected δ² over the chunk to `squares`, advancing `state`.
    pub fn sce_squares(
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: &[u8],
        state: &mut TrimState,
        squares: &mut [f64],
    ) -> Result<(), MathError>;
    ["avx2"] => squares_body,
    _ => squares_body,
}

simd::dispatch! {
    /// The output of one chunk (see the module docs), advancing the chunk's cut state.
    pub fn sce_chunk(
        dtype: FloatDtype,
        inputs: &[&[u8]],
        base: &[u8],
        c: SceChunk,
        out: &mut [u8],
    ) -> Result<(), MathError>;
    ["avx2"] => chunk_body,
    _ => chunk_body,
}

// The bodies of the dispatched functions: the same operations in the same order in every
// copy (no FMA), so the bytes do not depend on the CPU.

#[inline(always)]
fn keys_body(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    base: &[u8],
    out: &mut Vec<i64>,
) -> Result<(), MathError> {
    blocks(dtype, (inputs, base), true, |_, n, blk| {
        out.extend_from_slice(&blk.keys[..n])
    })
}

#[inline(always)]
pub(super) fn squares_body(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    base: &[u8],
    state: &mut TrimState,
    squares: &mut [f64],
) -> Result<(), MathError> {
    if squares.len() != inputs.len() {
        return Err(MathError::LengthMismatch {
            what: "sce squared sums (one per selected checkpoint)",
            expected: inputs.len(),
            actual: squares.len(),
        });
    }
    let mut keep = [false; BLOCK];
    // Every element kept (select_topk 1): the keys are not needed.
    let keys = !state.keeps_all();
    blocks(dtype, (inputs, base), keys, |_, n, blk| {
        state.mask::<u64>(&blk.keys[..n], &mut keep[..n]);
        match squares.len() {
            1 => add_squares::<1>(blk, n, &keep, squares),
            2 => add_squares::<2>(blk, n, &keep, squares),
            3 => add_squares::<3>(blk, n, &keep, squares),
            4 => add_squares::<4>(blk, n, &keep, squares),
            _ => {
                for (i, s) in squares.chunks_exact_mut(1).enumerate() {
                    add_squares_of::<1>(blk, i, n, &keep, s);
                }
            }
        }
    })
}

/// Each of the K inputs' sum of the block's kept squares, added to `squares`.
#[inline(always)]
fn add_squares<const K: usize>(blk: &Block, n: usize, keep: &[bool; BLOCK], squares: &mut [f64]) {
    add_squares_of::<K>(blk, 0, n, keep, squares)
}

/// Inputs `first..first + K`'s sums of the block's kept squares, added to `squares`: in flat
/// order, one chain per input (the K chains side by side, so they wait on the adds' latency
/// once, not K times), an erased square adding +0.0 (no change: squares are >= 0), without a
/// branch per element.
#[inline(always)]
fn add_squares_of<const K: usize>(
    blk: &Block,
    first: usize,
    n: usize,
    keep: &[bool; BLOCK],
    squares: &mut [f64],
) {
    let d: [&[f64]; K] =
        std::array::from_fn(|i| &blk.deltas[(first + i) * BLOCK..(first + i) * BLOCK + n]);
    let mut sum = [0.0f64; K];
    for e in 0..n {
        for i in 0..K {
            sum[i] += only(keep[e], d[i][e] * d[i][e]);
        }
    }
    for (s, add) in squares.iter_mut().zip(sum) {
        *s += add;
    }
}

#[inline(always)]
pub(super) fn chunk_body(
    dtype: FloatDtype,
    inputs: &[&[u8]],
    base: &[u8],
    c: SceChunk,
    out: &mut [u8],
) -> Result<(), MathError> {
    if c.weights.len() != inputs.len() || out.len() != base.len() {
        return Err(MathError::LengthMismatch {
            what: "sce weights (one per selected checkpoint) and output bytes",
            expected: inputs.len(),
            actual: c.weights.len(),
        });
    }
    let size = dtype.size();
    let mut keep = [false; BLOCK];
    let mut merged = [0.0f64; BLOCK];
    let k = inputs.len();
    let keys = !c.state.keeps_all();
    blocks(dtype, (inputs, base), keys, |start, n, blk| {
        c.state.mask::<u64>(&blk.keys[..n], &mut keep[..n]);
        erase_and_merge(blk, (k, n), c.weights, &keep, &mut merged);
        encode(
            dtype,
            &merged[..n],
            &mut out[start * size..(start + n) * size],
        );
    })
}

/// Steps 3 and 4 for the first `n` elements of a block, input by input over whole blocks
/// (no branch per element, so the compiler vectorises it): the plain sum Σ δ_i in input order
/// for the sign, then Σ w_i δ_i and Σ w_i over the δ_i of that sign in input order, an erased
/// one adding +0.0 (which changes neither sum: both start at +0.0 and a sum that starts at
/// +0.0 is never −0.0), so the bits are those of the element-by-element rule.
#[inline(always)]
fn erase_and_merge(
    blk: &Block,
    (k, n): (usize, usize),
    weights: &[f64],
    keep: &[bool; BLOCK],
    merged: &mut [f64; BLOCK],
) {
    let deltas = |i: usize| -> &[f64] { &blk.deltas[i * BLOCK..i * BLOCK + n] };
    let mut sum = [0.0f64; BLOCK];
    for i in 0..k {
        for (s, d) in sum[..n].iter_mut().zip(deltas(i)) {
            *s += d;
        }
    }
    let mut num = [0.0f64; BLOCK];
    let mut den = [0.0f64; BLOCK];
    for (i, &w) in weights.iter().enumerate() {
        let each = num[..n]
            .iter_mut()
            .zip(&mut den[..n])
            .zip(deltas(i).iter().zip(&sum[..n]));
        for ((num, den), (&d, &s)) in each {
            let agree = (s >= 0.0) & (d > 0.0) | (s < 0.0) & (d < 0.0);
            *num += only(agree, w * d);
            *den += only(agree, w);
        }
    }
    for e in 0..n {
        let b = blk.base[e];
        let mixed = b + num[e] / den[e].max(SCE_EPS);
        // Θ0 bit for bit where the element is not selected or nothing survives.
        let take = (keep[e] & (den[e] != 0.0)) as u64;
        let m = take.wrapping_neg();
        merged[e] = f64::from_bits((mixed.to_bits() & m) | (b.to_bits() & !m));
    }
}

/// The cut of a tensor held in memory (for tests and benchmarks; the server makes the same
/// passes over its chunks): a count of the non-zero variances, then the radix passes.
pub fn sce_cut(
    dtype: FloatDtype,
    select_topk: f64,
    inputs: &[&[u8]],
    base: &[u8],
    step: usize,
) -> Result<TrimCut, MathError> {
    check_select_topk(select_topk)?;
    if select_topk >= 1.0 {
        return Ok(TrimCut::all());
    }
    let numel = (base.len() / dtype.size()) as u64;
    let mut keys = Vec::new();
    let each = |keys: &mut Vec<i64>, start: usize| {
        let end = (start + step).min(base.len());
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[start..end]).collect();
        keys.clear();
        sce_keys(dtype, &ins, &base[start..end], keys)
    };
    let mut nonzero = 0u64;
    for start in (0..base.len()).step_by(step) {
        each(&mut keys, start)?;
        nonzero += keys.iter().filter(|&&k| k != 0).count() as u64;
    }
    let share = sce_share(nonzero, select_topk);
    let mut f = TrimFinder::new(key_bits(dtype), numel, share)?;
    while f.pass_needed() {
        for start in (0..base.len()).step_by(step) {
            each(&mut keys, start)?;
            f.feed_keys(&keys)?;
        }
        f.end_pass()?;
    }
    f.finish()
}

/// [`super::merge_tensor`] for SCE: the cut, then each chunk's state (the equal keys before
/// it counted), the weights (each chunk's squares added in chunk order), and the output chunk
/// by chunk.
pub fn merge_tensor(
    dtype: FloatDtype,
    select_topk: f64,
    inputs: &[&[u8]],
    base: &[u8],
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let step = chunk_elems.max(1) * dtype.size();
    let cut = sce_cut(dtype, select_topk, inputs, base, step)?;
    let chunk = |start: usize| {
        let end = (start + step).min(base.len());
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[start..end]).collect();
        (ins, start..end)
    };
    let mut states = Vec::new();
    let mut before = 0u64;
    for start in (0..base.len()).step_by(step) {
        states.push(cut.state(before));
        if cut.needs_equal_counts() {
            let (ins, r) = chunk(start);
            let mut keys = Vec::new();
            sce_keys(dtype, &ins, &base[r], &mut keys)?;
            before += keys.iter().filter(|&&k| k == cut.threshold()).count() as u64;
        }
    }
    let mut squares = vec![0.0; inputs.len()];
    for (j, start) in (0..base.len()).step_by(step).enumerate() {
        let (ins, r) = chunk(start);
        let mut state = states[j].clone();
        // Per chunk, then added in chunk order, as the server does (whose pieces hold whole
        // 256-element blocks for K <= 7, so that its sums group as these do; for more inputs
        // the server groups them otherwise, equally deterministic).
        let mut part = vec![0.0; inputs.len()];
        sce_squares(dtype, &ins, &base[r], &mut state, &mut part)?;
        squares.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
    }
    let weights = sce_weights(&squares, (base.len() / dtype.size()) as u64);
    let mut out = vec![0u8; base.len()];
    for (j, start) in (0..base.len()).step_by(step).enumerate() {
        let (ins, r) = chunk(start);
        let state = &mut states[j];
        let c = SceChunk {
            weights: &weights,
            state,
        };
        sce_chunk(dtype, &ins, &base[r.clone()], c, &mut out[r])?;
    }
    Ok(out)
}
