//! The client subcommands, run as a user runs them: the real binary's `serve` on a free port and
//! `codemerge <subcommand>` processes against it, checking what they print, the files they
//! write (byte for byte) and their exit codes.

use std::path::Path;
use std::process::Command;

use crate::common::*;
use serde_json::{json, Value};

struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

impl Out {
    fn json(&self) -> Value {
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.stdout))
    }
}

/// Runs `codemerge args...` in `dir` against `url`, with no token and no proxy from the
/// environment of whoever runs the tests.
fn run_at(url: &str, dir: &Path, args: &[&str]) -> Out {
    let o = Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(args)
        .current_dir(dir)
        .env("CODEMERGE_URL", url)
        .env_remove("CODEMERGE_TOKEN")
        .env("NO_PROXY", "*")
        .env("no_proxy", "*")
        .output()
        .expect("the binary runs");
    Out {
        code: o.status.code().expect("exited, not killed"),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// Runs and expects exit code `want`.
fn cm(s: &Server, dir: &Path, want: i32, args: &[&str]) -> Out {
    let out = run_at(&s.base, dir, args);
    assert_eq!(
        out.code, want,
        "codemerge {args:?}\nstdout: {}\nstderr: {}",
        out.stdout, out.stderr
    );
    out
}

fn base_checkpoint() -> Vec<u8> {
    safetensors_file(&[f32_tensor("w", &BASE), i64_tensor("steps", &[0, 7])])
}

#[tokio::test]
async fn create_push_ls_show_pull_merge_stats_rm_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(&tmp.path().join("data"));
    let d = tmp.path();
    create_twice(&s, d);
    let (base, ckpts) = push_base_and_three_entries(&s, d);
    list(&s, d);
    pin_and_unpin(&s, d);
    show_and_push_back(&s, d);
    pull(&s, d, &base, &ckpts);
    let delta = push_a_delta(&s, d, &base);
    merge(&s, d).await;
    // The base, the three entries, entry 1 twice more (the keyed retry and the push back from
    // `show`) and the delta.
    let sent =
        base.len() + ckpts.iter().map(Vec::len).sum::<usize>() + 2 * ckpts[0].len() + delta.len();
    stats(&s, d, sent);
    export_and_import(&s, d, &ckpts);
    remove(&s, d);
}

/// `export` to a file and `import` it under a new name: the same entries, byte for byte; a
/// taken name is refused (1), a missing file is a usage error (2).
fn export_and_import(s: &Server, d: &Path, ckpts: &[Vec<u8>]) {
    let out = cm(s, d, 0, &["export", "ex"]);
    assert!(out.stdout.starts_with("wrote ex.tar ("), "{}", out.stdout);
    let out = cm(s, d, 0, &["import", "ex.tar", "--name", "ex2"]);
    assert!(out.stdout.starts_with("imported ex2: "), "{}", out.stdout);
    let listing = |name: &str| cm(s, d, 0, &["ls", name, "--json"]).json()["entries"].clone();
    assert_eq!(listing("ex"), listing("ex2"));
    cm(s, d, 0, &["pull", "ex2", "2", "-o", "again2.safetensors"]);
    assert_eq!(
        std::fs::read(d.join("again2.safetensors")).unwrap(),
        ckpts[1]
    );
    // The file's name names the codebook by default: `ex` exists.
    let out = cm(s, d, 1, &["import", "ex.tar"]);
    assert!(out.stderr.contains("codebook_exists"), "{}", out.stderr);
    cm(s, d, 2, &["import", "missing.tar"]);
    cm(s, d, 0, &["rm", "ex2", "--yes"]);
}

/// `create`, and the same again: the second says the codebook exists with this config.
fn create_twice(s: &Server, d: &Path) {
    let out = cm(
        s,
        d,
        0,
        &[
            "create",
            "ex",
            "--fingerprint-dim",
            "3",
            "--config",
            r#"{"lambda": 0.5}"#,
        ],
    );
    assert_eq!(out.stdout.trim(), "created codebook ex");
    let out = cm(
        s,
        d,
        0,
        &[
            "create",
            "ex",
            "--fingerprint-dim",
            "3",
            "--config",
            r#"{"lambda": 0.5}"#,
        ],
    );
    assert_eq!(out.stdout.trim(), "codebook ex exists with this config");
}

/// Writes the base and three checkpoints to `d` and pushes them (the fingerprint as a comma
/// list, a JSON array file and a JSON object file), then retries entry 1 with its key.
fn push_base_and_three_entries(s: &Server, d: &Path) -> (Vec<u8>, Vec<Vec<u8>>) {
    let base = base_checkpoint();
    std::fs::write(d.join("base.safetensors"), &base).unwrap();
    let ckpts: Vec<Vec<u8>> = (0..3).map(example_checkpoint).collect();
    for (i, c) in ckpts.iter().enumerate() {
        std::fs::write(d.join(format!("step{i}.safetensors")), c).unwrap();
    }
    cm(s, d, 0, &["push", "ex", "base.safetensors", "--base"]);

    // A fingerprint as a comma list, as a JSON array file, and as `show --fingerprint` prints it.
    let out = cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "step0.safetensors",
            "--fingerprint",
            "1,0,2",
            "--metadata",
            r#"{"frame": 100}"#,
            "--key",
            "k1",
        ],
    );
    assert!(out.stdout.starts_with("entry 1 of ex: "), "{}", out.stdout);
    std::fs::write(d.join("fp2.json"), "[0, 1, 1]").unwrap();
    let out = cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "step1.safetensors",
            "--fingerprint",
            "fp2.json",
            "--json",
        ],
    );
    assert_eq!(out.json()["seq"], json!(2));
    std::fs::write(d.join("fp3.json"), r#"{"fingerprint": [2, 1, 0]}"#).unwrap();
    cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "step2.safetensors",
            "--fingerprint",
            "fp3.json",
        ],
    );
    // A retried push with the same key returns the first entry and stores nothing.
    let out = cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "step0.safetensors",
            "--fingerprint",
            "1,0,2",
            "--metadata",
            r#"{"frame": 100}"#,
            "--key",
            "k1",
        ],
    );
    assert_eq!(
        out.stdout.trim(),
        "entry 1 of ex (already pushed with this key; nothing stored)"
    );
    (base, ckpts)
}

/// `ls` (codebooks, in text and JSON) and `ls ex` (entries, and a page of them).
fn list(s: &Server, d: &Path) {
    let out = cm(s, d, 0, &["ls"]);
    let row = out
        .stdout
        .lines()
        .find(|l| l.starts_with("ex "))
        .expect("a row for ex");
    assert_eq!(row.split_whitespace().nth(1), Some("3"), "{row}");
    assert_eq!(
        cm(s, d, 0, &["ls", "--json"]).json()["codebooks"][0]["stats"]["entries"],
        json!(3)
    );
    let out = cm(s, d, 0, &["ls", "ex"]);
    let seqs: Vec<&str> = out
        .stdout
        .lines()
        .skip(1)
        .map(|l| l.split_whitespace().next().unwrap())
        .collect();
    assert_eq!(seqs, ["1", "2", "3"]);
    assert!(
        out.stdout
            .lines()
            .nth(1)
            .unwrap()
            .ends_with(r#"{"frame":100}"#),
        "{}",
        out.stdout
    );
    let page = cm(
        s,
        d,
        0,
        &["ls", "ex", "--after", "1", "--limit", "1", "--json"],
    )
    .json();
    assert_eq!(page["entries"].as_array().unwrap().len(), 1);
    assert_eq!(page["entries"][0]["seq"], json!(2));
}

/// `pin` shows in `ls` and `show`; `unpin` takes it back; an unknown seq is the server's 404.
fn pin_and_unpin(s: &Server, d: &Path) {
    let out = cm(s, d, 0, &["pin", "ex", "1"]);
    assert_eq!(out.stdout.trim(), "pinned entry 1 of ex");
    let out = cm(s, d, 0, &["ls", "ex"]);
    let pinned: Vec<bool> = out
        .stdout
        .lines()
        .skip(1)
        .map(|l| l.split_whitespace().nth(4) == Some("yes"))
        .collect();
    assert_eq!(pinned, [true, false, false], "{}", out.stdout);
    assert_eq!(
        cm(s, d, 0, &["show", "ex", "1"]).json()["pinned"],
        json!(true)
    );
    let entry = cm(s, d, 0, &["unpin", "ex", "1", "--json"]).json();
    assert_eq!(
        (&entry["seq"], &entry["pinned"]),
        (&json!(1), &json!(false))
    );
    let out = cm(s, d, 1, &["pin", "ex", "9"]);
    assert!(out.stderr.contains("entry_not_found"), "{}", out.stderr);
}

/// `show` an entry and a codebook; what `show --fingerprint` prints pushes back as a
/// fingerprint file.
fn show_and_push_back(s: &Server, d: &Path) {
    let shown = cm(s, d, 0, &["show", "ex", "1", "--fingerprint"]).json();
    assert_eq!(shown["fingerprint"], json!([1.0, 0.0, 2.0]));
    assert_eq!(shown["metadata"], json!({"frame": 100}));
    assert_eq!(
        cm(s, d, 0, &["show", "ex"]).json()["config"]["fingerprint_dim"],
        json!(3)
    );
    // What `show --fingerprint` prints can be pushed back as a fingerprint file.
    std::fs::write(d.join("shown.json"), shown.to_string()).unwrap();
    let again = cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "step0.safetensors",
            "--fingerprint",
            "shown.json",
            "--json",
        ],
    )
    .json();
    assert_eq!(again["seq"], json!(4));
    assert_eq!(
        again["stored_bytes"],
        json!(0),
        "the same checkpoint is deduplicated"
    );
}

/// Downloads are byte for byte what was uploaded; the default names follow the server's.
fn pull(s: &Server, d: &Path, base: &[u8], ckpts: &[Vec<u8>]) {
    cm(s, d, 0, &["pull", "ex", "2", "-o", "got2.safetensors"]);
    assert_eq!(std::fs::read(d.join("got2.safetensors")).unwrap(), ckpts[1]);
    std::fs::remove_file(d.join("base.safetensors")).unwrap();
    let out = cm(s, d, 0, &["pull", "ex", "base"]);
    assert!(
        out.stdout.starts_with("wrote base.safetensors"),
        "{}",
        out.stdout
    );
    assert_eq!(std::fs::read(d.join("base.safetensors")).unwrap(), base);
    cm(s, d, 0, &["pull", "ex", "3"]);
    assert_eq!(
        std::fs::read(d.join("entry-3.safetensors")).unwrap(),
        ckpts[2]
    );
}

/// A delta push: only `w`, the rest inherited from the base. Returns the delta.
fn push_a_delta(s: &Server, d: &Path, base: &[u8]) -> Vec<u8> {
    let delta = safetensors_file(&[f32_tensor("w", &W[2])]);
    std::fs::write(d.join("delta.safetensors"), &delta).unwrap();
    let out = cm(
        s,
        d,
        0,
        &[
            "push",
            "ex",
            "delta.safetensors",
            "--fingerprint",
            "1,1,1",
            "--parent",
            "base",
            "--json",
        ],
    );
    let seq = out.json()["seq"].as_u64().unwrap().to_string();
    cm(
        s,
        d,
        0,
        &["pull", "ex", &seq, "-o", "delta-full.safetensors"],
    );
    let full = std::fs::read(d.join("delta-full.safetensors")).unwrap();
    assert_eq!(read_f32(&full, "w"), W[2]);
    let st = safetensors::SafeTensors::deserialize(&full).unwrap();
    let base_st = safetensors::SafeTensors::deserialize(base).unwrap();
    assert_eq!(
        st.tensor("steps").unwrap().data(),
        base_st.tensor("steps").unwrap().data()
    );
    delta
}

/// The merge file is the one the server's GET form gives for the same selection.
async fn merge(s: &Server, d: &Path) {
    let out = cm(
        s,
        d,
        0,
        &[
            "merge",
            "ex",
            "--strategy",
            "explicit",
            "--seqs",
            "1,2",
            "--weights",
            "0.5,0.5",
            "--method",
            "linear",
            "--json",
        ],
    );
    let m = out.json();
    assert_eq!(m["selected"], json!([1, 2]));
    assert_eq!(m["weights"], json!([0.5, 0.5]));
    assert_eq!(m["method"], json!("linear"));
    let merged = std::fs::read(d.join("merged.safetensors")).unwrap();
    assert_eq!(m["bytes"], json!(merged.len()));
    let want = client()
        .get(s.url(
            "/v1/codebooks/ex/merged?strategy=explicit&seqs=1,2&weights=0.5,0.5&method=linear",
        ))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert_eq!(merged, want.to_vec());
    let w: Vec<f64> = (0..6)
        .map(|i| 0.5 * (W[0][i] as f64 + W[1][i] as f64))
        .collect();
    assert_close(&read_f32(&merged, "w"), &w, 1e-6);
    let out = cm(
        s,
        d,
        0,
        &["merge", "ex", "-k", "2", "-o", "top2.safetensors"],
    );
    assert!(out.stdout.starts_with("merged entries "), "{}", out.stdout);
    assert!(
        out.stdout.contains("into top2.safetensors"),
        "{}",
        out.stdout
    );
    // The task-vector parameters reach the server as the GET form's.
    let args = "--method dare_ties --density 0.5 --seed 3 --normalize true --rescale false \
                --scale 0.8 -o dare.safetensors";
    let mut dare = vec!["merge", "ex", "--strategy", "explicit", "--seqs", "1,2"];
    dare.extend(args.split_whitespace());
    cm(s, d, 0, &dare);
    let query = "/v1/codebooks/ex/merged?strategy=explicit&seqs=1,2&method=dare_ties\
                 &density=0.5&seed=3&normalize=true&rescale=false&scale=0.8";
    let want = client().get(s.url(query)).send().await.unwrap();
    assert_eq!(want.status(), 200);
    let dare = std::fs::read(d.join("dare.safetensors")).unwrap();
    assert_eq!(dare, want.bytes().await.unwrap().to_vec());
    let (_, meta) = safetensors::SafeTensors::read_metadata(&dare).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["codemerge.rescale"], "false");
    assert_eq!(meta["codemerge.seed"], "3");
    // And sce's `--select-topk`.
    let sce = "merge ex --strategy explicit --seqs 1,2 --method sce --select-topk 0.5 \
               -o sce.safetensors";
    cm(s, d, 0, &sce.split_whitespace().collect::<Vec<_>>());
    let query = "/v1/codebooks/ex/merged?strategy=explicit&seqs=1,2&method=sce&select_topk=0.5";
    let want = client().get(s.url(query)).send().await.unwrap();
    assert_eq!(want.status(), 200);
    let sce = std::fs::read(d.join("sce.safetensors")).unwrap();
    assert_eq!(sce, want.bytes().await.unwrap().to_vec());
    let (_, meta) = safetensors::SafeTensors::read_metadata(&sce).unwrap();
    assert_eq!(
        meta.metadata().clone().unwrap()["codemerge.select_topk"],
        "0.5"
    );
}

/// Stats: the codebook's figures and the server's counters (`sent`: every checkpoint byte
/// pushed).
fn stats(s: &Server, d: &Path, sent: usize) {
    let stats = cm(s, d, 0, &["stats", "--json"]).json();
    assert_eq!(stats["codebooks"][0]["stats"]["entries"], json!(5));
    assert_eq!(
        stats["server"]["codemerge_uploaded_bytes_total"],
        json!(sent)
    );
    // (The merge counters are recorded by the producer after its last piece, so they may lag
    // the client by a moment; the `observability` tests wait for them.)
    assert!(stats["server"]["codemerge_merges_total"].is_u64());
    let out = cm(s, d, 0, &["stats"]);
    assert!(
        out.stdout.contains("(all)") && out.stdout.contains("saved by deduplication"),
        "{}",
        out.stdout
    );
}

/// Removing: an entry, then (only with --yes) the codebook.
fn remove(s: &Server, d: &Path) {
    assert_eq!(
        cm(s, d, 0, &["rm", "ex", "2"]).stdout.trim(),
        "removed entry 2 of ex"
    );
    let out = cm(s, d, 1, &["show", "ex", "2"]);
    assert!(
        out.stderr.contains("entry_not_found") && out.stderr.contains("HTTP 404"),
        "{}",
        out.stderr
    );
    cm(s, d, 2, &["rm", "ex"]);
    cm(s, d, 0, &["rm", "ex", "--yes"]);
    assert_eq!(
        cm(s, d, 0, &["ls", "--json"]).json()["codebooks"],
        json!([])
    );
}

#[test]
fn a_checkpoint_of_several_chunks_goes_up_and_comes_back_byte_for_byte() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(&tmp.path().join("data"));
    let d = tmp.path();
    // 9 MiB of f32: three 4 MiB chunks, several 1 MiB reads and many response pieces.
    let values: Vec<f32> = (0..(9 << 18)).map(|i| (i % 1000) as f32 * 0.25).collect();
    let big = safetensors_file(&[f32_tensor("big", &values)]);
    std::fs::write(d.join("big.safetensors"), &big).unwrap();
    cm(&s, d, 0, &["create", "big", "--fingerprint-dim", "2"]);
    cm(
        &s,
        d,
        0,
        &["push", "big", "big.safetensors", "--fingerprint", "0.5,-1"],
    );
    cm(&s, d, 0, &["pull", "big", "1", "-o", "back.safetensors"]);
    assert!(std::fs::read(d.join("back.safetensors")).unwrap() == big);
    assert!(!d.join("back.safetensors.partial").exists());
}

#[test]
fn exit_codes_tell_refusals_usage_errors_and_unreachable_servers_apart() {
    let tmp = tempfile::tempdir().unwrap();
    let tokens = tmp.path().join("tokens.json");
    std::fs::write(&tokens, r#"[{"token": "cli-secret", "role": "admin"}]"#).unwrap();
    let s = Server::start_with(
        &tmp.path().join("data"),
        &["--tokens", tokens.to_str().unwrap()],
    );
    let d = tmp.path();

    // 401 without the token; with it (flag or env), the request goes through.
    let out = cm(&s, d, 1, &["ls"]);
    assert!(
        out.stderr.contains("unauthorized") && out.stderr.contains("HTTP 401"),
        "{}",
        out.stderr
    );
    cm(&s, d, 0, &["ls", "--token", "cli-secret"]);
    let o = Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["create", "c", "--fingerprint-dim", "2"])
        .env("CODEMERGE_URL", &s.base)
        .env("CODEMERGE_TOKEN", "cli-secret")
        .env("NO_PROXY", "*")
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    // 404s: the server's code and message are printed, exit 1, no file left behind.
    let out = cm(
        &s,
        d,
        1,
        &[
            "pull",
            "c",
            "7",
            "--token",
            "cli-secret",
            "-o",
            "x.safetensors",
        ],
    );
    assert!(out.stderr.contains("entry_not_found"), "{}", out.stderr);
    assert!(!d.join("x.safetensors").exists() && !d.join("x.safetensors.partial").exists());
    let out = cm(&s, d, 1, &["show", "nope", "--token", "cli-secret"]);
    assert!(out.stderr.contains("codebook_not_found"), "{}", out.stderr);
    // 422 is a refusal too.
    std::fs::write(d.join("c.safetensors"), example_checkpoint(0)).unwrap();
    let out = cm(
        &s,
        d,
        1,
        &[
            "push",
            "c",
            "c.safetensors",
            "--fingerprint",
            "1,2,3",
            "--token",
            "cli-secret",
        ],
    );
    assert!(out.stderr.contains("HTTP 422"), "{}", out.stderr);

    // Usage errors, found by the argument parser or by the CLI before anything is sent: 2.
    cm(&s, d, 2, &["push", "c", "c.safetensors"]); // no fingerprint
    cm(
        &s,
        d,
        2,
        &[
            "push",
            "c",
            "missing.safetensors",
            "--fingerprint",
            "1,2",
            "--token",
            "cli-secret",
        ],
    );
    cm(
        &s,
        d,
        2,
        &["push", "c", "c.safetensors", "--fingerprint", "one,two"],
    );
    cm(
        &s,
        d,
        2,
        &[
            "push",
            "c",
            "c.safetensors",
            "--fingerprint",
            "1,2",
            "--metadata",
            "{oops",
        ],
    );
    cm(&s, d, 2, &["pull", "c", "latest"]);
    cm(&s, d, 2, &["show", "bad name"]);
    cm(&s, d, 2, &["frobnicate"]);
    assert_eq!(run_at("https://127.0.0.1:1", d, &["ls"]).code, 2);
    assert!(cm(&s, d, 0, &["merge", "--help"])
        .stdout
        .contains("Exit codes"));

    // Nothing listening: 3, with a message that names the URL.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("http://127.0.0.1:{port}");
    let out = run_at(&url, d, &["ls"]);
    assert_eq!(out.code, 3, "{}", out.stderr);
    assert!(
        out.stderr.contains("cannot reach") && out.stderr.contains(&url),
        "{}",
        out.stderr
    );
    let log = s.log.lock().unwrap().join("\n");
    assert!(!log.contains("cli-secret"), "the token was logged");
}

/// A local file problem is a usage error (exit 2) whose message names the file and says what
/// is wrong, found before anything is sent: a directory or a missing file to push (as an entry
/// or as the base), and a download into a directory or into a folder that does not exist.
#[tokio::test]
async fn local_file_problems_are_usage_errors_found_before_anything_is_sent() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(&tmp.path().join("data"));
    let d = tmp.path();
    cm(&s, d, 0, &["create", "c", "--fingerprint-dim", "2"]);
    // A directory with no safetensors file in it (a checkpoint directory needs one).
    std::fs::create_dir(d.join("notes")).unwrap();
    std::fs::write(d.join("notes/config.json"), b"{}").unwrap();
    let no_checkpoint = "notes holds no .safetensors file";
    let missing = "cannot read missing.safetensors: No such file or directory";
    let no_folder = "cannot create nowhere/m.safetensors.partial: No such file or directory";
    let bad_size = "--shard-size must be a size such as 5GB";
    let cases: [(&[&str], &str); 6] = [
        (
            &["push", "c", "notes", "--fingerprint", "1,2"],
            no_checkpoint,
        ),
        (&["push", "c", "notes", "--base"], no_checkpoint),
        (
            &["push", "c", "missing.safetensors", "--fingerprint", "1,2"],
            missing,
        ),
        (&["push", "c", "missing.safetensors", "--base"], missing),
        (&["merge", "c", "-o", "nowhere/m.safetensors"], no_folder),
        (
            &["merge", "c", "-o", "m", "--shard-size", "5parsecs"],
            bad_size,
        ),
    ];
    for (args, message) in cases {
        let out = cm(&s, d, 2, args);
        assert!(
            out.stderr.contains(message),
            "codemerge {args:?}: {}",
            out.stderr
        );
    }
    // The server received none of those requests, and stored nothing.
    let metrics = client()
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let sent: Vec<&str> = metrics
        .lines()
        .filter(|l| l.starts_with("codemerge_http_requests_total{"))
        .filter(|l| {
            ["/entries", "/base", "/merge"]
                .iter()
                .any(|r| l.contains(r))
        })
        .collect();
    assert!(sent.is_empty(), "requests reached the server: {sent:?}");
    let shown = cm(&s, d, 0, &["show", "c"]).json();
    assert_eq!(shown["stats"]["entries"], json!(0));
    assert_eq!(shown["stats"]["logical_bytes"], json!(0));
    let mut left: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["data", "notes"], "no .partial file is left behind");
}

/// Every client subcommand's `--help` says, for each option that takes a value, what it is when
/// not given (or that it is required), and its usage line names only what is required: the
/// server's URL has a default and stays under `[OPTIONS]`.
#[test]
fn help_gives_every_option_its_default() {
    let tmp = tempfile::tempdir().unwrap();
    for sub in [
        "ls", "show", "create", "push", "pull", "merge", "rm", "stats", "export", "import",
    ] {
        let out = run_at("http://127.0.0.1:1", tmp.path(), &[sub, "--help"]);
        assert_eq!(out.code, 0, "{sub} --help: {}", out.stderr);
        let usage = out
            .stdout
            .lines()
            .find(|l| l.starts_with("Usage:"))
            .unwrap();
        assert!(
            usage.contains("[OPTIONS]") && !usage.contains("--url"),
            "{sub}: {usage}"
        );
        for option in help_options(&out.stdout) {
            let takes_value = option.split("  ").next().unwrap().contains('<');
            assert!(
                !takes_value || option.contains("default") || option.contains("required"),
                "{sub} --help does not say what this is when not given: {option}"
            );
        }
    }
}

/// The entries of the `Options:` list of a `--help`, each with its help text joined into one
/// line.
fn help_options(help: &str) -> Vec<String> {
    let mut options: Vec<String> = Vec::new();
    for line in help
        .lines()
        .skip_while(|l| *l != "Options:")
        .skip(1)
        .take_while(|l| !l.is_empty())
    {
        if line.trim_start().starts_with('-') {
            options.push(line.trim().to_string());
        } else {
            options.last_mut().unwrap().push_str(line);
        }
    }
    options
}
