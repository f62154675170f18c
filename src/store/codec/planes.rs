//! The transform under the chunk codec's zstd (see `codec`): elements to byte planes, each
//! element first replaced by its zigzagged difference from the reference's when there is one,
//! and back.
//!
//! Both directions work on steps of [`STEP`] elements, the element width known at compile
//! time: a step's bytes are gathered into (or scattered from) `STEP` integers, which LLVM turns
//! into widening loads, shifts and ORs (or narrowing packs) over whole vectors; the zigzag and
//! the reference's add or subtract are done on those integers in the same pass, so each byte
//! is read and written once. The elements after the last whole step take the same operations
//! one at a time.
//!
//! The code is compiled twice: for the baseline (SSE2 on x86-64) and with AVX2, picked at run
//! time (`is_x86_feature_detected!`, a cached load). Integer operations only, so both copies
//! give the same bytes (`tests::avx2_and_baseline_give_the_same_bytes`). Storage may not use
//! `math::simd::dispatch!` (the layering keeps `store` apart from `math`), so the two copies
//! are picked here by hand.

/// Elements per step: 32 bytes of each plane, one AVX2 vector.
const STEP: usize = 32;

macro_rules! per_width {
    ($width:expr, $f:ident, $($arg:expr),*) => {
        match $width {
            1 => $f::<1, u8>($($arg),*),
            2 => $f::<2, u16>($($arg),*),
            4 => $f::<4, u32>($($arg),*),
            8 => $f::<8, u64>($($arg),*),
            w => unreachable!("element width {w}"),
        }
    };
}

/// The elements of `data` (of `width` bytes) as byte planes, each element first replaced by
/// its zigzagged difference from `reference`'s when one is given (wrapping, in the integer
/// view); a tail shorter than one element stays at the end, XORed with the reference's.
pub(super) fn to_planes(data: &[u8], reference: Option<&[u8]>, width: usize) -> Vec<u8> {
    let mut out = vec![0u8; data.len()];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        unsafe { to_planes_avx2(data, reference, width, &mut out) };
        return out;
    }
    to_planes_baseline(data, reference, width, &mut out);
    out
}

/// The inverse of [`to_planes`]: `planar` back to elements, the reference added back, into
/// `out` (as long as `planar`; every byte of it is written).
pub(super) fn from_planes(planar: &[u8], reference: Option<&[u8]>, width: usize, out: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        unsafe { from_planes_avx2(planar, reference, width, out) };
        return;
    }
    from_planes_baseline(planar, reference, width, out);
}

fn to_planes_baseline(data: &[u8], reference: Option<&[u8]>, width: usize, out: &mut [u8]) {
    per_width!(width, to_planes_as, data, reference, out)
}

fn from_planes_baseline(planar: &[u8], reference: Option<&[u8]>, width: usize, out: &mut [u8]) {
    per_width!(width, from_planes_as, planar, reference, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn to_planes_avx2(data: &[u8], reference: Option<&[u8]>, width: usize, out: &mut [u8]) {
    per_width!(width, to_planes_as, data, reference, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn from_planes_avx2(planar: &[u8], reference: Option<&[u8]>, width: usize, out: &mut [u8]) {
    per_width!(width, from_planes_as, planar, reference, out)
}

trait Lanes: Copy + Default {
    fn from_bytes<const W: usize>(b: &[u8]) -> Self;
    fn from_plane_bytes<const W: usize>(b: [u8; W]) -> Self;
    fn byte(self, i: usize) -> u8;
    fn write<const W: usize>(self, to: &mut [u8]);
    fn sub(self, o: Self) -> Self;
    fn add(self, o: Self) -> Self;
    fn zigzag(self) -> Self;
    fn unzigzag(self) -> Self;
}

macro_rules! lanes {
    ($u:ty, $i:ty) => {
        impl Lanes for $u {
            /// The element in the first `W` bytes of `b` (little-endian).
            #[inline(always)]
            fn from_bytes<const W: usize>(b: &[u8]) -> Self {
                <$u>::from_le_bytes(b[..W].try_into().expect("W bytes"))
            }
            /// The element whose byte k is `b[k]`.
            #[inline(always)]
            fn from_plane_bytes<const W: usize>(b: [u8; W]) -> Self {
                let mut x: $u = 0;
                for (k, byte) in b.into_iter().enumerate() {
                    x |= (byte as $u) << (8 * k);
                }
                x
            }
            #[inline(always)]
            fn byte(self, i: usize) -> u8 {
                (self >> (8 * i)) as u8
            }
            #[inline(always)]
            fn write<const W: usize>(self, to: &mut [u8]) {
                to[..W].copy_from_slice(&self.to_le_bytes());
            }
            #[inline(always)]
            fn sub(self, o: Self) -> Self {
                self.wrapping_sub(o)
            }
            #[inline(always)]
            fn add(self, o: Self) -> Self {
                self.wrapping_add(o)
            }
            #[inline(always)]
            fn zigzag(self) -> Self {
                (self << 1) ^ (((self as $i) >> (<$u>::BITS - 1)) as $u)
            }
            #[inline(always)]
            fn unzigzag(self) -> Self {
                (self >> 1) ^ (self & 1).wrapping_neg()
            }
        }
    };
}
lanes!(u8, i8);
lanes!(u16, i16);
lanes!(u32, i32);
lanes!(u64, i64);

/// What an element becomes in the planes: its zigzagged difference from the reference's, or
/// itself.
#[inline(always)]
fn forward<U: Lanes, const DELTA: bool>(x: U, r: U) -> U {
    if DELTA {
        x.sub(r).zigzag()
    } else {
        x
    }
}

/// The element a value of the planes stands for: [`forward`] undone.
#[inline(always)]
fn back<U: Lanes, const DELTA: bool>(v: U, r: U) -> U {
    if DELTA {
        r.add(v.unzigzag())
    } else {
        v
    }
}

#[inline(always)]
fn to_planes_as<const W: usize, U: Lanes>(data: &[u8], reference: Option<&[u8]>, out: &mut [u8]) {
    match reference {
        Some(r) => to_planes_steps::<W, U, true>(data, r, out),
        // Without a reference the integer view plays no part; the reference is never read.
        None => to_planes_steps::<W, U, false>(data, data, out),
    }
}

#[inline(always)]
fn to_planes_steps<const W: usize, U: Lanes, const DELTA: bool>(
    data: &[u8],
    reference: &[u8],
    out: &mut [u8],
) {
    if W == 1 && !DELTA {
        out.copy_from_slice(data);
        return;
    }
    let n = data.len() / W;
    let (body, tail) = out.split_at_mut(n * W);
    let mut planes: [&mut [u8]; W] = [(); W].map(|_| &mut [][..]);
    let mut rest = body;
    for p in planes.iter_mut() {
        let (plane, after) = rest.split_at_mut(n);
        *p = plane;
        rest = after;
    }
    let steps = n / STEP;
    let (data_steps, reference_steps) = (&data[..steps * STEP * W], &reference[..steps * STEP * W]);
    for (s, (x, r)) in data_steps
        .chunks_exact(STEP * W)
        .zip(reference_steps.chunks_exact(STEP * W))
        .enumerate()
    {
        let mut v = [U::default(); STEP];
        for (j, v) in v.iter_mut().enumerate() {
            let x = U::from_bytes::<W>(&x[j * W..]);
            let r = U::from_bytes::<W>(&r[j * W..]);
            *v = forward::<U, DELTA>(x, r);
        }
        for (k, plane) in planes.iter_mut().enumerate() {
            let to: &mut [u8; STEP] = (&mut plane[s * STEP..(s + 1) * STEP])
                .try_into()
                .expect("STEP bytes");
            for (t, v) in to.iter_mut().zip(&v) {
                *t = v.byte(k);
            }
        }
    }
    for i in steps * STEP..n {
        let x = U::from_bytes::<W>(&data[i * W..]);
        let r = U::from_bytes::<W>(&reference[i * W..]);
        let v = forward::<U, DELTA>(x, r);
        for (k, plane) in planes.iter_mut().enumerate() {
            plane[i] = v.byte(k);
        }
    }
    for ((t, x), r) in tail.iter_mut().zip(&data[n * W..]).zip(&reference[n * W..]) {
        *t = if DELTA { x ^ r } else { *x };
    }
}

#[inline(always)]
fn from_planes_as<const W: usize, U: Lanes>(
    planar: &[u8],
    reference: Option<&[u8]>,
    out: &mut [u8],
) {
    match reference {
        Some(r) => from_planes_steps::<W, U, true>(planar, r, out),
        // Without a reference `back` never reads it: any slice as long as `planar` will do.
        None => from_planes_steps::<W, U, false>(planar, planar, out),
    }
}

#[inline(always)]
fn from_planes_steps<const W: usize, U: Lanes, const DELTA: bool>(
    planar: &[u8],
    reference: &[u8],
    out: &mut [u8],
) {
    if W == 1 && !DELTA {
        out.copy_from_slice(planar);
        return;
    }
    let n = planar.len() / W;
    let (body, tail) = out.split_at_mut(n * W);
    let planes: [&[u8]; W] = std::array::from_fn(|k| &planar[k * n..(k + 1) * n]);
    let steps = n / STEP;
    let (body_steps, reference_steps) = (
        &mut body[..steps * STEP * W],
        &reference[..steps * STEP * W],
    );
    for (s, (o, r)) in body_steps
        .chunks_exact_mut(STEP * W)
        .zip(reference_steps.chunks_exact(STEP * W))
        .enumerate()
    {
        let p: [&[u8; STEP]; W] = std::array::from_fn(|k| {
            planes[k][s * STEP..(s + 1) * STEP]
                .try_into()
                .expect("STEP bytes")
        });
        for j in 0..STEP {
            let v = U::from_plane_bytes::<W>(std::array::from_fn(|k| p[k][j]));
            let r = U::from_bytes::<W>(&r[j * W..]);
            back::<U, DELTA>(v, r).write::<W>(&mut o[j * W..]);
        }
    }
    for i in steps * STEP..n {
        let v = U::from_plane_bytes::<W>(std::array::from_fn(|k| planes[k][i]));
        let r = U::from_bytes::<W>(&reference[i * W..]);
        back::<U, DELTA>(v, r).write::<W>(&mut body[i * W..]);
    }
    for ((t, p), r) in tail
        .iter_mut()
        .zip(&planar[n * W..])
        .zip(&reference[n * W..])
    {
        *t = if DELTA { p ^ r } else { *p };
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Byte k of element i's value at k n + i, computed one byte at a time with u128
    /// arithmetic: the transform as its doc states it, independent of the code above (the
    /// frame format's test in `codec` checks stored payloads against it too).
    pub(in crate::store) fn planes_by_hand(
        data: &[u8],
        reference: Option<&[u8]>,
        width: usize,
    ) -> Vec<u8> {
        let n = data.len() / width;
        let modulus = 1u128 << (8 * width);
        let value = |b: &[u8]| b.iter().rev().fold(0u128, |v, &x| v << 8 | x as u128);
        let mut want = vec![0u8; data.len()];
        for i in 0..n {
            let x = value(&data[i * width..(i + 1) * width]);
            let v = match reference {
                Some(r) => {
                    let d = (x + modulus - value(&r[i * width..(i + 1) * width])) % modulus;
                    if d < modulus / 2 {
                        2 * d
                    } else {
                        2 * (modulus - d) - 1
                    }
                }
                None => x,
            };
            for k in 0..width {
                want[k * n + i] = (v >> (8 * k)) as u8;
            }
        }
        for t in n * width..data.len() {
            want[t] = data[t] ^ reference.map_or(0, |r| r[t]);
        }
        want
    }

    /// Random bytes, and the cases where zigzag and wrapping meet: every element at zero, at
    /// all ones, at the sign boundary, and references that differ by one either way.
    fn inputs(len: usize, rng: &mut rand::rngs::StdRng) -> Vec<(Vec<u8>, Vec<u8>)> {
        let noise = |rng: &mut rand::rngs::StdRng| (0..len).map(|_| rng.gen()).collect::<Vec<u8>>();
        let (a, b) = (noise(rng), noise(rng));
        let zeros = vec![0u8; len];
        let ones = vec![0xFFu8; len];
        let sign: Vec<u8> = (0..len)
            .map(|i| if i % 8 == 7 { 0x80 } else { 0 })
            .collect();
        let near: Vec<u8> = a
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                if i % 3 == 0 {
                    x.wrapping_add(1)
                } else {
                    x.wrapping_sub(1)
                }
            })
            .collect();
        vec![
            (a.clone(), b),
            (a.clone(), near),
            (zeros.clone(), ones.clone()),
            (ones.clone(), zeros.clone()),
            (sign.clone(), zeros.clone()),
            (zeros, sign.clone()),
            (ones, sign),
            (a.clone(), a),
        ]
    }

    const LENS: [usize; 12] = [
        0,
        1,
        7,
        13,
        31,
        100,
        255,
        257,
        1000,
        4097,
        8 * STEP * 8,
        70_001,
    ];

    /// Both directions, both compiled copies, every width, lengths that are no multiple of a
    /// step or of the element width: the planes are the transform computed by hand, and they
    /// come back to the input.
    #[test]
    fn the_planes_are_the_transform_by_hand_and_come_back() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for width in [1, 2, 4, 8] {
            for len in LENS {
                for (data, r) in inputs(len, &mut rng) {
                    for reference in [None, Some(r.as_slice())] {
                        let want = planes_by_hand(&data, reference, width);
                        let mut planes = vec![0x5Au8; len];
                        to_planes_baseline(&data, reference, width, &mut planes);
                        assert!(planes == want, "baseline, width {width} len {len}");
                        assert!(to_planes(&data, reference, width) == want, "width {width}");
                        let mut back = vec![0xA5u8; len];
                        from_planes_baseline(&want, reference, width, &mut back);
                        assert!(back == data, "baseline, width {width} len {len}");
                        let mut back = vec![0xA5u8; len];
                        from_planes(&want, reference, width, &mut back);
                        assert!(back == data, "width {width} len {len}");
                    }
                }
            }
        }
    }

    /// Where the CPU has AVX2 (the test machine does), its copy against the baseline's on
    /// the same inputs, byte for byte; arbitrary planes too (not only ones an encoder makes).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_and_baseline_give_the_same_bytes() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 on this CPU: only the baseline runs");
            return;
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(12);
        for width in [1, 2, 4, 8] {
            for len in LENS {
                for (data, r) in inputs(len, &mut rng) {
                    for reference in [None, Some(r.as_slice())] {
                        let (mut base, mut fast) = (vec![1u8; len], vec![2u8; len]);
                        to_planes_baseline(&data, reference, width, &mut base);
                        // SAFETY: checked above that the CPU has AVX2.
                        unsafe { to_planes_avx2(&data, reference, width, &mut fast) };
                        assert!(base == fast, "to planes, width {width} len {len}");
                        let (mut base, mut fast) = (vec![1u8; len], vec![2u8; len]);
                        from_planes_baseline(&data, reference, width, &mut base);
                        // SAFETY: as above.
                        unsafe { from_planes_avx2(&data, reference, width, &mut fast) };
                        assert!(base == fast, "from planes, width {width} len {len}");
                    }
                }
            }
        }
    }
}
