//! Per-element merge kernels (spec §3.4) over chunks of one tensor, plus the bounded-memory
//! trimming that `ties` needs.
//!
//! The server streams a tensor in element-aligned pieces and calls [`merge_chunk`] with the K
//! selected inputs for the same element range, in selection order. All sums are f64 (the spec
//! allows >= f32; f64 makes F32 results essentially exact before the single final
//! round-to-nearest-even into the tensor's dtype, whatever the weights). The one exception is
//! the `ties` difference δ = Θ_i − Θ0, which is taken in the dtype's working precision as
//! torch/mergekit do: f32 for F32, F16 and BF16 (for F16/BF16 operands that is exact unless
//! their exponents are very far apart, and then correctly rounded f32), f64 for F64. Trimming
//! ranks exactly those δ, so both passes see the same numbers.
//!
//! Speed: the kernels run over blocks of [`BLOCK`] elements that stay in the L1 cache. Each
//! input's block is decoded once; every loop then runs over the elements of the block with the
//! checkpoint index outside, and nothing in it branches on the data (weights have near random
//! signs; a mispredicted branch per input per element costs more than the arithmetic), so LLVM
//! vectorises it. [`merge_chunk`] runs the same code compiled for AVX2 when the CPU has it
//! (checked at run time, so one binary serves every x86-64); without FMA contraction both
//! versions do the same operations in the same order and give the same bits.
//!
//! Trimming (density < 1) keeps, per checkpoint, the floor(density * numel) largest |δ| of a
//! tensor (or, for `trim: model`, of all its float tensors together), equal magnitudes at the
//! cut going to the lower flat index. |δ| is ranked by the bits of its IEEE magnitude
//! (non-negative floats order like their bit patterns): a 32-bit key for F32/F16/BF16, a
//! 64-bit key for F64. The cut is found without holding the tensor, in one of two ways that
//! give the same [`TrimCut`]:
//! - [`TrimBand`], one pass: a sample places a band of keys around the cut, the pass counts
//!   the keys above the band and keeps those inside it, and the cut is selected among them in
//!   memory; it says so when the band missed.
//! - [`TrimFinder`], an exact radix select: one pass per 11 key bits below the (always clear)
//!   sign bit — 3 passes (32-bit) or 6 (64-bit), each a 2,048-bucket histogram of the next
//!   bits among the elements whose higher bits equal the prefix found so far. Histograms add,
//!   so a pass can be split across threads ([`TrimPass`]).
//!
//! A [`TrimCut`] gives each chunk an independent [`TrimState`]: the threshold key and how many
//! elements *equal* to it that chunk still keeps. Only when equal keys straddle the cut does
//! that depend on the chunks before: the band's kept keys tell, or after the radix passes one
//! more counting pass ([`TrimCut::count_equal`]).

use super::dtype::{encode, FloatDtype};
use super::MathError;

/// Defines `$name`, which runs `$body` (`#[inline(always)]` all the way down) compiled for
/// AVX-512 or AVX2 when the CPU has it (checked at run time, so one binary serves every x86-64),
/// else for the baseline. Without FMA contraction every version does the same operations in
/// the same order and gives the same bits.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),*) -> $ret:ty = $body:ident;) => {
        $(#[$m])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the feature the function is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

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

/// Elements per block: K decoded blocks of f64 and the kernel's scratch stay in L1.
pub const BLOCK: usize = 256;

/// The radix key width of a dtype's |δ| (see the module docs).
pub fn key_bits(dtype: FloatDtype) -> u32 {
    if dtype == FloatDtype::F64 {
        64
    } else {
        32
    }
}

/// An F16 or BF16 element widened (exactly) to f32.
#[inline(always)]
fn small_at(dtype: FloatDtype, x: &[u8], e: usize) -> f32 {
    let bits = u16::from_le_bytes([x[2 * e], x[2 * e + 1]]);
    if dtype == FloatDtype::BF16 {
        f32::from_bits((bits as u32) << 16)
    } else {
        half::f16::from_bits(bits).to_f32()
    }
}

/// The radix key of |δ|, δ = x − b in the working precision (see the module docs), for the
/// first `key.len()` elements: the magnitude's bit pattern, sign bit clear. The same numbers as
/// the kernels' [`Bits::delta`], so trimming and merging rank identical values.
#[inline(always)]
fn keys(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i64]) {
    let n = key.len();
    match dtype {
        FloatDtype::F64 => {
            let (x, b) = (&x[..8 * n], &b[..8 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(8).zip(b.chunks_exact(8))) {
                let xv = u64::from_le_bytes(x.try_into().expect("8 bytes"));
                let bv = u64::from_le_bytes(b.try_into().expect("8 bytes"));
                *k = xv.delta(bv).1;
            }
        }
        FloatDtype::F32 => {
            let (x, b) = (&x[..4 * n], &b[..4 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(4).zip(b.chunks_exact(4))) {
                let xv = u32::from_le_bytes(x.try_into().expect("4 bytes"));
                let bv = u32::from_le_bytes(b.try_into().expect("4 bytes"));
                *k = xv.delta(bv).1 as i64;
            }
        }
        FloatDtype::F16 | FloatDtype::BF16 => {
            for (e, k) in key.iter_mut().enumerate() {
                let (xv, bv) = (small_at(dtype, x, e), small_at(dtype, b, e));
                *k = xv.to_bits().delta(bv.to_bits()).1 as i64;
            }
        }
    }
}

/// Which δ of one checkpoint survive trimming in one chunk, consumed element by element in flat
/// order: a key above `threshold` is kept, a key equal to it is kept while `equal_left` lasts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrimState {
    threshold: i64,
    equal_left: u64,
}

impl TrimState {
    /// Decides the next element in flat order, one at a time (the tests' reference for
    /// [`mask`](Self::mask)).
    #[cfg(test)]
    fn keep(&mut self, key: u64) -> bool {
        let key = key as i64;
        if key > self.threshold {
            return true;
        }
        if key == self.threshold && self.equal_left > 0 {
            self.equal_left -= 1;
            return true;
        }
        false
    }

    /// Which elements of a block are kept, from their keys (in flat order).
    #[inline(always)]
    fn mask<B: Bits>(&mut self, key: &[B::Int], keep: &mut [bool]) {
        let t = B::key(self.threshold);
        for (k, m) in key.iter().zip(keep.iter_mut()) {
            *m = *k > t;
        }
        if self.equal_left > 0 {
            // Rare (equal magnitudes straddling the cut): the flat order decides.
            for (k, m) in key.iter().zip(keep.iter_mut()) {
                if *k == t && self.equal_left > 0 {
                    *m = true;
                    self.equal_left -= 1;
                }
            }
        }
    }
}

/// One histogram pass of a [`TrimFinder`], detached so threads can run it on parts of the
/// tensor and add their histograms.
#[derive(Clone, Copy, Debug)]
pub struct TrimPass {
    key_bits: u32,
    high_shift: u32,
    low_shift: u32,
    prefix: u64,
}

/// Key bits a pass looks at: its histogram (2,048 u64 counters, 16 KiB) stays in the L1 cache,
/// where counting is several times faster than in a 65,536-bucket one in L2, and reading the
/// elements again for a third pass costs less than that.
const DIGIT_BITS: u32 = 11;

/// Buckets of a [`TrimPass`] histogram.
pub const TRIM_BUCKETS: usize = 1 << DIGIT_BITS;

impl TrimPass {
    /// Adds one chunk of a checkpoint (and the matching chunk of the base) to `hist`
    /// ([`TRIM_BUCKETS`] counters); returns the elements seen.
    pub fn histogram(
        &self,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
        hist: &mut [u64],
    ) -> Result<u64, MathError> {
        let numel = check_trim_chunk(dtype, input, base)?;
        if key_bits(dtype) != self.key_bits {
            return Err(MathError::Protocol(
                "TrimPass fed a dtype of another key width",
            ));
        }
        if hist.len() != TRIM_BUCKETS {
            return Err(MathError::LengthMismatch {
                what: "trim histogram buckets",
                expected: TRIM_BUCKETS,
                actual: hist.len(),
            });
        }
        histogram(self, dtype, input, base, hist);
        Ok(numel as u64)
    }

    /// Adds `numel` elements whose δ is exactly 0 (a chunk equal to the base's) to `hist`
    /// without reading them: key 0 matches only the zero prefix, in bucket 0.
    pub fn zeros(&self, numel: u64, hist: &mut [u64]) {
        if self.prefix == 0 {
            hist[0] += numel;
        }
    }
}

simd_dispatch! {
    fn histogram(pass: &TrimPass, dtype: FloatDtype, input: &[u8], base: &[u8], hist: &mut [u64]) -> () = histogram_body;
}

#[inline(always)]
fn histogram_body(pass: &TrimPass, dtype: FloatDtype, input: &[u8], base: &[u8], hist: &mut [u64]) {
    let size = dtype.size();
    let numel = input.len() / size;
    let hist = &mut hist[..TRIM_BUCKETS];
    // The first pass counts every element (a magnitude's key has no bit at or above
    // `high_shift` then); later ones those under the prefix found so far.
    let all = pass.prefix == 0 && pass.high_shift == pass.key_bits - 1;
    let digit = (1u64 << (pass.high_shift - pass.low_shift)) - 1;
    // Neighbouring elements often fall in the same bucket, and one counter incremented back to
    // back waits for its own store each time: in the first pass, which counts every element,
    // four interleaved counters per bucket (u32: a piece has far fewer than 2^32 elements) keep
    // the increments independent. Later passes count few elements.
    let mut local = [[0u32; TRIM_BUCKETS]; 4];
    let mut key = [0i64; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let r = start * size..(start + n) * size;
        keys(dtype, &input[r.clone()], &base[r], &mut key[..n]);
        let bucket = |k: i64| ((k as u64 >> pass.low_shift) & digit) as usize & (TRIM_BUCKETS - 1);
        if all {
            let mut quads = key[..n].chunks_exact(4);
            for q in &mut quads {
                for (l, &k) in local.iter_mut().zip(q) {
                    l[bucket(k)] += 1;
                }
            }
            for &k in quads.remainder() {
                local[0][bucket(k)] += 1;
            }
        } else {
            for &k in &key[..n] {
                if k as u64 >> pass.high_shift == pass.prefix {
                    local[0][bucket(k)] += 1;
                }
            }
        }
    }
    for (b, h) in hist.iter_mut().enumerate() {
        *h += local.iter().map(|l| l[b] as u64).sum::<u64>();
    }
}

fn check_trim_chunk(dtype: FloatDtype, input: &[u8], base: &[u8]) -> Result<usize, MathError> {
    let size = dtype.size();
    if input.len() != base.len() || !input.len().is_multiple_of(size) {
        return Err(MathError::LengthMismatch {
            what: "ties trim chunk (input and base bytes, element-aligned)",
            expected: base.len(),
            actual: input.len(),
        });
    }
    Ok(input.len() / size)
}

/// Exact multi-pass radix select of the trimming cut for one checkpoint, over `numel` elements
/// fed in flat order (one tensor, or a whole model's float tensors one after another).
///
/// ```text
/// let mut f = TrimFinder::new(key_bits, numel, density)?;
/// while f.pass_needed() {
///     for each chunk in order { f.feed(dtype, input_chunk, base_chunk)?; }   // or: f.pass() on
///     f.end_pass()?;                                                        // threads, f.add(..)
/// }
/// let cut = f.finish()?;
/// ```
#[derive(Clone, Debug)]
pub struct TrimFinder {
    numel: u64,
    key_bits: u32,
    passes_done: u32,
    /// The bits of the threshold key above `high_shift`, found so far.
    prefix: u64,
    /// How many elements still to keep among those whose key starts with `prefix`.
    need: u64,
    fed: u64,
    hist: Vec<u64>,
    done: Option<TrimCut>,
}

impl TrimFinder {
    /// A finder over `numel` elements whose keys are `key_bits` wide (32 or 64, see
    /// [`key_bits`]); density must be in (0, 1].
    pub fn new(key_bits: u32, numel: u64, density: f64) -> Result<TrimFinder, MathError> {
        check_density(density)?;
        if key_bits != 32 && key_bits != 64 {
            return Err(MathError::Protocol(
                "TrimFinder keys are 32 or 64 bits wide",
            ));
        }
        let keep = keep_count(numel, density);
        let done = if keep == numel {
            Some(TrimCut::all())
        } else if keep == 0 {
            Some(TrimCut::none())
        } else {
            None
        };
        Ok(TrimFinder {
            numel,
            key_bits,
            passes_done: 0,
            prefix: 0,
            need: keep,
            fed: 0,
            hist: if done.is_some() {
                Vec::new()
            } else {
                vec![0; TRIM_BUCKETS]
            },
            done,
        })
    }

    /// Whether another pass over the elements is needed.
    pub fn pass_needed(&self) -> bool {
        self.done.is_none()
    }

    /// The current pass, to run elsewhere and [`add`](Self::add) back.
    pub fn pass(&self) -> Result<TrimPass, MathError> {
        if self.done.is_some() {
            return Err(MathError::Protocol(
                "TrimFinder::pass called when no pass is needed",
            ));
        }
        let (high_shift, low_shift) = self.digit();
        Ok(TrimPass {
            key_bits: self.key_bits,
            high_shift,
            low_shift,
            prefix: self.prefix,
        })
    }

    /// The key bits [low, high) of the current pass: DIGIT_BITS at a time from the top
    /// (the sign bit of a magnitude's key is always 0), the last digit what is left.
    fn digit(&self) -> (u32, u32) {
        let high = (self.key_bits - 1).saturating_sub(DIGIT_BITS * self.passes_done);
        (high, high.saturating_sub(DIGIT_BITS))
    }

    /// One chunk of this checkpoint and the matching chunk of the base, in this thread.
    pub fn feed(&mut self, dtype: FloatDtype, input: &[u8], base: &[u8]) -> Result<(), MathError> {
        let pass = self.pass()?;
        self.fed += pass.histogram(dtype, input, base, &mut self.hist)?;
        Ok(())
    }

    /// Adds a histogram of `elements` elements made by [`TrimPass::histogram`] elsewhere.
    pub fn add(&mut self, hist: &[u64], elements: u64) -> Result<(), MathError> {
        if self.done.is_some() || hist.len() != TRIM_BUCKETS {
            return Err(MathError::Protocol(
                "TrimFinder::add needs a full histogram of a pending pass",
            ));
        }
        for (h, x) in self.hist.iter_mut().zip(hist) {
            *h += x;
        }
        self.fed += elements;
        Ok(())
    }

    /// Ends a pass over all the elements and narrows the threshold by one digit.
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
        let (high, low) = self.digit();
        let mut above = 0u64;
        let mut found = None;
        for bucket in (0..1usize << (high - low)).rev() {
            let count = self.hist[bucket];
            if above + count >= self.need {
                found = Some((bucket as u64, count));
                break;
            }
            above += count;
        }
        let (bucket, count) = found.ok_or(MathError::Protocol(
            "TrimFinder: the elements changed between passes",
        ))?;
        self.need -= above;
        self.prefix = (self.prefix << (high - low)) | bucket;
        self.passes_done += 1;
        self.fed = 0;
        self.hist.iter_mut().for_each(|h| *h = 0);
        if low == 0 {
            self.done = Some(TrimCut {
                threshold: self.prefix as i64,
                need_equal: self.need,
                total_equal: count,
            });
            self.hist = Vec::new();
        }
        Ok(())
    }

    /// The cut, once no pass is needed.
    pub fn finish(self) -> Result<TrimCut, MathError> {
        self.done.ok_or(MathError::Protocol(
            "TrimFinder::finish called before all passes were made",
        ))
    }
}

/// Where trimming cuts one checkpoint: keys above `threshold` are kept, and of the
/// `total_equal` keys equal to it the first `need_equal` in flat order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrimCut {
    threshold: i64,
    need_equal: u64,
    total_equal: u64,
}

impl TrimCut {
    fn all() -> TrimCut {
        TrimCut {
            threshold: -1,
            need_equal: 0,
            total_equal: 0,
        }
    }

    fn none() -> TrimCut {
        // Keys are magnitudes' bits, never i64::MAX, so nothing is above or equal to it.
        TrimCut {
            threshold: i64::MAX,
            need_equal: 0,
            total_equal: 0,
        }
    }

    /// True when which of the keys equal to the threshold are kept depends on their flat
    /// position: then each chunk's state needs [`count_equal`](Self::count_equal) of the chunks
    /// before it.
    pub fn needs_equal_counts(&self) -> bool {
        self.need_equal > 0 && self.need_equal < self.total_equal
    }

    /// The threshold key (for a chunk equal to the base's, every key is 0).
    pub fn threshold(&self) -> i64 {
        self.threshold
    }

    /// How many keys of a chunk equal the threshold.
    pub fn count_equal(
        &self,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
    ) -> Result<u64, MathError> {
        let numel = check_trim_chunk(dtype, input, base)?;
        let size = dtype.size();
        let mut key = [0i64; BLOCK];
        let mut count = 0u64;
        for start in (0..numel).step_by(BLOCK) {
            let n = BLOCK.min(numel - start);
            let r = start * size..(start + n) * size;
            keys(dtype, &input[r.clone()], &base[r], &mut key[..n]);
            count += key[..n].iter().filter(|&&k| k == self.threshold).count() as u64;
        }
        Ok(count)
    }

    /// The state of a chunk preceded (in flat order) by `equal_before` keys equal to the
    /// threshold; `equal_before` is ignored unless [`needs_equal_counts`](Self::needs_equal_counts).
    pub fn state(&self, equal_before: u64) -> TrimState {
        if self.need_equal == 0 {
            TrimState {
                threshold: self.threshold,
                equal_left: 0,
            }
        } else if self.need_equal == self.total_equal {
            // Every equal key is kept: key >= t, i.e. key > t - 1 (t >= 0 here).
            TrimState {
                threshold: self.threshold - 1,
                equal_left: 0,
            }
        } else {
            TrimState {
                threshold: self.threshold,
                equal_left: self.need_equal.saturating_sub(equal_before),
            }
        }
    }
}

/// How many of `numel` keys trimming keeps: floor(density * numel), never above numel even if
/// the product rounds up.
fn keep_count(numel: u64, density: f64) -> u64 {
    ((density * numel as f64).floor() as u64).min(numel)
}

/// What trimming a group of `numel` elements needs: nothing more when density keeps all or
/// none of them, else one [`TrimBand`] pass.
#[derive(Clone, Copy, Debug)]
pub enum TrimPlan {
    Cut(TrimCut),
    Band(TrimBand),
}

/// The cut in one pass instead of [`TrimFinder`]'s three or more: a sample of the keys
/// estimates where the cut lies; one pass over every element counts the keys above a band
/// around the estimate and keeps the keys inside it; the cut is then selected among the kept
/// keys in memory ([`resolve`](Self::resolve)). Exact whatever the sample: when the band
/// misses the cut (a sample unlike the rest), `resolve` says so and the caller makes the
/// [`TrimFinder`] passes instead.
///
/// The band spans the sample's estimate of the cut's rank plus or minus five standard
/// deviations of a sample quantile (and 16 ranks), so it holds about 10 / sqrt(sample size)
/// of the elements: 2% for a sample of 1 in 128 of a million elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrimBand {
    /// Keys in [lo, hi] are kept, keys above `hi` only counted.
    lo: i64,
    hi: i64,
    /// How many keys trimming keeps (floor(density * numel)).
    keep: u64,
}

impl TrimBand {
    /// The plan for `numel` elements from `sample`, the keys of some of them in any order
    /// (reordered here); with no sample the band holds every key (for a group small enough to
    /// hold whole).
    pub fn plan(
        numel: u64,
        density: f64,
        sample: Option<&mut [i64]>,
    ) -> Result<TrimPlan, MathError> {
        check_density(density)?;
        let keep = keep_count(numel, density);
        if keep == numel {
            return Ok(TrimPlan::Cut(TrimCut::all()));
        }
        if keep == 0 {
            return Ok(TrimPlan::Cut(TrimCut::none()));
        }
        let (mut lo, mut hi) = (0, i64::MAX);
        if let Some(s) = sample.filter(|s| !s.is_empty()) {
            let n = s.len() as f64;
            let p = keep as f64 / numel as f64;
            // The cut's rank in the sample (0-based, largest first) and the margin around it.
            let rank = p * n;
            let margin = 5.0 * (n * p * (1.0 - p)).sqrt() + 16.0;
            let mut at = |r: usize| *s.select_nth_unstable_by(r, |a, b| b.cmp(a)).1;
            if rank - margin >= 0.0 {
                hi = at((rank - margin) as usize);
            }
            if rank + margin < n - 1.0 {
                lo = at((rank + margin).ceil() as usize);
            }
        }
        Ok(TrimPlan::Band(TrimBand { lo, hi, keep }))
    }

    /// The share of `sample` inside the band: about the share of all keys the band pass
    /// will keep (all of them without a sample).
    pub fn share(&self, sample: Option<&[i64]>) -> f64 {
        match sample.filter(|s| !s.is_empty()) {
            None => 1.0,
            Some(s) => {
                let inside = s.iter().filter(|&&k| k >= self.lo && k <= self.hi).count();
                inside as f64 / s.len() as f64
            }
        }
    }

    /// One chunk of a checkpoint and the matching chunk of the base: appends the keys inside
    /// the band to `kept`, in flat order, and returns how many keys lie above it.
    pub fn collect(
        &self,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
        kept: &mut Vec<i64>,
    ) -> Result<u64, MathError> {
        check_trim_chunk(dtype, input, base)?;
        Ok(band_collect(self, dtype, input, base, kept))
    }

    /// Whether the keys of a chunk equal to the base's (all 0, never above the band) are
    /// inside it.
    pub fn holds_zero(&self) -> bool {
        self.lo == 0
    }

    /// The cut from one pass: `above`, the keys above the band in all chunks, and per chunk in
    /// flat order the keys inside it (`.0`) plus that chunk's keys 0 inside it not listed
    /// (`.1`: a chunk equal to the base's). Also returns how many keys equal to the cut each
    /// chunk holds, which decides each chunk's [`TrimCut::state`]. None when the cut is
    /// outside the band.
    pub fn resolve(&self, above: u64, chunks: &[(&[i64], u64)]) -> Option<(TrimCut, Vec<u64>)> {
        let inside: u64 = chunks.iter().map(|(k, z)| k.len() as u64 + z).sum();
        if above >= self.keep || above + inside < self.keep {
            return None;
        }
        let threshold = select_desc(chunks, self.keep - above);
        let greater: u64 = chunks
            .iter()
            .map(|(k, _)| k.iter().filter(|&&x| x > threshold).count() as u64)
            .sum();
        let equal: Vec<u64> = chunks
            .iter()
            .map(|(k, z)| {
                let listed = k.iter().filter(|&&x| x == threshold).count() as u64;
                listed + if threshold == 0 { *z } else { 0 }
            })
            .collect();
        let cut = TrimCut {
            threshold,
            need_equal: self.keep - above - greater,
            total_equal: equal.iter().sum(),
        };
        Some((cut, equal))
    }
}

simd_dispatch! {
    fn band_collect(band: &TrimBand, dtype: FloatDtype, input: &[u8], base: &[u8], kept: &mut Vec<i64>) -> u64 = band_collect_body;
}

#[inline(always)]
fn band_collect_body(
    band: &TrimBand,
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    kept: &mut Vec<i64>,
) -> u64 {
    if dtype == FloatDtype::F64 {
        let mut key = [0i64; BLOCK];
        return band_blocks(dtype, input, base, band.lo, band.hi, &mut key, kept);
    }
    // 32-bit keys (at most 0x7FFF_FFFF), twice as many per vector: hi clamped to that.
    let hi = band.hi.min(i32::MAX as i64) as i32;
    let mut key = [0i32; BLOCK];
    band_blocks(dtype, input, base, band.lo as i32, hi, &mut key, kept)
}

/// The keys of 32-bit (i32) or 64-bit (i64) width, in a block.
trait BandKey: Copy + Default + Ord + Into<i64> {
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [Self]);
    /// Appends the keys in [lo, hi] to `kept` with the CPU's compress instruction, if it has one.
    fn compress(_key: &[Self], _lo: Self, _hi: Self, _kept: &mut Vec<i64>) -> bool {
        false
    }
}

impl BandKey for i32 {
    #[inline(always)]
    fn compress(key: &[i32], lo: i32, hi: i32, kept: &mut Vec<i64>) -> bool {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            unsafe { compress_avx512(key, lo, hi, kept) };
            return true;
        }
        false
    }
    #[inline(always)]
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i32]) {
        let n = key.len();
        if dtype == FloatDtype::F32 {
            let (x, b) = (&x[..4 * n], &b[..4 * n]);
            for (k, (x, b)) in key.iter_mut().zip(x.chunks_exact(4).zip(b.chunks_exact(4))) {
                let xv = u32::from_le_bytes(x.try_into().expect("4 bytes"));
                let bv = u32::from_le_bytes(b.try_into().expect("4 bytes"));
                *k = xv.delta(bv).1;
            }
        } else {
            for (e, k) in key.iter_mut().enumerate() {
                let (xv, bv) = (small_at(dtype, x, e), small_at(dtype, b, e));
                *k = xv.to_bits().delta(bv.to_bits()).1;
            }
        }
    }
}

impl BandKey for i64 {
    #[inline(always)]
    fn fill(dtype: FloatDtype, x: &[u8], b: &[u8], key: &mut [i64]) {
        keys(dtype, x, b, key)
    }
}

/// [`inside_by_mask`] for i32 keys with AVX-512F's compress store: 16 keys compared and the
/// ones inside stored side by side in a few instructions. Caller: the CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn compress_avx512(key: &[i32], lo: i32, hi: i32, kept: &mut Vec<i64>) {
    use std::arch::x86_64::*;
    let mut inside = [0i32; BLOCK];
    let mut w = 0usize;
    let (lo_v, hi_v) = (_mm512_set1_epi32(lo), _mm512_set1_epi32(hi));
    let mut lanes = key.chunks_exact(LANES);
    for c in &mut lanes {
        let v = _mm512_loadu_si512(c.as_ptr().cast());
        let m = _mm512_cmpge_epi32_mask(v, lo_v) & _mm512_cmple_epi32_mask(v, hi_v);
        _mm512_mask_compressstoreu_epi32(inside.as_mut_ptr().add(w).cast(), m, v);
        w += m.count_ones() as usize;
    }
    for &k in lanes.remainder() {
        if (k >= lo) & (k <= hi) {
            inside[w] = k;
            w += 1;
        }
    }
    kept.extend(inside[..w].iter().map(|&k| k as i64));
}

/// The band pass, block by block: counting the keys above vectorises, and the keys inside are
/// appended with AVX-512's compress (i32 keys, when the CPU has it) or [`inside_by_mask`].
#[inline(always)]
fn band_blocks<K: BandKey>(
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    lo: K,
    hi: K,
    key: &mut [K; BLOCK],
    kept: &mut Vec<i64>,
) -> u64 {
    let size = dtype.size();
    let numel = input.len() / size;
    let mut above = 0u64;
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let r = start * size..(start + n) * size;
        K::fill(dtype, &input[r.clone()], &base[r], &mut key[..n]);
        // A partial block's tail keys are 0 (and never above the band, nor counted inside).
        key[n..].fill(K::default());
        let mut up = 0u32;
        for &k in key.iter() {
            up += (k > hi) as u32;
        }
        above += up as u64;
        if !K::compress(&key[..n], lo, hi, kept) {
            inside_by_mask(key, n, lo, hi, kept);
        }
    }
    above
}

/// Appends the keys in [lo, hi] among the first `n` of a block to `kept`, from a bit mask per
/// [`LANES`] keys: no branch per key (the keys inside are few and scattered, so a branch per
/// key would mispredict on each of them).
#[inline(always)]
fn inside_by_mask<K: BandKey>(key: &[K; BLOCK], n: usize, lo: K, hi: K, kept: &mut Vec<i64>) {
    for (c, lanes) in key.chunks_exact(LANES).enumerate() {
        let mut mask = 0u32;
        for (l, &k) in lanes.iter().enumerate() {
            mask |= (((k >= lo) & (k <= hi)) as u32) << l;
        }
        // Lanes past `n` are not keys.
        mask &= (1u32 << n.saturating_sub(c * LANES).min(LANES)) - 1;
        while mask != 0 {
            kept.push(lanes[mask.trailing_zeros() as usize].into());
            mask &= mask - 1;
        }
    }
}

/// Appends the keys of every element of a chunk (and the base's) to `out`: a trimming sample.
pub fn trim_keys(
    dtype: FloatDtype,
    input: &[u8],
    base: &[u8],
    out: &mut Vec<i64>,
) -> Result<(), MathError> {
    let numel = check_trim_chunk(dtype, input, base)?;
    let size = dtype.size();
    let mut key = [0i64; BLOCK];
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let r = start * size..(start + n) * size;
        keys(dtype, &input[r.clone()], &base[r], &mut key[..n]);
        out.extend_from_slice(&key[..n]);
    }
    Ok(())
}

/// The `rank`-th largest (1-based, at most their number) of the non-negative keys in `chunks`
/// (listed keys, and counts of unlisted zeros): a radix select over the bits where they
/// differ, 16 at a time, in memory.
fn select_desc(chunks: &[(&[i64], u64)], rank: u64) -> i64 {
    let listed = || chunks.iter().flat_map(|(k, _)| k.iter().map(|&x| x as u64));
    let zeros: u64 = chunks.iter().map(|(_, z)| z).sum();
    let (mut min, mut max) = if zeros > 0 { (0, 0) } else { (u64::MAX, 0) };
    for x in listed() {
        min = min.min(x);
        max = max.max(x);
    }
    // Every key shares the bits above `bits` (keys < 2^63, so bits < 64).
    let mut bits = 64 - (max ^ min).leading_zeros();
    let mut prefix = max >> bits;
    let mut need = rank;
    while bits > 0 {
        let width = bits.min(16);
        let low = bits - width;
        let mask = (1u64 << width) - 1;
        let mut hist = vec![0u64; 1 << width];
        for x in listed().filter(|x| x >> bits == prefix) {
            hist[((x >> low) & mask) as usize] += 1;
        }
        if prefix == 0 {
            hist[0] += zeros;
        }
        let mut digit = 0;
        for (d, &count) in hist.iter().enumerate().rev() {
            if count >= need {
                digit = d as u64;
                break;
            }
            need -= count;
        }
        prefix = (prefix << width) | digit;
        bits = low;
    }
    prefix as i64
}

/// Merges one chunk: `inputs` (selection order, equal lengths, element-aligned) with `weights`
/// into `out`. `base` is needed by `ties`; `trims` (one per input, advanced by this call) is
/// needed by `ties` with density < 1, and a chunk's pieces must then come in flat order.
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
    if !out.len().is_multiple_of(size) {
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
    let kernel = match *method {
        Method::SignConsistent { renormalize } => Kernel::SignConsistent { renormalize },
        Method::Linear => Kernel::Linear,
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
            let trims = match trims {
                Some(t) if t.len() != k => {
                    return Err(MathError::LengthMismatch {
                        what: "trim states (one per selected checkpoint)",
                        expected: k,
                        actual: t.len(),
                    })
                }
                Some(t) => Some(t),
                None if density >= 1.0 => None,
                None => {
                    return Err(MathError::Protocol(
                        "ties with density < 1 needs one TrimState per input (from TrimFinder)",
                    ))
                }
            };
            Kernel::Ties {
                base,
                trims,
                scale,
                renormalize,
            }
        }
    };
    dispatch(dtype, kernel, inputs, weights, out);
    Ok(())
}

/// The server's procedure for one tensor, on bytes in memory: the trimming cuts over the whole
/// tensor, then [`merge_chunk`] per chunk of `chunk_elems` elements, each chunk with its own
/// trim states (as the server's parallel workers have them). For tests and benchmarks; the
/// server streams the chunks from its store instead.
pub fn merge_tensor(
    dtype: FloatDtype,
    method: &Method,
    inputs: &[&[u8]],
    weights: &[f64],
    base: Option<&[u8]>,
    chunk_elems: usize,
) -> Result<Vec<u8>, MathError> {
    let size = dtype.size();
    let len = inputs.first().map_or(0, |x| x.len());
    let step = chunk_elems.max(1) * size;
    let mut cuts: Vec<(TrimCut, u64)> = Vec::new();
    if let (Method::Ties { density, .. }, Some(base)) = (method, base) {
        if *density < 1.0 {
            for input in inputs {
                let mut f = TrimFinder::new(key_bits(dtype), (len / size) as u64, *density)?;
                while f.pass_needed() {
                    for (x, b) in input.chunks(step).zip(base.chunks(step)) {
                        f.feed(dtype, x, b)?;
                    }
                    f.end_pass()?;
                }
                cuts.push((f.finish()?, 0));
            }
        }
    }
    let mut out = vec![0u8; len];
    for start in (0..len.max(1)).step_by(step) {
        let end = (start + step).min(len);
        let ins: Vec<&[u8]> = inputs.iter().map(|x| &x[start..end]).collect();
        let base = base.map(|b| &b[start..end]);
        let mut trims = Vec::with_capacity(cuts.len());
        for ((cut, before), x) in cuts.iter_mut().zip(&ins) {
            trims.push(cut.state(*before));
            *before += cut.count_equal(dtype, x, base.ok_or(MathError::MissingBase)?)?;
        }
        let trims = (!trims.is_empty()).then_some(&mut trims[..]);
        merge_chunk(
            dtype,
            method,
            &ins,
            weights,
            base,
            trims,
            &mut out[start..end],
        )?;
    }
    Ok(out)
}

/// A validated method with what its kernel needs.
enum Kernel<'a> {
    SignConsistent {
        renormalize: bool,
    },
    Linear,
    Ties {
        base: &'a [u8],
        trims: Option<&'a mut [TrimState]>,
        scale: f64,
        renormalize: bool,
    },
}

simd_dispatch! {
    /// [`run`] compiled for the best instruction set the CPU has.
    fn dispatch(dtype: FloatDtype, kernel: Kernel, inputs: &[&[u8]], weights: &[f64], out: &mut [u8]) -> () = run;
}

/// An element as the kernels see it: the bits of an f32 (F32, and F16/BF16 widened exactly) or
/// of an f64 (F64). Sign classes come from the bits with signed integer compares (twice the
/// lanes of f64 compares for the narrow dtypes, and no decoding), values widen to f64 for the
/// sums.
trait Bits: Copy + Default + PartialEq + Send {
    /// Signed integer of the same width, for keys and class tests.
    type Int: Copy + Default + PartialOrd;
    /// > 0 (a positive zero is not).
    fn is_pos(self) -> bool;
    /// < 0 (a negative zero is not).
    fn is_neg(self) -> bool;
    fn value(self) -> f64;
    /// δ = self − base in the working precision, widened, and the radix key of |δ|.
    fn delta(self, base: Self) -> (f64, Self::Int);
    fn key(threshold: i64) -> Self::Int;
}

impl Bits for u32 {
    type Int = i32;
    #[inline(always)]
    fn is_pos(self) -> bool {
        (self as i32) > 0
    }
    #[inline(always)]
    fn is_neg(self) -> bool {
        // Flipping the sign bit makes exactly the negative non-zero values positive.
        ((self ^ 0x8000_0000) as i32) > 0
    }
    #[inline(always)]
    fn value(self) -> f64 {
        f32::from_bits(self) as f64
    }
    #[inline(always)]
    fn delta(self, base: u32) -> (f64, i32) {
        let d = f32::from_bits(self) - f32::from_bits(base);
        (d as f64, (d.to_bits() & 0x7FFF_FFFF) as i32)
    }
    #[inline(always)]
    fn key(threshold: i64) -> i32 {
        // Keys are below 0x7F80_0000 (finite magnitudes): clamping keeps every comparison.
        threshold.clamp(-1, i32::MAX as i64) as i32
    }
}

impl Bits for u64 {
    type Int = i64;
    #[inline(always)]
    fn is_pos(self) -> bool {
        (self as i64) > 0
    }
    #[inline(always)]
    fn is_neg(self) -> bool {
        ((self ^ (1 << 63)) as i64) > 0
    }
    #[inline(always)]
    fn value(self) -> f64 {
        f64::from_bits(self)
    }
    #[inline(always)]
    fn delta(self, base: u64) -> (f64, i64) {
        let d = f64::from_bits(self) - f64::from_bits(base);
        (d, (d.to_bits() & !(1 << 63)) as i64)
    }
    #[inline(always)]
    fn key(threshold: i64) -> i64 {
        threshold
    }
}

/// The first `out.len()` elements of `x` as f32 bits (F32, F16, BF16; the widening is exact).
#[inline(always)]
fn load_bits32(dtype: FloatDtype, x: &[u8], out: &mut [u32]) {
    let n = out.len();
    match dtype {
        FloatDtype::F32 => {
            for (o, b) in out.iter_mut().zip(x[..4 * n].chunks_exact(4)) {
                *o = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        FloatDtype::BF16 => {
            for (o, b) in out.iter_mut().zip(x[..2 * n].chunks_exact(2)) {
                *o = (u16::from_le_bytes([b[0], b[1]]) as u32) << 16;
            }
        }
        _ => {
            for (e, o) in out.iter_mut().enumerate() {
                *o = small_at(dtype, x, e).to_bits();
            }
        }
    }
}

#[inline(always)]
fn load_bits64(x: &[u8], out: &mut [u64]) {
    let n = out.len();
    for (o, b) in out.iter_mut().zip(x[..8 * n].chunks_exact(8)) {
        *o = u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
    }
}

/// Elements the kernels handle at once: their accumulators are LANES-wide arrays that LLVM keeps
/// in vector registers (one zmm of i32, two of f64 with AVX-512) while the inner loop runs over
/// the K inputs.
const LANES: usize = 16;

/// The block loop; `#[inline(always)]` down to the kernels so that each ISA's copy of it is
/// compiled for that ISA throughout.
#[inline(always)]
fn run(dtype: FloatDtype, kernel: Kernel, inputs: &[&[u8]], weights: &[f64], out: &mut [u8]) {
    if dtype == FloatDtype::F64 {
        run_bits::<u64>(dtype, kernel, inputs, weights, out, |x, o| {
            load_bits64(x, o)
        });
    } else {
        run_bits::<u32>(dtype, kernel, inputs, weights, out, |x, o| {
            load_bits32(dtype, x, o)
        });
    }
}

#[inline(always)]
fn run_bits<B: Bits>(
    dtype: FloatDtype,
    mut kernel: Kernel,
    inputs: &[&[u8]],
    weights: &[f64],
    out: &mut [u8],
    load: impl Fn(&[u8], &mut [B]),
) {
    let size = dtype.size();
    let numel = out.len() / size;
    let k = inputs.len();
    let mut xs = vec![[B::default(); BLOCK]; k];
    let mut base = [B::default(); BLOCK];
    let mut merged = [0.0f64; BLOCK];
    let is_ties = matches!(kernel, Kernel::Ties { .. });
    let mut ties = TiesScratch {
        ds: vec![[0.0; BLOCK]; if is_ties { k } else { 0 }],
        keep: vec![[false; BLOCK]; if is_ties { k } else { 0 }],
    };
    for start in (0..numel).step_by(BLOCK) {
        let n = BLOCK.min(numel - start);
        let bytes = start * size..(start + n) * size;
        for (x, input) in xs.iter_mut().zip(inputs) {
            load(&input[bytes.clone()], &mut x[..n]);
        }
        match &mut kernel {
            Kernel::SignConsistent { renormalize: true } => {
                sign_consistent_block::<B, true>(&xs, n, weights, &mut merged)
            }
            Kernel::SignConsistent { renormalize: false } => {
                sign_consistent_block::<B, false>(&xs, n, weights, &mut merged)
            }
            Kernel::Linear => linear_block(&xs, n, weights, &mut merged),
            Kernel::Ties {
                base: base_bytes,
                trims,
                scale,
                renormalize,
            } => {
                load(&base_bytes[bytes.clone()], &mut base[..n]);
                let trims = trims.as_deref_mut();
                let (b, s, m) = (&base, *scale, &mut merged);
                if trims.is_none() {
                    if *renormalize {
                        ties_untrimmed_block::<B, true>(&xs, b, n, weights, s, m)
                    } else {
                        ties_untrimmed_block::<B, false>(&xs, b, n, weights, s, m)
                    }
                } else if *renormalize {
                    ties_block::<B, true>(&xs, b, n, trims, weights, s, &mut ties, m)
                } else {
                    ties_block::<B, false>(&xs, b, n, trims, weights, s, &mut ties, m)
                }
            }
        }
        encode(dtype, &merged[..n], &mut out[bytes]);
    }
}

/// `v` if `keep`, else +0.0, as a bit mask: written as a select, LLVM turns `sum += select`
/// into a masked store, which is many times slower than this and an unconditional add.
#[inline(always)]
fn only(keep: bool, v: f64) -> f64 {
    f64::from_bits(v.to_bits() & (keep as u64).wrapping_neg())
}

/// The lanes `c..c + LANES` of a block (the block is a whole number of LANES).
#[inline(always)]
fn lanes<T>(x: &[T; BLOCK], c: usize) -> &[T; LANES] {
    x[c..c + LANES]
        .try_into()
        .expect("BLOCK is a multiple of LANES")
}

/// The same, to write (fixed-size, so the per-lane stores carry no bounds checks).
#[inline(always)]
fn lanes_mut<T>(x: &mut [T; BLOCK], c: usize) -> &mut [T; LANES] {
    (&mut x[c..c + LANES])
        .try_into()
        .expect("BLOCK is a multiple of LANES")
}

/// For the first `n` elements (the rest of the block is left over from earlier blocks and
/// ignored): the rule of spec §3.4 into `merged`, then the bit-identical rule.
///
/// One pass over the inputs, in selection order, gathers everything the rule needs: the sign
/// counts, the first checkpoint of each sign, and the weighted sums of the positive and of the
/// negative values (with their weights, for renormalising). The majority then picks one sum:
/// the same additions in the same order as summing the kept values, since the others add ±0.
/// Conditions are selects and masks (never "update if"; LLVM turns those into masked stores or
/// even scatters); the class logic runs on i32 lanes for the narrow dtypes.
#[inline(always)]
fn sign_consistent_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    n: usize,
    weights: &[f64],
    merged: &mut [f64; BLOCK],
) {
    let k = xs.len() as i32;
    for c in (0..n).step_by(LANES) {
        let (mut pos, mut neg) = ([0i32; LANES], [0i32; LANES]);
        // k − (selection-order index of the first positive / negative / zero input), 0 if
        // none: the largest k − i over the inputs of that sign.
        let (mut rank_pos, mut rank_neg) = ([0i32; LANES], [0i32; LANES]);
        let mut rank_zero = [0i32; LANES];
        let (mut sum_pos, mut sum_neg) = ([0.0f64; LANES], [0.0f64; LANES]);
        let (mut w_pos, mut w_neg) = ([0.0f64; LANES], [0.0f64; LANES]);
        let mut same = [true; LANES];
        let first = lanes(&xs[0], c);
        for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
            let r = k - i as i32;
            let x = lanes(x, c);
            for l in 0..LANES {
                let (p, q) = (x[l].is_pos(), x[l].is_neg());
                pos[l] += p as i32;
                neg[l] += q as i32;
                rank_pos[l] = rank_pos[l].max(r & -(p as i32));
                rank_neg[l] = rank_neg[l].max(r & -(q as i32));
                rank_zero[l] = rank_zero[l].max(r & -(!(p | q) as i32));
                let v = x[l].value();
                sum_pos[l] += w * v.max(0.0);
                sum_neg[l] += w * v.min(0.0);
                if RENORMALIZE {
                    w_pos[l] += only(p, w);
                    w_neg[l] += only(q, w);
                }
                same[l] &= x[l] == first[l];
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            // The majority sign has the largest count; among equal counts the one whose first
            // checkpoint comes first in selection order (the spec's tie rule) — one comparison
            // key, count·(k+1) + rank, distinct between the classes that occur.
            let kp = pos[l] * (k + 1) + rank_pos[l];
            let kn = neg[l] * (k + 1) + rank_neg[l];
            let kz = (k - pos[l] - neg[l]) * (k + 1) + rank_zero[l];
            let p_wins = kp > kn && kp > kz;
            let n_wins = kn > kp && kn > kz;
            let (sum, kept_w) = if p_wins {
                (sum_pos[l], w_pos[l])
            } else {
                (sum_neg[l], w_neg[l])
            };
            let v = match (RENORMALIZE, kept_w != 0.0) {
                (false, _) => sum,
                (true, true) => sum / kept_w,
                // Kept weights summing to 0: the spec's 0.
                (true, false) => 0.0,
            };
            // Zero wins: the kept values are all zero, and so is their sum.
            let v = if p_wins | n_wins { v } else { 0.0 };
            // The bit-identical rule: widening is exact and re-encoding a widened value gives
            // back its bits, −0.0 included.
            out[l] = if same[l] { first[l].value() } else { v };
        }
    }
}

#[inline(always)]
fn linear_block<B: Bits>(xs: &[[B; BLOCK]], n: usize, weights: &[f64], merged: &mut [f64; BLOCK]) {
    for c in (0..n).step_by(LANES) {
        let mut sum = [0.0f64; LANES];
        let mut same = [true; LANES];
        let first = lanes(&xs[0], c);
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                sum[l] += w * x[l].value();
                same[l] &= x[l] == first[l];
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            out[l] = if same[l] { first[l].value() } else { sum[l] };
        }
    }
}

/// `ties` for the first `n` elements of a block, in whole-block passes (the trim masks are
/// sequential per input, so the inputs are the outer loop here). `scratch` holds each
/// input's δ and trim mask between the pass that elects the sign and the one that sums.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn ties_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    n: usize,
    mut trims: Option<&mut [TrimState]>,
    weights: &[f64],
    scale: f64,
    scratch: &mut TiesScratch,
    merged: &mut [f64; BLOCK],
) {
    let mut elected_sum = [0.0f64; BLOCK];
    for (i, (x, &w)) in xs.iter().zip(weights).enumerate() {
        let (d, keep) = (&mut scratch.ds[i], &mut scratch.keep[i]);
        let mut key = [B::Int::default(); BLOCK];
        for e in 0..BLOCK {
            d[e] = x[e].delta(base[e]).0;
        }
        for e in 0..BLOCK {
            key[e] = x[e].delta(base[e]).1;
        }
        match trims.as_deref_mut() {
            // Every state must see every element, kept or not, to stay in step.
            Some(t) => t[i].mask::<B>(&key[..n], &mut keep[..n]),
            None => *keep = [true; BLOCK],
        }
        for e in 0..BLOCK {
            elected_sum[e] += only(keep[e], w * d[e]);
        }
    }
    let (mut mixed, mut kept_w) = ([0.0f64; BLOCK], [0.0f64; BLOCK]);
    let mut any = [false; BLOCK];
    for ((d, keep), &w) in scratch.ds.iter().zip(&scratch.keep).zip(weights) {
        for e in 0..BLOCK {
            // An exact zero sum elects +; a trimmed or zero δ never matches.
            let hit = keep[e] & (d[e] != 0.0) & ((d[e] > 0.0) == (elected_sum[e] >= 0.0));
            mixed[e] += only(hit, w * d[e]);
            if RENORMALIZE {
                kept_w[e] += only(hit, w);
            }
            any[e] |= hit;
        }
    }
    for e in 0..BLOCK {
        merged[e] = ties_result::<RENORMALIZE>(any[e], mixed[e], kept_w[e], base[e].value(), scale);
    }
}

/// One merged `ties` element from the sums over its surviving δ.
#[inline(always)]
fn ties_result<const RENORMALIZE: bool>(
    any: bool,
    mixed: f64,
    kept_w: f64,
    base: f64,
    scale: f64,
) -> f64 {
    // Renormalising divides by the kept weights, by 1 where they sum to 0.
    let denom = if RENORMALIZE && kept_w != 0.0 {
        kept_w
    } else {
        1.0
    };
    // Nothing survives: Θ0 exactly, bit for bit (−0.0 included).
    if any {
        base + scale * (mixed / denom)
    } else {
        base
    }
}

/// `ties` with nothing trimmed (density 1): [`ties_block`] with every δ kept, lane by lane
/// with the sums in registers, and δ taken again in the second pass instead of stored (the
/// trim masks, which need the inputs as the outer loop, are not needed here). Same operations
/// in the same order, so the same bits.
#[inline(always)]
fn ties_untrimmed_block<B: Bits, const RENORMALIZE: bool>(
    xs: &[[B; BLOCK]],
    base: &[B; BLOCK],
    n: usize,
    weights: &[f64],
    scale: f64,
    merged: &mut [f64; BLOCK],
) {
    for c in (0..n).step_by(LANES) {
        let b = lanes(base, c);
        let mut elected_sum = [0.0f64; LANES];
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                elected_sum[l] += w * x[l].delta(b[l]).0;
            }
        }
        let (mut mixed, mut kept_w) = ([0.0f64; LANES], [0.0f64; LANES]);
        let mut any = [false; LANES];
        for (x, &w) in xs.iter().zip(weights) {
            let x = lanes(x, c);
            for l in 0..LANES {
                let d = x[l].delta(b[l]).0;
                let hit = (d != 0.0) & ((d > 0.0) == (elected_sum[l] >= 0.0));
                mixed[l] += only(hit, w * d);
                if RENORMALIZE {
                    kept_w[l] += only(hit, w);
                }
                any[l] |= hit;
            }
        }
        let out = lanes_mut(merged, c);
        for l in 0..LANES {
            out[l] = ties_result::<RENORMALIZE>(any[l], mixed[l], kept_w[l], b[l].value(), scale);
        }
    }
}

/// Per-input working arrays of the ties kernel: δ and which δ survive trimming.
struct TiesScratch {
    ds: Vec<[f64; BLOCK]>,
    keep: Vec<[bool; BLOCK]>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::dtype::{load, store};
    use crate::math::rng::Rng;

    const FLOATS: [FloatDtype; 4] = [
        FloatDtype::F64,
        FloatDtype::F32,
        FloatDtype::F16,
        FloatDtype::BF16,
    ];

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

    fn merge_tensor(
        dtype: FloatDtype,
        method: &Method,
        inputs: &[Vec<u8>],
        weights: &[f64],
        base: Option<&[u8]>,
        chunk: usize,
    ) -> Vec<u8> {
        let ins: Vec<&[u8]> = inputs.iter().map(|x| x.as_slice()).collect();
        super::merge_tensor(dtype, method, &ins, weights, base, chunk).unwrap()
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
                return Some(key.iter().map(|&k| state.keep(k as u64)).collect());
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
            got.extend(key.iter().map(|&k| state.keep(k as u64)));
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
                let mut compressed = vec![];
                if i32::compress(&key[..n], lo, hi, &mut compressed) {
                    assert_eq!(compressed, want);
                }
            }
        }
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
                        None,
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
                        Some(&mut all),
                        &mut trimmed,
                    )
                    .unwrap();
                    assert_eq!(untrimmed, trimmed, "{dtype:?} n={n} k={k} {renormalize}");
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
}
