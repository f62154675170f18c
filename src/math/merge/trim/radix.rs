//! The exact cut by radix select: [`TrimFinder`] makes one histogram pass ([`TrimPass`]) per
//! 11 key bits, narrowing the threshold by one digit each time.

use super::{check_trim_chunk, key_bits, keys, TrimCut, TrimShare};
use crate::math::dtype::FloatDtype;
use crate::math::merge::BLOCK;
use crate::math::simd;
use crate::math::MathError;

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

    /// Adds keys computed elsewhere (SCE's variance keys: non-negative, of this pass's width)
    /// to `hist` ([`TRIM_BUCKETS`] counters); returns the keys seen.
    pub fn histogram_keys(&self, keys: &[i64], hist: &mut [u64]) -> Result<u64, MathError> {
        if hist.len() != TRIM_BUCKETS {
            return Err(MathError::LengthMismatch {
                what: "trim histogram buckets",
                expected: TRIM_BUCKETS,
                actual: hist.len(),
            });
        }
        let digit = (1u64 << (self.high_shift - self.low_shift)) - 1;
        for &k in keys {
            if k as u64 >> self.high_shift == self.prefix {
                hist[((k as u64 >> self.low_shift) & digit) as usize] += 1;
            }
        }
        Ok(keys.len() as u64)
    }

    /// Adds `numel` elements whose δ is exactly 0 (a chunk equal to the base's) to `hist`
    /// without reading them: key 0 matches only the zero prefix, in bucket 0.
    pub fn zeros(&self, numel: u64, hist: &mut [u64]) {
        if self.prefix == 0 {
            hist[0] += numel;
        }
    }
}

simd::dispatch! {
    /// [`histogram_body`] for the best instruction set the CPU has.
    fn histogram(
        pass: &TrimPass,
        dtype: FloatDtype,
        input: &[u8],
        base: &[u8],
        hist: &mut [u64],
    );
    ["avx512f"] => histogram_body,
    ["avx2"] => histogram_body,
    _ => histogram_body,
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
    /// [`key_bits`]), keeping the largest `share` of them (a density in (0, 1], or a
    /// [`TrimShare`]).
    pub fn new(
        key_bits: u32,
        numel: u64,
        share: impl Into<TrimShare>,
    ) -> Result<TrimFinder, MathError> {
        let share = share.into();
        share.check()?;
        if key_bits != 32 && key_bits != 64 {
            return Err(MathError::Protocol(
                "TrimFinder keys are 32 or 64 bits wide",
            ));
        }
        let keep = share.keep(numel);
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

    /// Keys computed elsewhere ([`TrimPass::histogram_keys`]), in this thread.
    pub fn feed_keys(&mut self, keys: &[i64]) -> Result<(), MathError> {
        let pass = self.pass()?;
        self.fed += pass.histogram_keys(keys, &mut self.hist)?;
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
