//! The layering of `src/`, checked: a request goes down `http` → `codebook` → `math`, `store`
//! and `safetensors`, and nothing imports back up. Every path in the code of every file under
//! `src/` (`use` items, inline paths, `super::` chains that climb out of their folder) is read
//! and held to [`RULES`]; comments and string literals are not code and are skipped. Add a row
//! to forbid more.

use std::path::Path;

use crate::common::source::{line_of, rust_files, split_list};

/// One rule: the files it covers may not name any of `forbidden` (a path prefix: a module of
/// this crate as `crate::x`, or an outside crate by its name).
struct Rule {
    files: Files,
    forbidden: &'static [&'static str],
    why: &'static str,
}

/// Which files a rule covers: those under one of the folders of `src/`, or all but those.
enum Files {
    Under(&'static [&'static str]),
    NotUnder(&'static [&'static str]),
}

const RULES: &[Rule] = &[
    Rule {
        files: Files::Under(&["math", "store", "safetensors"]),
        forbidden: &["crate::http", "crate::codebook"],
        why: "the layers below the domain never reach back up to it or to the transport",
    },
    Rule {
        files: Files::Under(&["http"]),
        forbidden: &["crate::store"],
        why: "the transport reaches storage only through codebook",
    },
    Rule {
        files: Files::Under(&["codebook"]),
        forbidden: &["crate::http", "crate::cli"],
        why: "the domain knows nothing of the transport",
    },
    Rule {
        files: Files::Under(&["math"]),
        forbidden: &["crate::store", "crate::safetensors", "crate::cli"],
        why: "math takes plain slices: it neither reads files nor knows their format",
    },
    Rule {
        files: Files::Under(&["safetensors"]),
        forbidden: &["crate::math", "crate::store", "crate::cli"],
        why: "the file format stands alone",
    },
    Rule {
        files: Files::Under(&["store"]),
        forbidden: &["crate::math", "crate::safetensors", "crate::cli"],
        why: "storage moves opaque bytes: it knows nothing of tensors",
    },
    Rule {
        files: Files::Under(&["math", "safetensors"]),
        forbidden: &["axum", "tokio", "sled"],
        why: "math and the file format are pure computation: no server, no runtime, no disk",
    },
    Rule {
        files: Files::Under(&["pg"]),
        forbidden: &["crate::http", "crate::cli"],
        why: "the metadata's database engine plugs in under the domain, never above it",
    },
    Rule {
        files: Files::Under(&["codebook", "store", "math", "safetensors", "http", "cli"]),
        forbidden: &["crate::pg", "tokio_postgres"],
        why: "only pg knows PostgreSQL; the domain sees it through codebook::metadata::Metadata",
    },
    Rule {
        files: Files::NotUnder(&["store"]),
        forbidden: &["sled", "object_store"],
        why: "the engines are store's own business (store::Index and store::ChunkStore are the interfaces)",
    },
];

#[test]
fn no_module_imports_what_its_layer_may_not() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut broken = Vec::new();
    let mut files = 0;
    for file in rust_files(&src) {
        let rel = file.strip_prefix(&src).unwrap();
        let folder = top_folder(rel);
        let text = std::fs::read_to_string(&file).unwrap();
        for (line, path) in paths_in(&text, &module_of(rel)) {
            for rule in RULES.iter().filter(|r| r.files.covers(folder.as_deref())) {
                if let Some(f) = rule.forbidden.iter().find(|f| names(&path, f)) {
                    broken.push(format!(
                        "src/{}:{line}: `{path}` names `{f}`: {}",
                        rel.display(),
                        rule.why
                    ));
                }
            }
        }
        files += 1;
    }
    assert!(
        files > 30,
        "only {files} files under src/: is this the crate?"
    );
    assert!(
        broken.is_empty(),
        "the layering is broken (rules in tests/it/layering.rs):\n  {}",
        broken.join("\n  ")
    );
}

#[test]
fn the_path_reader_sees_grouped_uses_super_chains_and_skips_comments_and_strings() {
    let text = r#"
use crate::{codebook::Error, store::{self, Index}};
// use crate::http::Gone;
/* use crate::http::Gone; /* nested */ still comment */
fn f() -> &'static str { let _c = '"'; tokio::spawn(x); "crate::http::NotCode" }
#[cfg(test)] use super::super::super::http::Router;
use super::super::leverage; use super::{kernels, tests};
use
  sled;
"#;
    let module: Vec<String> = ["math", "merge", "kernels"].map(String::from).to_vec();
    let found = paths_in(text, &module);
    let want: Vec<(usize, String)> = [
        (2, "crate::codebook"),
        (2, "crate::store"),
        (5, "tokio::spawn"),
        (6, "crate::http"),
        (7, "crate::math::leverage"),
        (7, "crate::math::merge::kernels"),
        (7, "crate::math::merge::tests"),
        (9, "sled"),
    ]
    .iter()
    .map(|(l, p)| (*l, p.to_string()))
    .collect();
    assert_eq!(found, want);
    assert!(names("crate::store", "crate::store"));
    assert!(!names("crate::storehouse", "crate::store"));
    assert!(names("sled::Db", "sled"));
}

impl Files {
    fn covers(&self, folder: Option<&str>) -> bool {
        let inside = |list: &[&str]| folder.is_some_and(|f| list.contains(&f));
        match self {
            Files::Under(list) => inside(list),
            Files::NotUnder(list) => !inside(list),
        }
    }
}

/// Whether `path` is `prefix` or lies under it.
fn names(path: &str, prefix: &str) -> bool {
    path.strip_prefix(prefix)
        .is_some_and(|rest| rest.is_empty() || rest.starts_with("::"))
}

/// The folder of `src/` a file is in (`math` for `math/merge/kernels.rs`); none for the files
/// at the top (`lib.rs`, `main.rs`, `config.rs`).
fn top_folder(rel: &Path) -> Option<String> {
    let mut parts = rel.components();
    let first = parts.next()?.as_os_str().to_string_lossy().to_string();
    parts.next().map(|_| first)
}

/// The module path of a file: `math/merge/kernels.rs` is math::merge::kernels, `math/mod.rs`
/// is math, `lib.rs` the crate root.
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().to_string())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("mod" | "lib" | "main")
    ) {
        parts.pop();
    }
    parts
}

/// The paths the code of `text` names, each with its line: `crate::x` for a module of the
/// crate (a `super::` chain that climbs to the crate root is written the same way, a shorter
/// one as the module it reaches), the first two segments of any other path (`tokio::spawn`),
/// and the name in `use name;`. A group (`crate::{a::B, c}`) gives one path per member.
fn paths_in(text: &str, module: &[String]) -> Vec<(usize, String)> {
    let code = blank_comments_and_strings(text);
    let bytes = code.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        if !(is_ident_start(bytes[i]) && starts_path(bytes, i)) {
            i += 1;
            continue;
        }
        let after_use = ends_with_word(&code[..i], "use");
        let (paths, end) = read_path(&code, i);
        for (at, segments) in paths {
            if let Some(path) = written(&segments, module, after_use) {
                out.push((line_of(&code, at), path));
            }
        }
        i = end.max(i + 1);
    }
    out
}

/// Whether a name at `i` begins a path: not the middle of a name, a field, or a path already
/// being read (a leading `::`, as in `::tokio::spawn`, does begin one).
fn starts_path(b: &[u8], i: usize) -> bool {
    let before = |n: usize| i.checked_sub(n).map(|j| b[j]);
    match before(1) {
        Some(c) if is_ident(c) || c == b'.' => false,
        Some(b':') => {
            before(2) == Some(b':') && !before(3).is_some_and(|c| is_ident(c) || c == b'>')
        }
        _ => true,
    }
}

fn ends_with_word(text: &str, word: &str) -> bool {
    let t = text.trim_end();
    t.strip_suffix(word)
        .is_some_and(|rest| !rest.bytes().last().is_some_and(is_ident))
}

/// Reads `a::b::{c, d::e}` from `at`: the segments, or with a trailing group one path per
/// member (its first segment added to the leading ones), each with its offset. Returns them
/// and where reading stopped.
fn read_path(code: &str, at: usize) -> (Vec<(usize, Vec<String>)>, usize) {
    let bytes = code.as_bytes();
    let mut segs = Vec::new();
    let mut i = at;
    loop {
        let start = i;
        while i < bytes.len() && is_ident(bytes[i]) {
            i += 1;
        }
        segs.push(code[start..i].to_string());
        if !code[i..].starts_with("::") {
            return (vec![(at, segs)], i);
        }
        i += 2;
        if code[i..].starts_with('{') {
            let (members, close) = split_list(&code[i + 1..]);
            let members = members
                .into_iter()
                .map(|(offset, m)| {
                    let first: String = m
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                        .collect();
                    let mut p = segs.clone();
                    p.push(first);
                    (i + 1 + offset, p)
                })
                .collect();
            return (members, i + 1 + close + 1);
        }
        if i >= bytes.len() || !is_ident_start(bytes[i]) {
            return (vec![(at, segs)], i);
        }
    }
}

/// A read path as [`paths_in`] reports it, or None for a plain name (outside `use`) and for a
/// `super::` path that names nothing.
fn written(segments: &[String], module: &[String], after_use: bool) -> Option<String> {
    let p: Vec<&str> = segments
        .iter()
        .map(String::as_str)
        .filter(|s| *s != "self")
        .collect();
    match p.as_slice() {
        ["crate", top, ..] => Some(format!("crate::{top}")),
        ["super", ..] => {
            let ups = p.iter().take_while(|s| **s == "super").count();
            let next = p.get(ups).filter(|s| !s.is_empty())?;
            let kept = module.len().saturating_sub(ups);
            let mut at: Vec<&str> = module[..kept].iter().map(String::as_str).collect();
            at.push(next);
            Some(format!("crate::{}", at.join("::")))
        }
        [first, second, ..] if !first.is_empty() && !second.is_empty() => {
            Some(format!("{first}::{second}"))
        }
        [name] if after_use => Some(name.to_string()),
        _ => None,
    }
}

/// `text` with every comment, string literal and char literal replaced by spaces (newlines
/// kept, so offsets and lines stay as they were).
fn blank_comments_and_strings(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let mut i = 0;
    while i < b.len() {
        let end = if b[i..].starts_with(b"//") {
            b[i..]
                .iter()
                .position(|&c| c == b'\n')
                .map_or(b.len(), |n| i + n)
        } else if b[i..].starts_with(b"/*") {
            block_comment_end(b, i)
        } else if b[i] == b'"' || (b[i] == b'r' && raw_string_hashes(b, i).is_some()) {
            string_end(b, i)
        } else if b[i] == b'\'' {
            char_literal_end(b, i).unwrap_or(i + 1)
        } else {
            i += 1;
            continue;
        };
        blank(&mut out, i, end);
        i = end;
    }
    String::from_utf8(out).expect("only ASCII bytes were replaced")
}

fn block_comment_end(b: &[u8], start: usize) -> usize {
    let (mut depth, mut i) = (0, start);
    while i < b.len() {
        if b[i..].starts_with(b"/*") {
            depth += 1;
            i += 2;
        } else if b[i..].starts_with(b"*/") {
            depth -= 1;
            i += 2;
            if depth == 0 {
                return i;
            }
        } else {
            i += 1;
        }
    }
    b.len()
}

/// For `r"`, `r#"`, `br"`, ... with the `r` at `i` (not part of a longer name): the number of
/// `#`s.
fn raw_string_hashes(b: &[u8], i: usize) -> Option<usize> {
    let byte_string = i > 0 && b[i - 1] == b'b' && (i < 2 || !is_ident(b[i - 2]));
    if i > 0 && is_ident(b[i - 1]) && !byte_string {
        return None;
    }
    let hashes = b[i + 1..].iter().take_while(|&&c| c == b'#').count();
    (b.get(i + 1 + hashes) == Some(&b'"')).then_some(hashes)
}

/// The end of the string literal (plain, or raw with its hashes) that starts at `start`.
fn string_end(b: &[u8], start: usize) -> usize {
    if let Some(hashes) = (b[start] == b'r')
        .then(|| raw_string_hashes(b, start))
        .flatten()
    {
        let mut close = vec![b'"'];
        close.extend(std::iter::repeat_n(b'#', hashes));
        let from = start + 2 + hashes;
        return b[from..]
            .windows(close.len())
            .position(|w| w == close.as_slice())
            .map_or(b.len(), |n| from + n + close.len());
    }
    let mut i = start + 1;
    while i < b.len() {
        match b[i] {
            b'\\' => i += 2,
            b'"' => return i + 1,
            _ => i += 1,
        }
    }
    b.len()
}

/// The end of a char literal at `start` (`'a'`, `'\n'`, `'\u{7f}'`), or None for a lifetime.
fn char_literal_end(b: &[u8], start: usize) -> Option<usize> {
    let first = *b.get(start + 1)?;
    if first == b'\\' {
        let close = b[start + 2..].iter().position(|&c| c == b'\'')?;
        return Some(start + 2 + close + 1);
    }
    // One character: as many bytes as its UTF-8 lead byte says.
    let len = match first.leading_ones() {
        0 => 1,
        n @ 2..=4 => n as usize,
        _ => return None,
    };
    (b.get(start + 1 + len) == Some(&b'\'')).then_some(start + 2 + len)
}

fn is_ident_start(c: u8) -> bool {
    c.is_ascii_alphabetic() || c == b'_'
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}
