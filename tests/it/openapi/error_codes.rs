//! The error codes the http layer produces are `ErrorCode`'s, with the statuses its
//! `x-codemerge-status` gives them. The codes are read from the source of `src/http` (every
//! `.rs` file below it, however nested) at the places listed in [`PRODUCERS`]; every literal
//! naming a documented code must be at one of them, so a code produced some other way makes
//! the test fail instead of going unseen.

use std::collections::BTreeMap;
use std::path::Path;

use crate::common::source::{line_of, rust_files, split_list};

use super::doc::{api, error_statuses};

/// Where a code's status is found at a producing call.
enum Status {
    /// The call's argument at this index, a `StatusCode` constant.
    Arg(usize),
    /// Fixed by the helper.
    Is(u16),
}

/// A place in the http source that names an error code: the text before its arguments (they
/// start after the pattern's last `(`, or right after a pattern with none), which argument is
/// the code, and where its status is.
struct Producer {
    pattern: &'static str,
    code_arg: usize,
    status: Status,
}

const PRODUCERS: &[Producer] = &[
    // The arms of error.rs's `From<Error>`: `(S::NOT_FOUND, "codebook_not_found")`.
    Producer {
        pattern: "(S::",
        code_arg: 1,
        status: Status::Arg(0),
    },
    Producer {
        pattern: "ApiError::new(",
        code_arg: 1,
        status: Status::Arg(0),
    },
    Producer {
        pattern: "unprocessable(",
        code_arg: 0,
        status: Status::Is(422),
    },
    // `JsonCode::CODE`: the code of a JSON body that does not parse, which `parse_json` answers
    // with 422.
    Producer {
        pattern: "const CODE: &'static str = ",
        code_arg: 0,
        status: Status::Is(422),
    },
];

/// One code named at one place.
struct Site {
    code: String,
    status: u16,
    file: String,
    /// Byte offset of the code's opening quote in the file.
    at: usize,
}

#[test]
fn the_error_codes_of_src_http_and_of_the_file_are_the_same() {
    let documented = error_statuses(&api());
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut sites = Vec::new();
    let mut sources = Vec::new();
    for f in rust_files(&root.join("src/http")) {
        let file = f.strip_prefix(root).unwrap().display().to_string();
        let src = std::fs::read_to_string(&f).unwrap();
        sites.extend(sites_in(&src, &file));
        sources.push((file, src));
    }

    // Each place still names codes, and the ones every version of the code has are found:
    // otherwise this test would pass on less than the http layer produces.
    for p in PRODUCERS {
        assert!(
            sources.iter().any(|(_, src)| src.contains(p.pattern)),
            "no `{}` in src/http any more: say in PRODUCERS how codes are named now",
            p.pattern
        );
    }
    for must in [
        "codebook_not_found",
        "invalid_request",
        "internal",
        "insufficient_storage",
    ] {
        assert!(
            sites.iter().any(|s| s.code == must),
            "the scan found no `{must}` in src/http"
        );
    }
    for (file, src) in &sources {
        for code in documented.keys() {
            for at in literal_offsets(src, code) {
                assert!(
                    sites.iter().any(|s| s.file == *file && s.at == at),
                    "{file}:{}: `{code}` is named outside the places PRODUCERS lists; add its way there",
                    line_of(src, at)
                );
            }
        }
    }

    let mut found: BTreeMap<&str, &Site> = BTreeMap::new();
    for s in &sites {
        assert!(
            !s.code.is_empty() && s.code.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'),
            "{}: error code `{}` is not snake_case",
            s.file,
            s.code
        );
        let first = *found.entry(&s.code).or_insert(s);
        assert_eq!(
            first.status, s.status,
            "error code `{}` comes with two statuses ({} and {})",
            s.code, first.file, s.file
        );
    }
    let undocumented: Vec<_> = found
        .keys()
        .filter(|c| !documented.contains_key(**c))
        .collect();
    let unused: Vec<_> = documented
        .keys()
        .filter(|c| !found.contains_key(c.as_str()))
        .collect();
    assert!(
        undocumented.is_empty() && unused.is_empty(),
        "error codes disagree.\n  produced by src/http, missing from ErrorCode in api/openapi.yaml: {undocumented:?}\n  in ErrorCode, produced nowhere: {unused:?}"
    );
    for (code, s) in &found {
        assert_eq!(
            Some(&s.status),
            documented.get(*code),
            "`{code}` ({}) comes with {}; x-codemerge-status says otherwise",
            s.file,
            s.status
        );
    }
}

/// Every code a source file names at a [`Producer`], with its status.
fn sites_in(src: &str, file: &str) -> Vec<Site> {
    let mut out = Vec::new();
    for p in PRODUCERS {
        let args_from = p.pattern.rfind('(').map_or(p.pattern.len(), |i| i + 1);
        for (i, _) in src.match_indices(p.pattern) {
            let start = i + args_from;
            let (args, _) = split_list(&src[start..]);
            let Some((offset, code)) = args
                .get(p.code_arg)
                .and_then(|(o, a)| Some((start + o, literal(a)?)))
            else {
                continue;
            };
            let status = match p.status {
                Status::Is(s) => s,
                Status::Arg(j) => {
                    let expr = args[j].1;
                    status_of_constant(expr).unwrap_or_else(|| {
                        panic!(
                            "{file}:{}: `{code}` comes with `{expr}`, not a status this test knows; add it to status_of_constant",
                            line_of(src, offset)
                        )
                    })
                }
            };
            out.push(Site {
                code,
                status,
                file: file.to_string(),
                at: offset,
            });
        }
    }
    out
}

fn literal(arg: &str) -> Option<String> {
    let s = arg.strip_prefix('"')?.strip_suffix('"')?;
    (!s.contains('"')).then(|| s.to_string())
}

fn status_of_constant(expr: &str) -> Option<u16> {
    let name = expr.rsplit("::").next()?;
    Some(match name {
        "BAD_REQUEST" => 400,
        "UNAUTHORIZED" => 401,
        "FORBIDDEN" => 403,
        "NOT_FOUND" => 404,
        "METHOD_NOT_ALLOWED" => 405,
        "REQUEST_TIMEOUT" => 408,
        "CONFLICT" => 409,
        "PAYLOAD_TOO_LARGE" => 413,
        "UNSUPPORTED_MEDIA_TYPE" => 415,
        "UNPROCESSABLE_ENTITY" => 422,
        "TOO_MANY_REQUESTS" => 429,
        "INTERNAL_SERVER_ERROR" => 500,
        "SERVICE_UNAVAILABLE" => 503,
        "INSUFFICIENT_STORAGE" => 507,
        _ => return None,
    })
}

/// Offsets of the literal `"code"` in code (not in `//` comments).
fn literal_offsets(src: &str, code: &str) -> Vec<usize> {
    let quoted = format!("\"{code}\"");
    src.match_indices(&quoted)
        .map(|(i, _)| i)
        .filter(|&i| {
            let line_start = src[..i].rfind('\n').map_or(0, |n| n + 1);
            !src[line_start..i].contains("//")
        })
        .collect()
}
