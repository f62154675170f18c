//! The tar format as codebook archives use it: POSIX ustar members that are regular files,
//! written and read in 512-byte blocks, so that `tar -tvf` lists an archive and `tar -xf`
//! unpacks it.
//!
//! Writing: [`header`] for each member, its bytes, [`padding`] to the next block, and
//! [`END`] after the last. Sizes of 8 GiB and more use the base-256 size field that GNU tar and
//! bsdtar read. Every member has mode 0644, owner 0 and time 0, so the same codebook state
//! always gives the same bytes.
//!
//! Reading: [`Reader`] is fed the archive in pieces of any size and tells a [`Visitor`] where
//! each member starts, its bytes and its end. It accepts only what it could have written:
//! regular files with a valid checksum and a plain name; links, directories, extended headers
//! and anything after the end marker but zero blocks are errors, and an archive that stops
//! before its end marker is incomplete ([`Reader::finish`]).

pub const BLOCK: usize = 512;

/// The end of an archive: two zero blocks.
pub const END: [u8; 2 * BLOCK] = [0; 2 * BLOCK];

/// Zeros accepted after the end marker: tar pads an archive to a whole record (20 blocks), so
/// an upload that goes on with zeros beyond that is refused rather than read forever.
const MAX_TRAILING_ZEROS: u64 = 20 * BLOCK as u64;

/// Largest size the 11 octal digits of the ustar size field hold.
const MAX_OCTAL_SIZE: u64 = (1 << 33) - 1;

const NAME: std::ops::Range<usize> = 0..100;
const MODE: std::ops::Range<usize> = 100..108;
const UID: std::ops::Range<usize> = 108..116;
const GID: std::ops::Range<usize> = 116..124;
const SIZE: std::ops::Range<usize> = 124..136;
const MTIME: std::ops::Range<usize> = 136..148;
const CHECKSUM: std::ops::Range<usize> = 148..156;
const TYPEFLAG: usize = 156;
const MAGIC: std::ops::Range<usize> = 257..265;
const PREFIX: std::ops::Range<usize> = 345..500;

/// How a member name is written: all of it in the name field (at most 100 bytes), or else
/// split at the last `/` that fits into the prefix field (at most 155) and the name field, as ustar does; None
/// for a name that fits neither way.
pub fn split_name(name: &str) -> Option<(&str, &str)> {
    if name.len() <= NAME.len() {
        return Some(("", name));
    }
    let fits = |&(i, _): &(usize, char)| i <= PREFIX.len() && name.len() - i - 1 <= NAME.len();
    let (i, _) = name
        .char_indices()
        .rev()
        .filter(|&(_, c)| c == '/')
        .find(fits)?;
    Some((&name[..i], &name[i + 1..]))
}

/// The header block of a regular file `name` (see [`split_name`]) of `size` bytes.
pub fn header(name: &str, size: u64) -> [u8; BLOCK] {
    let (prefix, rest) = split_name(name).expect("archive member names fit a ustar header");
    let mut h = [0u8; BLOCK];
    h[..rest.len()].copy_from_slice(rest.as_bytes());
    h[PREFIX.start..PREFIX.start + prefix.len()].copy_from_slice(prefix.as_bytes());
    octal(&mut h[MODE], 0o644);
    octal(&mut h[UID], 0);
    octal(&mut h[GID], 0);
    if size <= MAX_OCTAL_SIZE {
        octal(&mut h[SIZE], size);
    } else {
        h[SIZE.start] = 0x80;
        h[SIZE.end - 8..SIZE.end].copy_from_slice(&size.to_be_bytes());
    }
    octal(&mut h[MTIME], 0);
    h[TYPEFLAG] = b'0';
    h[MAGIC].copy_from_slice(b"ustar\x0000");
    seal(&mut h);
    h
}

/// Writes the header's checksum: the sum of its bytes with the checksum field as spaces, as
/// six octal digits, NUL and space (what tar itself writes).
fn seal(h: &mut [u8; BLOCK]) {
    h[CHECKSUM].fill(b' ');
    let sum: u32 = h.iter().map(|&b| u32::from(b)).sum();
    h[CHECKSUM].copy_from_slice(format!("{sum:06o}\0 ").as_bytes());
}

/// Bytes of zeros that follow a member of `size` bytes up to the next block.
pub fn padding(size: u64) -> usize {
    (size.next_multiple_of(BLOCK as u64) - size) as usize
}

/// Bytes a member of `size` bytes takes in the archive: its header, data and padding.
pub fn member_len(size: u64) -> u64 {
    BLOCK as u64 + size.next_multiple_of(BLOCK as u64)
}

/// Writes `value` as zero-padded octal digits and a NUL into `field`.
fn octal(field: &mut [u8], value: u64) {
    let digits = format!("{value:0width$o}\0", width = field.len() - 1);
    field.copy_from_slice(digits.as_bytes());
}

/// What is wrong with an archive, in words for the person who sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct TarError(pub String);

/// A member as its header describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    pub name: String,
    pub size: u64,
}

/// Receives an archive's members as the [`Reader`] finds them.
pub trait Visitor {
    type Error: From<TarError>;
    fn start(&mut self, member: &Member) -> Result<(), Self::Error>;
    fn data(&mut self, bytes: &[u8]) -> Result<(), Self::Error>;
    fn end(&mut self) -> Result<(), Self::Error>;
    /// The end marker was read: there are no more members.
    fn finished(&mut self) -> Result<(), Self::Error>;
}

enum Step {
    /// Collecting a header block (or the first of the end marker's zero blocks).
    Header,
    /// Inside a member's data: bytes left, then padding.
    Data { left: u64, pad: usize },
    /// Inside a member's padding.
    Padding { left: usize },
    /// One zero block read: the next must be zero too.
    SecondZero,
    /// After the end marker: only zero bytes may follow (tar pads to a record).
    Done,
}

/// A push reader of ustar archives (see the module docs).
pub struct Reader {
    step: Step,
    block: Vec<u8>,
    /// Bytes read so far, for messages.
    offset: u64,
    /// Zero bytes read after the end marker.
    trailing: u64,
}

impl Default for Reader {
    fn default() -> Self {
        Reader {
            step: Step::Header,
            block: Vec::with_capacity(BLOCK),
            offset: 0,
            trailing: 0,
        }
    }
}

impl Reader {
    /// Reads `data`, the next piece of the archive.
    pub fn feed<V: Visitor>(&mut self, mut data: &[u8], v: &mut V) -> Result<(), V::Error> {
        while !data.is_empty() {
            let used = self.step(data, v)?;
            self.offset += used as u64;
            data = &data[used..];
        }
        Ok(())
    }

    /// The archive ended: an error unless its end marker was read.
    pub fn finish(&self) -> Result<(), TarError> {
        match self.step {
            Step::Done => Ok(()),
            _ => Err(TarError(format!(
                "the archive ends after {} bytes, before its end marker (two zero blocks): it was cut short",
                self.offset + self.block.len() as u64
            ))),
        }
    }

    /// Takes what the current step needs from the front of `data`; returns how many bytes.
    fn step<V: Visitor>(&mut self, data: &[u8], v: &mut V) -> Result<usize, V::Error> {
        match &mut self.step {
            Step::Data { left, pad } => {
                let take = (*left).min(data.len() as u64) as usize;
                v.data(&data[..take])?;
                *left -= take as u64;
                if *left == 0 {
                    let pad = *pad;
                    v.end()?;
                    self.step = Step::Padding { left: pad };
                }
                Ok(take)
            }
            Step::Padding { left } => {
                let take = (*left).min(data.len());
                *left -= take;
                if *left == 0 {
                    self.step = Step::Header;
                }
                Ok(take)
            }
            Step::Done => {
                if let Some(i) = data.iter().position(|&b| b != 0) {
                    let at = self.offset + i as u64;
                    let msg = format!("the archive has data after its end marker, at byte {at}");
                    return Err(TarError(msg).into());
                }
                self.trailing += data.len() as u64;
                if self.trailing > MAX_TRAILING_ZEROS {
                    return Err(TarError(format!(
                        "the archive goes on with zeros past its end marker for more than {MAX_TRAILING_ZEROS} bytes (tar pads to a record of 10,240 bytes at most)"
                    ))
                    .into());
                }
                Ok(data.len())
            }
            Step::Header | Step::SecondZero => {
                let take = (BLOCK - self.block.len()).min(data.len());
                self.block.extend_from_slice(&data[..take]);
                if self.block.len() == BLOCK {
                    let at = self.offset + take as u64 - BLOCK as u64;
                    self.on_block(at, v)?;
                }
                Ok(take)
            }
        }
    }

    /// A whole block was collected in the header step.
    fn on_block<V: Visitor>(&mut self, at: u64, v: &mut V) -> Result<(), V::Error> {
        let mut block = [0u8; BLOCK];
        block.copy_from_slice(&self.block);
        self.block.clear();
        let zero = block.iter().all(|&b| b == 0);
        match (&self.step, zero) {
            (Step::SecondZero, true) => {
                self.step = Step::Done;
                v.finished()
            }
            (Step::SecondZero, false) => Err(TarError(
                "the archive has a lone zero block where a member's header should be".into(),
            )
            .into()),
            (_, true) => {
                self.step = Step::SecondZero;
                Ok(())
            }
            (_, false) => {
                let member = parse_header(&block)
                    .map_err(|m| TarError(format!("the member header at byte {at} {m}")))?;
                v.start(&member)?;
                self.step = if member.size == 0 {
                    v.end()?;
                    Step::Header
                } else {
                    Step::Data {
                        left: member.size,
                        pad: padding(member.size),
                    }
                };
                Ok(())
            }
        }
    }
}

/// The member a header block describes; the message says what is wrong otherwise.
fn parse_header(h: &[u8; BLOCK]) -> Result<Member, String> {
    let stored = parse_octal(&h[CHECKSUM]).ok_or("has an unreadable checksum field")?;
    let mut sum: u64 = h.iter().map(|&b| u64::from(b)).sum();
    sum = sum - h[CHECKSUM].iter().map(|&b| u64::from(b)).sum::<u64>() + 8 * u64::from(b' ');
    if sum != stored {
        return Err("has a wrong checksum: the archive is corrupted, or not a tar file".into());
    }
    if &h[MAGIC.start..MAGIC.start + 5] != b"ustar" {
        return Err("is not a ustar header: write the archive as POSIX tar".into());
    }
    let name = join_name(&field_str(&h[PREFIX])?, &field_str(&h[NAME])?);
    match h[TYPEFLAG] {
        b'0' | 0 => {}
        t => {
            return Err(format!(
                "names `{name}` of type `{}`; an archive holds regular files only (no links, directories or extended headers)",
                t as char
            ))
        }
    }
    let size = parse_size(&h[SIZE]).ok_or_else(|| format!("of `{name}` has an unreadable size"))?;
    Ok(Member { name, size })
}

fn join_name(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}/{name}")
    }
}

/// A NUL-terminated (or full) text field.
fn field_str(field: &[u8]) -> Result<String, String> {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    String::from_utf8(field[..end].to_vec()).map_err(|_| "has a name that is not UTF-8".into())
}

/// An octal field: digits, optionally led by spaces and ended by NUL or space.
fn parse_octal(field: &[u8]) -> Option<u64> {
    let text = std::str::from_utf8(field).ok()?;
    let digits = text.trim_matches(|c| c == ' ' || c == '\0');
    if digits.is_empty() {
        return None;
    }
    u64::from_str_radix(digits, 8).ok()
}

/// The size field: octal, or base-256 (first byte 0x80, the value big-endian after it).
fn parse_size(field: &[u8]) -> Option<u64> {
    if field[0] == 0x80 {
        let (high, low) = field[1..].split_at(field.len() - 9);
        if high.iter().any(|&b| b != 0) {
            return None;
        }
        return Some(u64::from_be_bytes(low.try_into().ok()?));
    }
    parse_octal(field)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records what the reader reports.
    #[derive(Default)]
    struct Log {
        members: Vec<(Member, Vec<u8>)>,
        finished: bool,
    }

    impl Visitor for Log {
        type Error = TarError;
        fn start(&mut self, m: &Member) -> Result<(), TarError> {
            self.members.push((m.clone(), Vec::new()));
            Ok(())
        }
        fn data(&mut self, b: &[u8]) -> Result<(), TarError> {
            self.members.last_mut().unwrap().1.extend_from_slice(b);
            Ok(())
        }
        fn end(&mut self) -> Result<(), TarError> {
            Ok(())
        }
        fn finished(&mut self) -> Result<(), TarError> {
            self.finished = true;
            Ok(())
        }
    }

    fn archive(members: &[(&str, Vec<u8>)]) -> Vec<u8> {
        let mut out = Vec::new();
        for (name, data) in members {
            out.extend_from_slice(&header(name, data.len() as u64));
            out.extend_from_slice(data);
            out.resize(out.len() + padding(data.len() as u64), 0);
        }
        out.extend_from_slice(&END);
        out
    }

    fn read_in_pieces(bytes: &[u8], piece: usize) -> Result<Log, TarError> {
        let (mut r, mut log) = (Reader::default(), Log::default());
        for p in bytes.chunks(piece) {
            r.feed(p, &mut log)?;
        }
        r.finish()?;
        Ok(log)
    }

    fn sample() -> Vec<(&'static str, Vec<u8>)> {
        vec![
            ("codebook.json", b"{\"a\": 1}".to_vec()),
            ("empty", Vec::new()),
            (
                "entries/7/checkpoint.safetensors",
                (0..1500u32).map(|i| i as u8).collect(),
            ),
            ("block", vec![9; BLOCK]),
            (LONG, b"{}".to_vec()),
        ]
    }

    /// A directory's file (97 bytes of name) under its folder: over 100 bytes in all.
    const LONG: &str =
        "entries/12/files/tokenizer-with-a-name-long-enough-that-its-member-needs-the-ustar-prefix-field-of-the-header.json";

    #[test]
    fn members_come_back_whole_whatever_the_pieces() {
        let members = sample();
        let bytes = archive(&members);
        for piece in [1, 7, 511, 512, 513, 4096, bytes.len()] {
            let log = read_in_pieces(&bytes, piece).unwrap();
            assert!(log.finished);
            let got: Vec<(String, u64, Vec<u8>)> = log
                .members
                .into_iter()
                .map(|(m, d)| (m.name, m.size, d))
                .collect();
            let want: Vec<(String, u64, Vec<u8>)> = members
                .iter()
                .map(|(n, d)| (n.to_string(), d.len() as u64, d.clone()))
                .collect();
            assert_eq!(got, want, "piece {piece}");
        }
    }

    #[test]
    fn system_tar_lists_what_was_written() {
        let Ok(out) = std::process::Command::new("tar").arg("--version").output() else {
            // No tar binary: the other tests still check the format by hand.
            return;
        };
        assert!(out.status.success());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.tar");
        std::fs::write(&path, archive(&sample())).unwrap();
        let out = std::process::Command::new("tar")
            .arg("-tvf")
            .arg(&path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let listing = String::from_utf8(out.stdout).unwrap();
        let lines: Vec<&str> = listing.lines().collect();
        assert_eq!(lines.len(), 5, "{listing}");
        assert!(LONG.len() > 100 && lines[4].ends_with(LONG), "{listing}");
        assert!(
            lines[2].contains(" 1500 ") && lines[2].ends_with("entries/7/checkpoint.safetensors"),
            "{listing}"
        );
        assert!(lines[0].starts_with("-rw-r--r--"), "{listing}");
    }

    #[test]
    fn sizes_past_the_octal_field_use_base_256() {
        let size = (1u64 << 33) + 5;
        let h = header("big", size);
        assert_eq!(h[SIZE.start], 0x80);
        assert_eq!(
            parse_header(&h).unwrap(),
            Member {
                name: "big".into(),
                size
            }
        );
        let small = header("small", MAX_OCTAL_SIZE);
        assert_eq!(&small[SIZE], b"77777777777\0");
        assert_eq!(parse_header(&small).unwrap().size, MAX_OCTAL_SIZE);
    }

    #[test]
    fn a_cut_or_corrupted_archive_is_refused() {
        let bytes = archive(&sample());
        // Cut anywhere before the end marker is complete.
        for cut in [0, 100, 512, 1000, bytes.len() - BLOCK - 1, bytes.len() - 1] {
            let err = read_in_pieces(&bytes[..cut], 300)
                .err()
                .expect("cut archive");
            assert!(err.0.contains("cut short"), "{cut}: {}", err.0);
        }
        // A flipped byte in a header.
        let mut bad = bytes.clone();
        bad[3] ^= 1;
        let err = read_in_pieces(&bad, 512).err().unwrap();
        assert!(
            err.0.contains("checksum") && err.0.contains("byte 0"),
            "{}",
            err.0
        );
        // Data after the end marker.
        let mut trailing = bytes.clone();
        trailing.extend_from_slice(&[0, 0, 1]);
        let err = read_in_pieces(&trailing, 512).err().unwrap();
        assert!(err.0.contains("after its end marker"), "{}", err.0);
        // Zero padding after the end marker (tar pads to a record) is fine, up to a record.
        let mut padded = bytes.clone();
        padded.resize(bytes.len() + 18 * BLOCK, 0);
        assert!(read_in_pieces(&padded, 512).unwrap().finished);
        padded.resize(bytes.len() + 21 * BLOCK, 0);
        let err = read_in_pieces(&padded, 512).err().unwrap();
        assert!(err.0.contains("zeros past its end marker"), "{}", err.0);
    }

    #[test]
    fn only_regular_files_are_members() {
        for flag in [b'1', b'2', b'5', b'x', b'g', b'L'] {
            let mut h = header("link", 0);
            h[TYPEFLAG] = flag;
            seal(&mut h);
            let mut bytes = h.to_vec();
            bytes.extend_from_slice(&END);
            let err = read_in_pieces(&bytes, 512).err().unwrap();
            assert!(err.0.contains("regular files only"), "{}", err.0);
        }
    }

    #[test]
    fn long_names_split_at_a_slash_or_do_not_fit() {
        assert_eq!(split_name("a/b"), Some(("", "a/b")));
        let (prefix, name) = split_name(LONG).unwrap();
        assert_eq!((prefix, name.len()), ("entries/12/files", 97));
        let file = "f".repeat(101);
        assert_eq!(split_name(&format!("entries/1/files/{file}")), None);
        assert_eq!(split_name(&"x".repeat(120)), None);
    }

    #[test]
    fn a_prefixed_name_is_joined() {
        let mut h = header("checkpoint.safetensors", 3);
        h[PREFIX.start..PREFIX.start + 9].copy_from_slice(b"entries/2");
        seal(&mut h);
        assert_eq!(
            parse_header(&h).unwrap().name,
            "entries/2/checkpoint.safetensors"
        );
    }
}
