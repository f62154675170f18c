//! The tar reader and writer: round trips, ustar and pax names, hostile headers.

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
        let h = header(name, data.len() as u64);
        assert_eq!(h.len() as u64, header_len(name));
        out.extend_from_slice(&h);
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
    let h = ustar("", "big", size, b'0');
    assert_eq!(h[SIZE.start], 0x80);
    assert_eq!(
        parse_header(&h).unwrap(),
        (
            Member {
                name: "big".into(),
                size
            },
            false
        )
    );
    let small = ustar("", "small", MAX_OCTAL_SIZE, b'0');
    assert_eq!(&small[SIZE], b"77777777777\0");
    assert_eq!(parse_header(&small).unwrap().0.size, MAX_OCTAL_SIZE);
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
    for flag in [b'1', b'2', b'5', b'g', b'L', b'K'] {
        let h = ustar("", "link", 0, flag);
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
    let h = ustar("entries/2", "checkpoint.safetensors", 3, b'0');
    assert_eq!(
        parse_header(&h).unwrap().0.name,
        "entries/2/checkpoint.safetensors"
    );
}

/// `entries/12/files/` and a file name of `len` bytes.
fn file_of(len: usize) -> String {
    format!("entries/12/files/{}.json", "t".repeat(len - 5))
}

#[test]
fn names_that_fit_ustar_are_one_block_as_before_longer_ones_get_an_extended_header() {
    // Fits the name field, or the prefix and name fields: one block, no extended header.
    let fits = file_of(100);
    for name in ["codebook.json", LONG, fits.as_str()] {
        let h = header(name, 7);
        assert_eq!(h.len(), BLOCK, "{name}");
        assert_eq!(h[TYPEFLAG], b'0');
    }
    // 101 and 255 bytes of file name: an `x` member with the path record, then the file's.
    for len in [101, 255] {
        let name = file_of(len);
        let h = header(&name, 7);
        assert_eq!(h.len() as u64, header_len(&name));
        assert_eq!(
            (h.len(), h[TYPEFLAG], h[2 * BLOCK + TYPEFLAG]),
            (3 * BLOCK, b'x', b'0')
        );
        let (x, _) = parse_header(h[..BLOCK].try_into().unwrap()).unwrap();
        // Three digits of length, a space, `path=`, the name and a newline.
        let want = format!("{} path={name}\n", name.len() + 10);
        assert_eq!(&h[BLOCK..BLOCK + x.size as usize], want.as_bytes());
        let (file, _) = parse_header(h[2 * BLOCK..].try_into().unwrap()).unwrap();
        assert_eq!(file.size, 7);
        assert!(
            name.starts_with(&file.name) && file.name.starts_with("entries/12/files/t"),
            "{}",
            file.name
        );
    }
}

#[test]
fn records_count_their_own_length() {
    // 1 + 1 + 1 + 1 + 1: `5 a=\n` is 5 bytes; around the step from one digit to two.
    assert_eq!(record("a", ""), b"5 a=\n");
    assert_eq!(record("path", "xx"), b"11 path=xx\n");
    assert_eq!(record("path", "x"), b"9 path=x\n");
    assert_eq!(record("path", ""), b"8 path=\n");
    for n in [88, 89, 90, 91, 990, 991, 992, 993, 994, 995] {
        let r = record("path", &"y".repeat(n));
        let digits = r.iter().position(|&b| b == b' ').unwrap();
        let len: usize = std::str::from_utf8(&r[..digits]).unwrap().parse().unwrap();
        assert_eq!(len, r.len(), "{n}");
    }
}

#[test]
fn names_of_100_101_and_255_bytes_come_back_whole() {
    let names: Vec<String> = [100, 101, 255].into_iter().map(file_of).collect();
    let members: Vec<(&str, Vec<u8>)> = names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), vec![i as u8 + 1; 700 * i]))
        .collect();
    let bytes = archive(&members);
    for piece in [1, 100, 512, 4096, bytes.len()] {
        let log = read_in_pieces(&bytes, piece).unwrap();
        let got: Vec<(String, Vec<u8>)> =
            log.members.into_iter().map(|(m, d)| (m.name, d)).collect();
        let want: Vec<(String, Vec<u8>)> = members
            .iter()
            .map(|(n, d)| (n.to_string(), d.clone()))
            .collect();
        assert_eq!(got, want, "piece {piece}");
    }
    let Ok(out) = std::process::Command::new("tar").arg("--version").output() else {
        return;
    };
    assert!(out.status.success());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("long.tar");
    std::fs::write(&path, &bytes).unwrap();
    let out = std::process::Command::new("tar")
        .arg("-tf")
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let listed: Vec<String> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    assert_eq!(listed, names, "system tar reads the pax path records");
}

/// An archive of one member named by an extended header holding `records` (its size field
/// `size`, or the records' length), then `after` (a file's header and data, or nothing).
fn extended(records: &[u8], size: Option<u64>, file: bool) -> Vec<u8> {
    let size = size.unwrap_or(records.len() as u64);
    let mut out = ustar("", "PaxHeaders/f", size, b'x').to_vec();
    out.extend_from_slice(records);
    out.resize(out.len().next_multiple_of(BLOCK), 0);
    if file {
        out.extend_from_slice(&ustar("", "short-name", 2, b'0'));
        out.extend_from_slice(b"{}");
        out.resize(out.len().next_multiple_of(BLOCK), 0);
    }
    out.extend_from_slice(&END);
    out
}

#[test]
fn any_byte_of_the_records_changed_reads_or_fails_without_a_name_it_would_refuse() {
    let name = file_of(255);
    let good = archive(&[(name.as_str(), b"{}".to_vec())]);
    let records = BLOCK..BLOCK + record("path", &name).len();
    let (mut read, mut refused) = (0, 0);
    for at in records {
        for byte in [0, b' ', b'0', b'9', b'=', b'\n', b'/', b'.', 0xff] {
            let mut bad = good.clone();
            bad[at] = byte;
            match read_in_pieces(&bad, 97) {
                Ok(log) => {
                    read += 1;
                    assert!(log.members.iter().all(|(m, _)| check_name(&m.name).is_ok()));
                }
                Err(_) => refused += 1,
            }
        }
    }
    // Letters of the name changed to other name bytes still read; lengths and syntax not.
    assert!(read > 0 && refused > 0, "{read} read, {refused} refused");
}

#[test]
fn well_formed_extended_headers_name_the_member() {
    let repacked = b"30 mtime=1766048400.123456789\n24 path=a/b/config.json\n8 uid=0\n";
    let log = read_in_pieces(&extended(repacked, None, true), 13).unwrap();
    assert_eq!(log.members.len(), 1);
    assert_eq!(log.members[0].0.name, "a/b/config.json");
    assert_eq!(log.members[0].1, b"{}");
}

#[test]
fn hostile_extended_headers_are_refused_with_what_is_wrong() {
    let path = |p: &str| record("path", p);
    let big = vec![b'7'; MAX_EXTENDED_BYTES as usize + 1];
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "a length that is not a number",
            extended(b"ab path=x\n", None, true),
            "does not start with its length",
        ),
        (
            "no length",
            extended(b" path=x\n", None, true),
            "does not start with its length",
        ),
        (
            "a length past the header",
            extended(b"99 path=abc\n", None, true),
            "are left in the header",
        ),
        (
            "a length short of the record",
            extended(b"9 path=abc\n", None, true),
            "does not end in a newline",
        ),
        (
            "a length below its own field",
            extended(b"2 path=abc\n", None, true),
            "shorter than its own length",
        ),
        (
            "a huge length",
            extended(b"99999999999999999999 path=x\n", None, true),
            "does not start with its length",
        ),
        (
            "a record without `=`",
            extended(b"8 pathx\n", None, true),
            "no `=`",
        ),
        (
            "a header size past its records",
            extended(&path("abc"), Some(600), true),
            "does not start with its length",
        ),
        (
            "a parent component",
            extended(&path("entries/1/files/../../x"), None, true),
            "`..` component",
        ),
        (
            "a leading parent",
            extended(&path("../etc/passwd"), None, true),
            "`..` component",
        ),
        (
            "an absolute path",
            extended(&path("/etc/passwd"), None, true),
            "is absolute",
        ),
        (
            "a dot component",
            extended(&path("entries/./x"), None, true),
            "`.` component",
        ),
        (
            "an empty component",
            extended(&path("entries//x"), None, true),
            "`` component",
        ),
        (
            "an empty path",
            extended(&path(""), None, true),
            "`` component",
        ),
        (
            "a NUL in the path",
            extended(&path("a\0b"), None, true),
            "control character",
        ),
        (
            "a newline in the path",
            extended(&path("a\nb"), None, true),
            "control character",
        ),
        (
            "a path over the limit",
            extended(&path(&"p".repeat(MAX_NAME_BYTES + 1)), None, true),
            "at most 1024",
        ),
        (
            "a path twice",
            extended(&[path("a"), path("b")].concat(), None, true),
            "path twice",
        ),
        (
            "no path",
            extended(b"8 uid=0\n", None, true),
            "no `path` record",
        ),
        (
            "a size record",
            extended(&[path("a"), record("size", "5")].concat(), None, true),
            "`size` record",
        ),
        (
            "a link record",
            extended(&[record("linkpath", "/x"), path("a")].concat(), None, true),
            "`linkpath` record",
        ),
        (
            "records not UTF-8",
            extended(b"11 path=\xff\xfe\n", None, true),
            "not UTF-8",
        ),
        (
            "no member after it",
            extended(&path("a"), None, false),
            "no member after it",
        ),
        (
            "an empty extended header",
            extended(b"", None, true),
            "empty extended header",
        ),
        (
            "an extended header too large",
            extended(&big, None, true),
            "at most 8192",
        ),
    ];
    for (what, bytes, want) in cases {
        let err = read_in_pieces(&bytes, 512)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        assert!(err.0.contains(want), "{what}: {}", err.0);
    }
    // Two extended headers for one member.
    let mut two = extended(&path("a"), None, false);
    two.truncate(2 * BLOCK);
    two.extend_from_slice(&extended(&path("b"), None, true));
    let err = read_in_pieces(&two, 512).err().unwrap();
    assert!(err.0.contains("second extended header"), "{}", err.0);
    // Plain ustar names are held to the same rules.
    let mut dotdot = ustar("entries/..", "x", 0, b'0').to_vec();
    dotdot.extend_from_slice(&END);
    assert!(read_in_pieces(&dotdot, 512)
        .err()
        .unwrap()
        .0
        .contains("`..` component"));
}
