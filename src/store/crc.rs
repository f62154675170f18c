//! A chunk's CRC32C in four lanes: the cheap fingerprint that [`super::RecentlyVerified`]
//! takes when a chunk's BLAKE3 hash is checked, and compares on the chunk's later re-checks.
//!
//! The bytes' 8-byte words go round-robin to four CRC32C (Castagnoli) registers: word i to
//! lane i mod 4. The four `crc32` instructions of each 32-byte group do not wait on one another,
//! where one register over all the bytes would wait on the instruction's latency at every word:
//! that matters where the instruction issues every cycle with a latency of three (Intel's
//! documented figures). On the project's AMD EPYC test machine it issues about every third
//! cycle, and one lane and four both ran at 4.7-4.8 GB/s on L2-resident data (BLAKE3: 1.1-1.2).
//! The bytes after the last whole group go to lane 0, one by one. Each lane is a standard
//! CRC32C (initial value and final xor all ones) of the bytes it was given; the lanes are not
//! combined into the CRC32C of the whole, since the value is only ever compared with one taken
//! the same way. The result does not depend on how the bytes were split into pieces.
//!
//! On x86-64 with SSE4.2 (every x86-64 server of the last fifteen years) the lanes use the
//! `crc32` instruction, chosen at run time; elsewhere a table does one byte at a time.

/// The four lanes packed: lane l in bits 32l..32l + 32.
pub type Crc = u128;

/// CRC32C's polynomial, bit-reflected.
const POLY: u32 = 0x82f6_3b78;

const GROUP: usize = 32;

/// The byte-at-a-time table.
static TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = i as u32;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ POLY
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
};

fn byte(crc: u32, b: u8) -> u32 {
    TABLE[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8)
}

/// Four CRC32C lanes fed piece by piece.
#[derive(Clone)]
pub struct Crc4 {
    lanes: [u32; 4],
    /// The start of a group that a piece ended inside.
    carry: [u8; GROUP],
    carried: usize,
}

impl Default for Crc4 {
    fn default() -> Crc4 {
        Crc4 {
            lanes: [!0; 4],
            carry: [0; GROUP],
            carried: 0,
        }
    }
}

impl Crc4 {
    pub fn update(&mut self, mut data: &[u8]) {
        if self.carried > 0 {
            let take = (GROUP - self.carried).min(data.len());
            self.carry[self.carried..self.carried + take].copy_from_slice(&data[..take]);
            self.carried += take;
            data = &data[take..];
            if self.carried < GROUP {
                return;
            }
            let carry = self.carry;
            groups(&mut self.lanes, &carry);
            self.carried = 0;
        }
        let whole = data.len() - data.len() % GROUP;
        groups(&mut self.lanes, &data[..whole]);
        let rest = &data[whole..];
        self.carry[..rest.len()].copy_from_slice(rest);
        self.carried = rest.len();
    }

    /// The lanes of `data` at once.
    pub fn of(data: &[u8]) -> Crc {
        let mut crc = Crc4::default();
        crc.update(data);
        crc.finish()
    }

    pub fn finish(&self) -> Crc {
        let mut lanes = self.lanes;
        for &b in &self.carry[..self.carried] {
            lanes[0] = byte(lanes[0], b);
        }
        lanes
            .iter()
            .enumerate()
            .fold(0, |crc, (l, &lane)| crc | ((!lane as u128) << (32 * l)))
    }
}

/// Feeds whole groups (`data.len()` a multiple of [`GROUP`]).
fn groups(lanes: &mut [u32; 4], data: &[u8]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("sse4.2") {
        // SAFETY: the CPU has SSE4.2, checked just above.
        unsafe { groups_sse42(lanes, data) };
        return;
    }
    groups_portable(lanes, data);
}

fn groups_portable(lanes: &mut [u32; 4], data: &[u8]) {
    for group in data.chunks_exact(GROUP) {
        for (lane, word) in lanes.iter_mut().zip(group.chunks_exact(8)) {
            *lane = word.iter().fold(*lane, |crc, &b| byte(crc, b));
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse4.2")]
fn groups_sse42(lanes: &mut [u32; 4], data: &[u8]) {
    use std::arch::x86_64::_mm_crc32_u64;
    let word = |g: &[u8], l: usize| u64::from_le_bytes(g[8 * l..8 * l + 8].try_into().unwrap());
    let [mut a, mut b, mut c, mut d] = lanes.map(u64::from);
    for g in data.chunks_exact(GROUP) {
        // The instruction takes a word's bytes from the lowest, as `byte` does one by one.
        a = _mm_crc32_u64(a, word(g, 0));
        b = _mm_crc32_u64(b, word(g, 1));
        c = _mm_crc32_u64(c, word(g, 2));
        d = _mm_crc32_u64(d, word(g, 3));
    }
    *lanes = [a as u32, b as u32, c as u32, d as u32];
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// CRC32C bit by bit, from the polynomial: the definition, written apart from the table.
    fn crc32c_bitwise(bytes: impl IntoIterator<Item = u8>) -> u32 {
        let mut crc = !0u32;
        for b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0x82f6_3b78
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    /// The lanes as the module's doc defines them, each lane's bytes gathered and run through
    /// the bitwise CRC32C.
    fn lanes_by_definition(data: &[u8]) -> Crc {
        let whole = data.len() - data.len() % GROUP;
        let mut out = 0u128;
        for l in 0..4 {
            let mut mine: Vec<u8> = data[..whole]
                .chunks_exact(8)
                .skip(l)
                .step_by(4)
                .flatten()
                .copied()
                .collect();
            if l == 0 {
                mine.extend_from_slice(&data[whole..]);
            }
            out |= (crc32c_bitwise(mine) as u128) << (32 * l);
        }
        out
    }

    fn of_pieces(data: &[u8], cuts: &[usize]) -> Crc {
        let mut crc = Crc4::default();
        let mut at = 0;
        for &cut in cuts {
            crc.update(&data[at..cut]);
            at = cut;
        }
        crc.update(&data[at..]);
        crc.finish()
    }

    /// Under one group everything is lane 0's: the standard CRC32C check value of "123456789".
    #[test]
    fn a_short_input_is_the_standard_crc32c() {
        let mut crc = Crc4::default();
        crc.update(b"123456789");
        assert_eq!(crc.finish() as u32, 0xe306_9283);
        assert_eq!(
            crc.finish() >> 32,
            0,
            "the other lanes: the CRC32C of nothing"
        );
    }

    /// Every length around the group and word sizes, random data and runs of one byte, split
    /// into random pieces: the definition's value, by both the instruction and the table.
    #[test]
    fn lanes_match_their_definition_however_the_bytes_are_split() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut lengths: Vec<usize> = (0..200).collect();
        lengths.extend([1023, 1024, 1025, 4096 + 7, 131_072, 131_072 + 31]);
        for len in lengths {
            for fill in [None, Some(0u8), Some(0xff)] {
                let data: Vec<u8> = (0..len)
                    .map(|_| fill.unwrap_or_else(|| rng.gen()))
                    .collect();
                let want = lanes_by_definition(&data);
                assert_eq!(of_pieces(&data, &[]), want, "length {len}");
                let mut cuts: Vec<usize> = (0..rng.gen_range(1..6))
                    .map(|_| rng.gen_range(0..=len))
                    .collect();
                cuts.sort();
                assert_eq!(of_pieces(&data, &cuts), want, "length {len}, cuts {cuts:?}");
                let whole = len - len % GROUP;
                let mut lanes = [!0u32; 4];
                groups_portable(&mut lanes, &data[..whole]);
                let mut crc = Crc4 {
                    lanes,
                    ..Crc4::default()
                };
                crc.update(&data[whole..]);
                assert_eq!(crc.finish(), want, "the table's copy, length {len}");
            }
        }
    }

    /// Any one flipped bit, and two words swapped between lanes, change the value.
    #[test]
    fn changes_change_the_value() {
        let data: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
            .collect();
        let want = of_pieces(&data, &[]);
        for bit in (0..data.len() * 8).step_by(97) {
            let mut bad = data.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            assert_ne!(of_pieces(&bad, &[]), want, "bit {bit}");
        }
        let mut swapped = data.clone();
        swapped.copy_within(0..8, 8);
        swapped[..8].copy_from_slice(&data[8..16]);
        assert_ne!(of_pieces(&swapped, &[]), want);
    }
}
