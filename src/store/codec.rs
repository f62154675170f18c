//! The chunk codec: lossless compression of a chunk, alone or against a reference chunk.
//!
//! Checkpoints of one adaptation run differ from one step to the next in the low bits of every
//! weight, so chunk deduplication saves nothing and a general compressor little (float bytes
//! look random to it). What works is to expose the structure first:
//! - **delta**: each element's integer view minus the reference's (wrapping), zigzagged so that
//!   small differences of either sign become small numbers: a weight that moved by a few
//!   hundred ulps leaves one or two busy low bytes and zeros above;
//! - **byte planes**: the first bytes of all elements, then the second bytes, and so on, so the
//!   zero (or nearly constant sign and exponent) planes are long runs;
//! - then zstd.
//!
//! Integer subtraction beats XOR here (measured on F32 trajectories, docs/PERFORMANCE.md): a
//! carry that flips many bits under XOR is a difference of one under subtraction.
//!
//! A **frame** is what is stored for an encoded chunk:
//!
//! | bytes | field |
//! |---|---|
//! | 8 | [`MAGIC`] |
//! | 1 | frame version (1) |
//! | 1 | codec: 0 the bytes as they are, 1 byte planes + zstd, 2 delta + byte planes + zstd |
//! | 1 | element width in bytes (1, 2, 4 or 8) |
//! | 1 | number of references n (0 to [`MAX_DEPTH`]) |
//! | 8 | decoded length, little-endian |
//! | 32 n | the references: the chunk this one is a delta of first, then what that one needs |
//! | rest | the payload |
//!
//! A chunk is named by the hash of its *decoded* bytes, whatever its stored form. Frames are
//! told from raw chunks by their first 8 bytes, which read as NaN in every float dtype
//! (F16, BF16, F32 and F64), so no finite float chunk starts with them. A raw chunk that does
//! (integer or 8-bit float data) is stored inside a codec-0 frame, so every stored file that
//! starts with the magic is a frame. Chunks written before frames existed (storage format 1)
//! were checked for it when the format was upgraded (`store::migrate`).
//!
//! The chain of references is bounded: a frame lists everything it needs, at most
//! [`MAX_DEPTH`] chunks, so no read decodes more than that many frames before its own.

mod planes;

use super::ChunkId;
use planes::{from_planes, to_planes};

/// The first bytes of every frame: NaN as F16, BF16, F32 and F64 read from its start.
pub const MAGIC: [u8; 8] = [0xFF, 0xFF, 0xFF, 0xFF, b'C', b'M', 0xFF, 0xFF];
const VERSION: u8 = 1;
/// The most references one frame may need (its chain of deltas, the reference first).
pub const MAX_DEPTH: usize = 4;
const FIXED: usize = 8 + 4 + 8;

/// zstd's level: level 1 compresses the near-random low planes at disk speed; higher levels
/// gain under 2% of the stored size on F32 trajectories at a third of the speed or less
/// (measured, docs/PERFORMANCE.md).
const LEVEL: i32 = 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    Stored = 0,
    Planes = 1,
    Delta = 2,
}

/// What a frame's header says.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameInfo {
    pub codec: Codec,
    pub width: usize,
    pub decoded_len: u64,
    /// The chunk this one is a delta of, then the chunks that one needs; empty unless `Delta`.
    pub deps: Vec<ChunkId>,
    /// Where the payload starts.
    pub payload_at: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("not a frame: {0}")]
    Invalid(String),
    #[error("the reference given is not the one the frame was encoded against")]
    WrongReference,
}

/// True when `stored` starts like a frame (see the module's doc).
pub fn is_frame(stored: &[u8]) -> bool {
    stored.starts_with(&MAGIC)
}

/// How many bytes of a stored chunk [`parse`] needs at most.
pub const HEADER_MAX: usize = FIXED + 32 * MAX_DEPTH;

/// Reads a frame's header.
pub fn parse(stored: &[u8]) -> Result<FrameInfo, CodecError> {
    let bad = |m: &str| CodecError::Invalid(m.to_string());
    if !is_frame(stored) || stored.len() < FIXED {
        return Err(bad("no frame header"));
    }
    if stored[8] != VERSION {
        return Err(bad("unknown frame version"));
    }
    let codec = match stored[9] {
        0 => Codec::Stored,
        1 => Codec::Planes,
        2 => Codec::Delta,
        _ => return Err(bad("unknown codec")),
    };
    let width = stored[10] as usize;
    let n = stored[11] as usize;
    if !matches!(width, 1 | 2 | 4 | 8) || n > MAX_DEPTH || (n > 0) != (codec == Codec::Delta) {
        return Err(bad("inconsistent frame header"));
    }
    let decoded_len = u64::from_le_bytes(stored[12..20].try_into().expect("8 bytes"));
    let payload_at = FIXED + 32 * n;
    let deps = stored
        .get(FIXED..payload_at)
        .ok_or_else(|| bad("truncated references"))?
        .chunks_exact(32)
        .map(|c| ChunkId(c.try_into().expect("32 bytes")))
        .collect();
    Ok(FrameInfo {
        codec,
        width,
        decoded_len,
        deps,
        payload_at,
    })
}

fn header(codec: Codec, width: usize, len: usize, deps: &[ChunkId]) -> Vec<u8> {
    let mut out = Vec::with_capacity(FIXED + 32 * deps.len() + len / 2);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&[VERSION, codec as u8, width as u8, deps.len() as u8]);
    out.extend_from_slice(&(len as u64).to_le_bytes());
    for d in deps {
        out.extend_from_slice(&d.0);
    }
    out
}

/// `data` in a codec-0 frame: for a raw chunk that starts with [`MAGIC`].
pub fn stored(data: &[u8]) -> Vec<u8> {
    let mut out = header(Codec::Stored, 1, data.len(), &[]);
    out.extend_from_slice(data);
    out
}

/// A reference to encode against: its id, its decoded bytes and the references it needs
/// (its own frame's `deps`).
pub struct Reference<'a> {
    pub id: ChunkId,
    pub bytes: &'a [u8],
    pub deps: &'a [ChunkId],
}

/// `data` (elements of `width` bytes) as a frame: against `reference` when one is given (it must
/// be as long as `data` and need fewer than [`MAX_DEPTH`] references itself), else byte planes
/// alone.
pub fn encode(data: &[u8], width: usize, reference: Option<&Reference>) -> Vec<u8> {
    assert!(matches!(width, 1 | 2 | 4 | 8), "element width {width}");
    if let Some(r) = reference {
        assert!(r.bytes.len() == data.len() && r.deps.len() < MAX_DEPTH);
    }
    let transformed = to_planes(data, reference.map(|r| r.bytes), width);
    let (codec, deps) = match reference {
        Some(r) => {
            let mut deps = vec![r.id];
            deps.extend_from_slice(r.deps);
            (Codec::Delta, deps)
        }
        None => (Codec::Planes, Vec::new()),
    };
    let mut out = header(codec, width, data.len(), &deps);
    let packed = zstd::bulk::compress(&transformed, LEVEL).expect("zstd compresses any input");
    out.extend_from_slice(&packed);
    out
}

/// The bytes `stored` decodes to; `reference` is the decoded bytes of its first reference
/// (`deps[0]`) when it is a delta.
pub fn decode(stored: &[u8], reference: Option<&[u8]>) -> Result<Vec<u8>, CodecError> {
    let mut out = Vec::new();
    decode_into(stored, reference, &mut Scratch::default(), &mut out)?;
    Ok(out)
}

/// What decoding needs besides its input and output, kept between decodes: zstd's context and
/// the buffer it decompresses into. A fresh 4 MiB buffer costs a page fault and the zeroing of
/// each page, on this kind of VM more than the decoding itself (docs/PERFORMANCE.md).
#[derive(Default)]
pub struct Scratch {
    zstd: Option<zstd::bulk::Decompressor<'static>>,
    planar: Vec<u8>,
}

/// [`decode`] into `out`, which then holds the decoded bytes alone (its allocation is reused
/// when large enough; after an error it holds anything).
pub fn decode_into(
    stored: &[u8],
    reference: Option<&[u8]>,
    scratch: &mut Scratch,
    out: &mut Vec<u8>,
) -> Result<(), CodecError> {
    let info = parse(stored)?;
    let payload = &stored[info.payload_at..];
    let len = usize::try_from(info.decoded_len)
        .map_err(|_| CodecError::Invalid("decoded length too large".into()))?;
    if info.codec == Codec::Stored {
        if payload.len() != len {
            return Err(CodecError::Invalid("stored length mismatch".into()));
        }
        out.clear();
        out.extend_from_slice(payload);
        return Ok(());
    }
    let reference = match info.codec {
        Codec::Delta => match reference {
            Some(r) if r.len() == len => Some(r),
            _ => return Err(CodecError::WrongReference),
        },
        _ => None,
    };
    let zstd_err = |e: std::io::Error| CodecError::Invalid(format!("zstd: {e}"));
    let dctx = match &mut scratch.zstd {
        Some(d) => d,
        none => none.insert(zstd::bulk::Decompressor::new().map_err(zstd_err)?),
    };
    // One byte more than the frame claims, so that a payload decoding to more is caught.
    let planar = &mut scratch.planar;
    planar.clear();
    planar.reserve(len + 1);
    dctx.decompress_to_buffer(payload, planar)
        .map_err(zstd_err)?;
    if planar.len() != len {
        return Err(CodecError::Invalid("decoded length mismatch".into()));
    }
    // Every byte is written by the transform, so what `out` held stays until then: a reused
    // buffer of this length is not zeroed again (that was a fifth of a decode's time), and a
    // new one comes zeroed from the allocator without a pass over it.
    if out.capacity() < len {
        *out = vec![0; len];
    } else {
        out.resize(len, 0);
    }
    from_planes(planar, reference, info.width, out);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn round_trip(data: &[u8], width: usize, reference: Option<&[u8]>) -> usize {
        let r = reference.map(|bytes| Reference {
            id: ChunkId::of(bytes),
            bytes,
            deps: &[],
        });
        let frame = encode(data, width, r.as_ref());
        assert!(is_frame(&frame));
        let info = parse(&frame).unwrap();
        assert_eq!(info.decoded_len, data.len() as u64);
        assert_eq!(info.width, width);
        assert_eq!(decode(&frame, reference).unwrap(), data, "width {width}");
        frame.len()
    }

    /// The magic is NaN from its start in every float dtype, so no accepted float chunk (NaN
    /// and infinities are refused at upload) can be mistaken for a frame.
    #[test]
    fn the_magic_is_nan_in_every_float_dtype() {
        let m = MAGIC;
        assert!(f32::from_le_bytes(m[..4].try_into().unwrap()).is_nan());
        assert!(f64::from_le_bytes(m).is_nan());
        assert!(half::f16::from_le_bytes([m[0], m[1]]).is_nan());
        assert!(half::bf16::from_le_bytes([m[0], m[1]]).is_nan());
    }

    #[test]
    fn every_width_round_trips_random_and_adversarial_data() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for width in [1, 2, 4, 8] {
            for len in [0, 1, 7, 8, 1000, 4099] {
                let noise: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
                let zeros = vec![0u8; len];
                let ones = vec![0xFFu8; len];
                for (a, b) in [
                    (&noise, &zeros),
                    (&zeros, &noise),
                    (&ones, &zeros),
                    (&noise, &ones),
                ] {
                    round_trip(a, width, None);
                    round_trip(a, width, Some(b));
                }
            }
        }
    }

    /// Denormals, ±0, sign flips against the reference and the extremes of the integer view
    /// (where zigzag and wrapping meet): all decode exactly.
    #[test]
    fn float_edge_cases_round_trip_against_a_reference() {
        let xs: Vec<f32> = vec![
            0.0,
            -0.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            f32::MAX,
            f32::MIN,
            1.0,
            -1.0,
            3.5,
            -3.5,
        ];
        let rs: Vec<f32> = xs.iter().rev().map(|x| -x).collect();
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        round_trip(&bytes(&xs), 4, Some(&bytes(&rs)));
        let xd: Vec<u8> = [0.0f64, -0.0, 5e-324, f64::MAX, f64::MIN, -2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let mut rd = xd.clone();
        rd.reverse();
        round_trip(&xd, 8, Some(&rd));
        let ext: Vec<u8> = [0u32, u32::MAX, 1 << 31, (1 << 31) - 1]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let mut swapped = ext.clone();
        swapped.rotate_left(4);
        round_trip(&ext, 4, Some(&swapped));
    }

    /// The structure the codec is for: small moves of every weight against the reference
    /// compress far below the plain bytes; incompressible noise costs only the header.
    #[test]
    fn small_moves_compress_and_noise_does_not_grow() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let n = 1 << 18;
        let base: Vec<f32> = (0..n).map(|_| rng.gen_range(-0.05f32..0.05)).collect();
        let moved: Vec<f32> = base
            .iter()
            .map(|w| w * (1.0 + 1e-5 * rng.gen_range(-1.7f32..1.7)))
            .collect();
        let b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (base, moved) = (b(&base), b(&moved));
        let against = round_trip(&moved, 4, Some(&base));
        let alone = round_trip(&moved, 4, None);
        assert!(
            against * 100 < moved.len() * 40,
            "{against} of {}",
            moved.len()
        );
        assert!(alone < moved.len(), "byte planes alone also save a little");
        let noise: Vec<u8> = (0..n * 4).map(|_| rng.gen()).collect();
        let framed = round_trip(&noise, 4, None);
        assert!(framed <= noise.len() + HEADER_MAX + 1024, "{framed}");
    }

    /// The payload is the transform the frame format names, computed here element by element
    /// with u128 arithmetic: byte k of element i's zigzag(x - r) (mod 2^(8 width)) at
    /// k n + i, a partial tail XORed at the end. Frames written before stay readable.
    #[test]
    fn the_payload_is_the_documented_transform() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for width in [1usize, 2, 4, 8] {
            for len in [0usize, 3, 8, 4096 * 3 + 5, 70_001] {
                let data: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
                let r: Vec<u8> = data
                    .iter()
                    .map(|&b| if rng.gen_bool(0.3) { rng.gen() } else { b })
                    .collect();
                for reference in [None, Some(&r)] {
                    let want =
                        planes::tests::planes_by_hand(&data, reference.map(Vec::as_slice), width);
                    let rf = reference.map(|bytes| Reference {
                        id: ChunkId::of(bytes),
                        bytes,
                        deps: &[],
                    });
                    let frame = encode(&data, width, rf.as_ref());
                    let info = parse(&frame).unwrap();
                    let payload =
                        zstd::bulk::decompress(&frame[info.payload_at..], len + 1).unwrap();
                    assert!(payload == want, "width {width} len {len}");
                    let back = decode(&frame, reference.map(Vec::as_slice)).unwrap();
                    assert!(back == data, "width {width} len {len}");
                }
            }
        }
    }

    #[test]
    fn wrong_or_missing_references_and_damaged_frames_are_errors() {
        let data: Vec<u8> = (0..4096u32)
            .flat_map(|i| (i as f32).to_le_bytes())
            .collect();
        let r: Vec<u8> = vec![0u8; data.len()];
        let reference = Reference {
            id: ChunkId::of(&r),
            bytes: &r,
            deps: &[],
        };
        let frame = encode(&data, 4, Some(&reference));
        assert_eq!(parse(&frame).unwrap().deps, vec![reference.id]);
        assert!(matches!(
            decode(&frame, None),
            Err(CodecError::WrongReference)
        ));
        assert!(matches!(
            decode(&frame, Some(&r[1..])),
            Err(CodecError::WrongReference)
        ));
        assert!(decode(&frame[..frame.len() - 3], Some(&r)).is_err());
        let mut bad = frame.clone();
        bad[9] = 7;
        assert!(parse(&bad).is_err());
        assert!(parse(&data).is_err(), "raw bytes are not a frame");
        let s = stored(&MAGIC);
        assert_eq!(decode(&s, None).unwrap(), MAGIC);
    }
}
