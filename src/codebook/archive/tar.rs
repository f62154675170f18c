//! The tar format as codebook archives use it: POSIX ustar members that are regular files,
//! written and read in 512-byte blocks, so that `tar -tvf` lists an archive and `tar -xf`
//! unpacks it.
//!
//! Writing: [`header`] for each member, its bytes, [`padding`] to the next block, and
//! [`END`] after the last. Sizes of 8 GiB and more use the base-256 size field that GNU tar and
//! bsdtar read. Every member has mode 0644, owner 0 and time 0, so the same codebook state
//! always gives the same bytes. A name that fits the ustar fields (100 bytes, or a folder of
//! at most 155 in the prefix field and the rest in 100) is written there alone, as before
//! long names were supported; a longer one (a directory's file names may have 255 bytes) gets
//! a POSIX extended header first (pax, typeflag `x`) holding one `path` record, and the ustar
//! header after it carries the name cut to fit, for readers that know no pax.
//!
//! Reading: [`Reader`] is fed the archive in pieces of any size and tells a [`Visitor`] where
//! each member starts, its bytes and its end. It accepts only what it could have written, and
//! the time and owner records other pax writers add: regular files with a valid checksum and a
//! plain name (relative, no empty, `.` or `..` component, no control character, at most
//! [`MAX_NAME_BYTES`]), each optionally led by one extended header of at most
//! [`MAX_EXTENDED_BYTES`] whose records are well formed (`LENGTH key=value\n`, the length
//! counting the whole record) and name a `path` and nothing else but times and owners, which
//! are ignored. Links, directories, global extended headers, GNU long names and anything after
//! the end marker but zero blocks are errors, and an archive that stops before its end marker
//! is incomplete ([`Reader::finish`]).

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

/// Longest member name read or written: a directory's file name (255 bytes at most) under its
/// folder (`entries/{seq}/files/`) is far below it.
pub const MAX_NAME_BYTES: usize = 1024;

/// Largest extended header read: a `path` record of [`MAX_NAME_BYTES`] and room for the time
/// and owner records other tars add.
pub const MAX_EXTENDED_BYTES: u64 = 8192;

/// Extended header keys read and ignored: an archive's members have no times or owners, but
/// other pax writers add them (GNU tar's `--format=pax` writes `mtime`, `atime` and `ctime`).
const IGNORED_KEYS: [&str; 8] = [
    "atime", "ctime", "mtime", "uid", "gid", "uname", "gname", "comment",
];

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

/// What precedes the bytes of regular file `name` (at most [`MAX_NAME_BYTES`], see
/// [`check_name`]) of `size` bytes: its ustar header block when the name fits one
/// ([`split_name`]), else an extended header member with the name's `path` record and then the
/// ustar block with the name cut to fit.
pub fn header(name: &str, size: u64) -> Vec<u8> {
    if let Some((prefix, rest)) = split_name(name) {
        return ustar(prefix, rest, size, b'0').to_vec();
    }
    let record = record("path", name);
    let file = name.rsplit('/').next().unwrap_or(name);
    let own_name = cut(&format!("PaxHeaders/{file}"), NAME.len()).to_string();
    let mut out = ustar("", &own_name, record.len() as u64, b'x').to_vec();
    out.extend_from_slice(&record);
    out.resize(out.len() + padding(record.len() as u64), 0);
    let (prefix, rest) = match name.rsplit_once('/') {
        Some((folder, file)) if folder.len() <= PREFIX.len() => (folder, file),
        _ => ("", name),
    };
    out.extend_from_slice(&ustar(prefix, cut(rest, NAME.len()), size, b'0'));
    out
}

/// Bytes [`header`] gives for `name`.
pub fn header_len(name: &str) -> u64 {
    match split_name(name) {
        Some(_) => BLOCK as u64,
        None => {
            2 * BLOCK as u64 + (record("path", name).len() as u64).next_multiple_of(BLOCK as u64)
        }
    }
}

/// One extended header record: `LENGTH key=value\n`, LENGTH the record's own bytes in decimal.
fn record(key: &str, value: &str) -> Vec<u8> {
    let rest = key.len() + value.len() + 3; // the space, `=` and the newline
    let mut len = rest + 1;
    while len != rest + len.to_string().len() {
        len = rest + len.to_string().len();
    }
    format!("{len} {key}={value}\n").into_bytes()
}

/// The longest start of `s` of at most `max` bytes that ends on a character boundary.
fn cut(s: &str, max: usize) -> &str {
    let mut end = max.min(s.len());
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

/// A ustar header block of `size` bytes of type `typeflag` (`0` a file, `x` an extended header).
fn ustar(prefix: &str, rest: &str, size: u64, typeflag: u8) -> [u8; BLOCK] {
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
    h[TYPEFLAG] = typeflag;
    h[MAGIC].copy_from_slice(b"ustar\x0000");
    seal(&mut h);
    h
}

/// Whether `name` may be a member's: what is wrong with it otherwise.
pub fn check_name(name: &str) -> Result<(), String> {
    if name.len() > MAX_NAME_BYTES {
        return Err(format!(
            "is {} bytes long; a member's name has at most {MAX_NAME_BYTES}",
            name.len()
        ));
    }
    if name.starts_with('/') {
        return Err("is absolute; members are named relative to the archive".into());
    }
    if name.chars().any(char::is_control) {
        return Err("has a control character".into());
    }
    match name
        .split('/')
        .find(|c| c.is_empty() || *c == "." || *c == "..")
    {
        Some(c) => Err(format!(
            "has a `{c}` component; a member's name is a plain relative path"
        )),
        None => Ok(()),
    }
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

/// Bytes member `name` of `size` bytes takes in the archive: its header (see [`header`]),
/// data and padding.
pub fn member_len(name: &str, size: u64) -> u64 {
    header_len(name) + size.next_multiple_of(BLOCK as u64)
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
    /// Inside the records of the extended header at byte `at`: bytes left, then padding.
    Extended { left: u64, pad: usize, at: u64 },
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
    /// The records of the extended header being read.
    records: Vec<u8>,
    /// The name the last extended header gave the member that follows it.
    path: Option<String>,
}

impl Default for Reader {
    fn default() -> Self {
        Reader {
            step: Step::Header,
            block: Vec::with_capacity(BLOCK),
            offset: 0,
            trailing: 0,
            records: Vec::new(),
            path: None,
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
            Step::Extended { left, pad, at } => {
                let take = (*left).min(data.len() as u64) as usize;
                self.records.extend_from_slice(&data[..take]);
                *left -= take as u64;
                if *left == 0 {
                    let (pad, at) = (*pad, *at);
                    let path = parse_records(&self.records)
                        .map_err(|m| TarError(format!("the extended header at byte {at} {m}")))?;
                    self.records.clear();
                    self.path = Some(path);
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
            (_, true) if self.path.is_some() => Err(TarError(format!(
                "the archive has an extended header with no member after it, at byte {at}"
            ))
            .into()),
            (_, true) => {
                self.step = Step::SecondZero;
                Ok(())
            }
            (_, false) => self.on_header(&block, at, v),
        }
    }

    /// A header block at byte `at`: a member starts, or the extended header of the next one.
    fn on_header<V: Visitor>(
        &mut self,
        h: &[u8; BLOCK],
        at: u64,
        v: &mut V,
    ) -> Result<(), V::Error> {
        let problem = |m: String| TarError(format!("the member header at byte {at} {m}"));
        let (mut member, extended) = parse_header(h).map_err(problem)?;
        if extended {
            if self.path.is_some() {
                return Err(problem("is a second extended header for one member".into()).into());
            }
            if member.size > MAX_EXTENDED_BYTES {
                let m = format!(
                    "is an extended header of {} bytes; at most {MAX_EXTENDED_BYTES} are read",
                    member.size
                );
                return Err(problem(m).into());
            }
            if member.size == 0 {
                return Err(problem("is an empty extended header: it names no path".into()).into());
            }
            self.step = Step::Extended {
                left: member.size,
                pad: padding(member.size),
                at,
            };
            return Ok(());
        }
        if let Some(path) = self.path.take() {
            member.name = path;
        }
        check_name(&member.name)
            .map_err(|m| problem(format!("names `{}`, which {m}", member.name)))?;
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

/// The `path` an extended header's records give; the message says what is wrong otherwise.
fn parse_records(mut records: &[u8]) -> Result<String, String> {
    let mut path = None;
    while !records.is_empty() {
        let (len, record) = next_record(records)?;
        let text = std::str::from_utf8(record).map_err(|_| "has a record that is not UTF-8")?;
        let (key, value) = text
            .split_once('=')
            .ok_or_else(|| format!("has a record `{}` with no `=`", cut(text, 40)))?;
        match key {
            "path" if path.is_some() => return Err("names a path twice".into()),
            "path" => path = Some(value.to_string()),
            k if IGNORED_KEYS.contains(&k) => {}
            k => {
                return Err(format!(
                    "has a `{}` record; an archive's extended headers hold a member's `path` (and times or owners, ignored) only",
                    cut(k, 40)
                ))
            }
        }
        records = &records[len..];
    }
    path.ok_or_else(|| "has no `path` record".to_string())
}

/// The first record of `records`: its length in bytes and its `key=value` text.
fn next_record(records: &[u8]) -> Result<(usize, &[u8]), String> {
    let digits = records.iter().take_while(|b| b.is_ascii_digit()).count();
    if digits == 0 || digits > 19 || records.get(digits) != Some(&b' ') {
        return Err(
            "has a record that does not start with its length (decimal digits and a space)".into(),
        );
    }
    let len: usize = std::str::from_utf8(&records[..digits])
        .ok()
        .and_then(|d| d.parse().ok())
        .ok_or("has a record length that is not a number")?;
    if len < digits + 3 {
        return Err(format!(
            "has a record of length {len}, shorter than its own length field and `=`"
        ));
    }
    if len > records.len() {
        return Err(format!(
            "has a record of {len} bytes where {} are left in the header: its length is wrong",
            records.len()
        ));
    }
    match records[..len].split_last() {
        Some((b'\n', record)) => Ok((len, &record[digits + 1..])),
        _ => Err(format!(
            "has a record of {len} bytes that does not end in a newline: its length is wrong"
        )),
    }
}

/// The member a header block describes, and whether it is an extended header (whose size is
/// its records'); the message says what is wrong otherwise.
fn parse_header(h: &[u8; BLOCK]) -> Result<(Member, bool), String> {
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
    let extended = match h[TYPEFLAG] {
        b'0' | 0 => false,
        b'x' => true,
        t => {
            return Err(format!(
                "names `{name}` of type `{}`; an archive holds regular files only, each led by at most one extended header (no links, directories or global headers)",
                t as char
            ))
        }
    };
    let size = parse_size(&h[SIZE]).ok_or_else(|| format!("of `{name}` has an unreadable size"))?;
    Ok((Member { name, size }, extended))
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
mod tests;
