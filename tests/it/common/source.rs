//! The crate's own source as text, for the tests that read it (`layering`,
//! `openapi::error_codes`).

use std::path::{Path, PathBuf};

/// Every `.rs` file under `dir`, at any depth, in a stable order.
pub fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let path = e.unwrap().path();
            if path.is_dir() {
                todo.push(path);
            } else if path.extension().is_some_and(|x| x == "rs") {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// The line (from 1) of a byte offset.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset].matches('\n').count() + 1
}

/// The comma-separated items at the start of `text`, the inside of a bracket whose opening is
/// just before it (a call's arguments, a `use` group), up to the bracket that closes it or a
/// `;`: each trimmed, with its offset in `text`, and the offset where the list ended. Brackets
/// and string literals inside an item are skipped over.
pub fn split_list(text: &str) -> (Vec<(usize, &str)>, usize) {
    let mut items = Vec::new();
    let mut push = |from: usize, to: usize| {
        let raw = &text[from..to];
        let lead = raw.len() - raw.trim_start().len();
        if !raw.trim().is_empty() {
            items.push((from + lead, raw.trim()));
        }
    };
    let (mut from, mut depth, mut in_str, mut esc) = (0, 0i32, false, false);
    for (i, c) in text.char_indices() {
        if in_str {
            match (esc, c) {
                (true, _) => esc = false,
                (false, '\\') => esc = true,
                (false, '"') => in_str = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_str = true,
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' | ';' if depth == 0 => {
                push(from, i);
                return (items, i);
            }
            ')' | ']' | '}' => depth -= 1,
            ',' if depth == 0 => {
                push(from, i);
                from = i + 1;
            }
            _ => {}
        }
    }
    push(from, text.len());
    (items, text.len())
}
