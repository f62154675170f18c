//! Checkpoint directories (issue: sharded Hugging Face checkpoints): a sharded checkpoint with
//! its index and side files is one entry (and a base), given back file for file and as one
//! consolidated file, merged over all its shards' tensors, durable across `kill -9`, freed
//! whole; bad directories are 4xx and store nothing; the CLI pushes, pulls and merges
//! directories (shards of a chosen size, an index and the first entry's side files).

use std::path::Path;
use std::process::Command;

use crate::common::*;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

/// The tensors of checkpoint `i`: `a` (5 values) and `b` (3) in shard 1, `c` (4) and the
/// non-float `steps` in shard 2.
fn values(i: usize) -> [Vec<f32>; 3] {
    let v = |n: usize, k: f32| {
        (0..n)
            .map(|j| (i as f32 + 1.0) * k + j as f32 * 0.25)
            .collect()
    };
    [v(5, 1.0), v(3, -2.0), v(4, 0.5)]
}

/// Files of a checkpoint directory in upload order: (multipart part, file name, bytes).
type Dir = Vec<(&'static str, String, Vec<u8>)>;

/// A `save_pretrained`-like directory of checkpoint `i`: its files in upload order.
fn directory(i: usize) -> Dir {
    let [a, b, c] = values(i);
    let pt = [("format", "pt")];
    let s1 = safetensors_file_with(&[f32_tensor("a", &a), f32_tensor("b", &b)], &pt);
    let s2 = safetensors_file_with(
        &[f32_tensor("c", &c), i64_tensor("steps", &[i as i64])],
        &pt,
    );
    let (n1, n2) = (
        "model-00001-of-00002.safetensors",
        "model-00002-of-00002.safetensors",
    );
    let index = json!({"metadata": {"total_size": 64},
        "weight_map": {"a": n1, "b": n1, "c": n2, "steps": n2}});
    // Over one chunk (4 MiB), so a side file spans several.
    let tokenizer: Vec<u8> = (0..(5 << 20)).map(|j: usize| (j * 31 + i) as u8).collect();
    vec![
        ("checkpoint", n1.to_string(), s1),
        ("checkpoint", n2.to_string(), s2),
        (
            "file",
            "config.json".into(),
            br#"{"model_type": "tiny"}"#.to_vec(),
        ),
        (
            "file",
            "model.safetensors.index.json".into(),
            index.to_string().into_bytes(),
        ),
        ("file", "tokenizer.json".into(), tokenizer),
    ]
}

fn form_of(mut form: Form, files: &[(&'static str, String, Vec<u8>)]) -> Form {
    for (part, name, bytes) in files {
        let p = Part::bytes(bytes.clone()).file_name(name.clone());
        form = form.part(*part, p.mime_str("application/octet-stream").unwrap());
    }
    form
}

fn fingerprint(i: usize) -> Form {
    let fp = [
        [1.0f32, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 0.0],
    ][i % 4];
    Form::new().text("fingerprint", serde_json::to_string(&fp).unwrap())
}

async fn put_base_dir(c: &reqwest::Client, s: &Server, name: &str, i: usize) -> (u16, Value) {
    let r = c
        .put(s.url(&format!("/v1/codebooks/{name}/base")))
        .multipart(form_of(Form::new(), &directory(i)))
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

/// Every file of `dir` is listed and given back byte for byte under `path`.
async fn assert_files(
    c: &reqwest::Client,
    s: &Server,
    path: &str,
    dir: &[(&str, String, Vec<u8>)],
) {
    let (st, list) = get_json(c, s, &format!("{path}/files")).await;
    assert_eq!(st, 200, "{list}");
    let want: Vec<Value> = dir
        .iter()
        .map(|(part, name, bytes)| {
            let kind = if *part == "checkpoint" {
                "safetensors"
            } else {
                "file"
            };
            json!({"name": name, "bytes": bytes.len(), "kind": kind})
        })
        .collect();
    assert_eq!(list["files"], Value::Array(want));
    for (_, name, bytes) in dir {
        let got = get_bytes(c, s, &format!("{path}/files/{name}")).await;
        assert!(
            got == *bytes,
            "{path}/files/{name} differs from what was pushed"
        );
    }
}

#[tokio::test]
async fn a_sharded_checkpoint_is_one_entry_given_back_file_for_file_and_merged_whole() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(tmp.path());
    let c = client();
    create(&c, &s, "hf", json!({"fingerprint_dim": 3})).await;
    for i in 0..3 {
        let (st, body) = upload(&c, &s, "hf", form_of(fingerprint(i), &directory(i))).await;
        assert_eq!(st, 201, "{body}");
        let total: usize = directory(i).iter().map(|f| f.2.len()).sum();
        assert_eq!(
            body["logical_bytes"],
            json!(total),
            "every file's bytes count"
        );
    }
    let (st, body) = put_base_dir(&c, &s, "hf", 3).await;
    assert_eq!(st, 201, "{body}");
    for i in 0..3 {
        assert_files(
            &c,
            &s,
            &format!("/v1/codebooks/hf/entries/{}", i + 1),
            &directory(i),
        )
        .await;
    }
    assert_files(&c, &s, "/v1/codebooks/hf/base", &directory(3)).await;

    // One consolidated file: every shard's tensors, the shards' metadata.
    let one = get_bytes(&c, &s, "/v1/codebooks/hf/entries/2/checkpoint").await;
    let [a, b, cc] = values(1);
    assert_eq!(read_f32(&one, "a"), a);
    assert_eq!(read_f32(&one, "b"), b);
    assert_eq!(read_f32(&one, "c"), cc);
    let (_, meta) = safetensors::SafeTensors::read_metadata(&one).unwrap();
    assert_eq!(meta.metadata().as_ref().unwrap()["format"], "pt");

    // A merge sees one checkpoint: linear 0.5/0.3/0.2 against the weighted sum in f64.
    let w = [0.5, 0.3, 0.2];
    let req = json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": w, "method": "linear"});
    let (_, merged) = merge_bytes(&c, &s, "hf", req).await;
    for (t, name) in ["a", "b", "c"].iter().enumerate() {
        let want: Vec<f64> = (0..values(0)[t].len())
            .map(|e| (0..3).map(|i| w[i] * values(i)[t][e] as f64).sum())
            .collect();
        assert_close(&read_f32(&merged, name), &want, 1e-6);
    }
    let (_, meta) = safetensors::SafeTensors::read_metadata(&merged).unwrap();
    assert_eq!(meta.metadata().as_ref().unwrap()["format"], "pt");

    // Acknowledged is durable: after kill -9 every file is still there.
    let dir = tmp.path().to_path_buf();
    s.kill9();
    let s = Server::start(&dir);
    assert_files(&c, &s, "/v1/codebooks/hf/entries/3", &directory(2)).await;
    assert_eq!(delete(&c, &s, "/v1/codebooks/hf").await, 204);
    assert!(
        eventually(std::time::Duration::from_secs(5), || chunk_files(&dir)
            .is_empty())
        .await,
        "deleting the codebook frees every shard and side file"
    );
}

/// An upload of `files` into `hf` answers 4xx and stores nothing.
async fn refused(
    c: &reqwest::Client,
    s: &Server,
    files: &[(&'static str, String, Vec<u8>)],
    want: (u16, &str, &str),
) {
    let (st, body) = upload(c, s, "hf", form_of(fingerprint(0), files)).await;
    assert_eq!(st, want.0, "{body}");
    assert_eq!(body["error"]["code"], want.1, "{body}");
    let msg = body["error"]["message"].as_str().unwrap_or("");
    assert!(msg.contains(want.2), "`{msg}` should say `{}`", want.2);
}

#[tokio::test]
async fn bad_checkpoint_directories_are_refused_and_store_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(tmp.path());
    let c = client();
    create(&c, &s, "hf", json!({"fingerprint_dim": 3})).await;
    // Refused uploads are sent small (a 1 KiB tokenizer: the 5 MiB one's chunks are the first
    // test's) and each on a connection of its own, so that no answer depends on how much of a
    // refused body the server reads before it closes, nor on a connection it closed after one.
    let mut good = directory(0);
    good[4].2.truncate(1 << 10);
    let c = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .no_proxy()
        .build()
        .unwrap();
    let with = |k: usize, f: (&'static str, &str, Vec<u8>)| {
        let mut d = good.clone();
        d[k] = (f.0, f.1.to_string(), f.2);
        d
    };
    let n1 = "model-00001-of-00002.safetensors";
    let index = |map: Value| json!({"weight_map": map}).to_string().into_bytes();
    let shard_with_a = safetensors_file(&[f32_tensor("a", &[1.0; 5]), i64_tensor("steps", &[1])]);
    let cases: Vec<(Dir, (u16, &str, &str))> = vec![
        (
            with(
                1,
                (
                    "checkpoint",
                    "model-00002-of-00002.safetensors",
                    shard_with_a,
                ),
            ),
            (422, "invalid_upload", "tensor `a` is in both"),
        ),
        (
            with(
                3,
                (
                    "file",
                    "model.safetensors.index.json",
                    index(json!({"a": n1, "b": n1, "c": n1, "steps": n1})),
                ),
            ),
            (
                422,
                "invalid_upload",
                "but it is in `model-00002-of-00002.safetensors`",
            ),
        ),
        (
            with(
                3,
                (
                    "file",
                    "model.safetensors.index.json",
                    index(json!({"a": n1, "b": n1})),
                ),
            ),
            (
                422,
                "invalid_upload",
                "(in `model-00002-of-00002.safetensors`)",
            ),
        ),
        (
            with(
                3,
                (
                    "file",
                    "model.safetensors.index.json",
                    b"{not json".to_vec(),
                ),
            ),
            (422, "invalid_upload", "is not JSON"),
        ),
        (
            with(2, ("file", "../config.json", b"{}".to_vec())),
            (422, "invalid_upload", "is not allowed"),
        ),
        (
            with(2, ("file", ".env", b"{}".to_vec())),
            (422, "invalid_upload", "is not allowed"),
        ),
        (
            with(2, ("file", "tokenizer.json", b"{}".to_vec())),
            (422, "invalid_upload", "appears twice"),
        ),
        (
            with(2, ("file", "more.safetensors.index.json", b"{}".to_vec())),
            (422, "invalid_upload", "two indexes"),
        ),
        (
            with(1, ("checkpoint", "model.bin", directory(0)[1].2.clone())),
            (422, "invalid_upload", "must be a `.safetensors` file"),
        ),
        (
            with(4, ("file", "big.bin", vec![0u8; (64 << 20) + 1])),
            (413, "payload_too_large", "file `big.bin` is over"),
        ),
    ];
    for (files, want) in cases {
        refused(&c, &s, &files, want).await;
    }
    // A `file` part without a file name, and `parent` with a directory.
    let nameless = fingerprint(0).part("file", Part::bytes(b"{}".to_vec()));
    let nameless = form_of(nameless, &good[..2]);
    let (st, body) = upload(&c, &s, "hf", nameless).await;
    assert_eq!(
        (st, body["error"]["code"].as_str()),
        (422, Some("invalid_upload")),
        "{body}"
    );
    let delta = form_of(fingerprint(0).text("parent", "base"), &good);
    let (st, body) = upload(&c, &s, "hf", delta).await;
    assert_eq!(st, 422, "{body}");

    let (_, list) = get_json(&c, &s, "/v1/codebooks/hf/entries").await;
    assert_eq!(list["entries"], json!([]), "nothing was stored");
    assert!(
        eventually(std::time::Duration::from_secs(5), || chunk_files(
            tmp.path()
        )
        .is_empty())
        .await,
        "no chunk outlives a refused upload"
    );

    // Unknown files are 404; a codebook holding a directory archives (tests/it/archives.rs
    // checks what the archive holds).
    let (st, _) = upload(&c, &s, "hf", form_of(fingerprint(0), &good)).await;
    assert_eq!(st, 201);
    let (st, body) = get_json(&c, &s, "/v1/codebooks/hf/entries/1/files/nope.json").await;
    assert_eq!(
        (st, body["error"]["code"].as_str()),
        (404, Some("file_not_found")),
        "{body}"
    );
    let r = c
        .get(s.url("/v1/codebooks/hf/archive"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
}

fn codemerge(url: &str, dir: &Path, args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(args)
        .current_dir(dir)
        .env("CODEMERGE_URL", url)
        .env_remove("CODEMERGE_TOKEN")
        .env("NO_PROXY", "*")
        .output()
        .expect("the binary runs");
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (
        o.status.code().unwrap_or(-1),
        text(&o.stdout),
        text(&o.stderr),
    )
}

fn write_dir(dir: &Path, files: &[(&'static str, String, Vec<u8>)]) {
    std::fs::create_dir_all(dir).unwrap();
    for (_, name, bytes) in files {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
}

#[tokio::test]
async fn the_cli_pushes_pulls_and_merges_checkpoint_directories() {
    let tmp = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    let s = Server::start(tmp.path());
    let c = client();
    create(&c, &s, "hf", json!({"fingerprint_dim": 3})).await;
    let w = work.path();
    for i in 0..2 {
        let d = w.join(format!("ckpt{i}"));
        write_dir(&d, &directory(i));
        std::fs::create_dir_all(d.join("subdir")).unwrap();
        let fp = ["1,0,0", "0,1,0"][i];
        let (code, out, err) = codemerge(
            &s.base,
            w,
            &["push", "hf", d.to_str().unwrap(), "--fingerprint", fp],
        );
        assert_eq!(code, 0, "{out}{err}");
        assert!(
            err.contains("leaving out"),
            "the subdirectory is named: {err}"
        );
    }
    // pull: a directory by default for a checkpoint of several files, byte for byte.
    let (code, out, err) = codemerge(&s.base, w, &["pull", "hf", "2"]);
    assert_eq!(code, 0, "{out}{err}");
    for (_, name, bytes) in directory(1) {
        assert!(
            std::fs::read(w.join("entry-2").join(&name)).unwrap() == bytes,
            "{name}"
        );
    }
    // export and import: the directories come back through the archive, file for file.
    let (code, out, err) = codemerge(&s.base, w, &["export", "hf", "-o", "hf.tar"]);
    assert_eq!(code, 0, "{out}{err}");
    let (code, out, err) = codemerge(&s.base, w, &["import", "hf.tar", "--name", "hf2"]);
    assert_eq!(code, 0, "{out}{err}");
    for i in 0..2 {
        let seq = (i + 1).to_string();
        let (code, out, err) = codemerge(&s.base, w, &["pull", "hf2", &seq, "-o", "back/"]);
        assert_eq!(code, 0, "{out}{err}");
        for (_, name, bytes) in directory(i) {
            let got = std::fs::read(w.join("back").join(&name)).unwrap();
            assert!(got == bytes, "entry {seq}: {name} through the archive");
        }
        std::fs::remove_dir_all(w.join("back")).unwrap();
    }
    // merge into a directory: shards of at most 24 bytes of data, an index, the side files.
    let req = [
        "merge",
        "hf",
        "--strategy",
        "explicit",
        "--seqs",
        "1,2",
        "--weights",
        "0.25,0.75",
        "--method",
        "linear",
        "-o",
        "merged",
        "--shard-size",
        "24",
    ];
    let (code, out, err) = codemerge(&s.base, w, &req);
    assert_eq!(code, 0, "{out}{err}");
    let m = w.join("merged");
    let index: Value =
        serde_json::from_slice(&std::fs::read(m.join("model.safetensors.index.json")).unwrap())
            .unwrap();
    let map = index["weight_map"].as_object().unwrap();
    assert_eq!(map.len(), 4, "{index}");
    let mut seen = std::collections::BTreeMap::new();
    for (tensor, file) in map {
        let bytes = std::fs::read(m.join(file.as_str().unwrap())).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let data: usize = st.tensors().iter().map(|(_, t)| t.data().len()).sum();
        assert!(data <= 24 || st.len() == 1, "{file} holds {data} bytes");
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["format"], "pt");
        if tensor != "steps" {
            seen.insert(tensor.clone(), read_f32(&bytes, tensor));
        }
    }
    for (t, name) in ["a", "b", "c"].iter().enumerate() {
        let want: Vec<f64> = (0..values(0)[t].len())
            .map(|e| 0.25 * values(0)[t][e] as f64 + 0.75 * values(1)[t][e] as f64)
            .collect();
        assert_close(&seen[*name], &want, 1e-6);
    }
    assert!(
        std::fs::read(m.join("config.json")).unwrap() == directory(0)[2].2,
        "the first entry's config"
    );
    assert!(std::fs::read(m.join("tokenizer.json")).unwrap() == directory(0)[4].2);
    // A directory without a safetensors file is a usage error, before anything is sent.
    let empty = w.join("empty");
    write_dir(&empty, &[("file", "config.json".into(), b"{}".to_vec())]);
    let (code, _, err) = codemerge(
        &s.base,
        w,
        &[
            "push",
            "hf",
            empty.to_str().unwrap(),
            "--fingerprint",
            "1,0,0",
        ],
    );
    assert_eq!(code, 2, "{err}");
}

/// A server that answers every request with `answer(request line)` (the whole response, as
/// bytes), then hangs up; `count` connections, then the thread ends.
fn fake_server(count: usize, answer: fn(&str) -> Vec<u8>) -> String {
    use std::io::{BufRead, BufReader, Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming().take(count) {
            let mut stream = stream.unwrap();
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let (mut line, mut request, mut body_len) = (String::new(), String::new(), 0);
            while reader.read_line(&mut line).unwrap() > 0 && line != "\r\n" {
                if request.is_empty() {
                    request = line.trim().to_string();
                }
                if let Some(n) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    body_len = n.trim().parse().unwrap();
                }
                line.clear();
            }
            let mut body = vec![0; body_len];
            reader.read_exact(&mut body).unwrap();
            let _ = stream.write_all(&answer(&request));
        }
    });
    url
}

/// A merged file of three 16-byte tensors (one shard each at `--shard-size 16`).
fn merged_file() -> Vec<u8> {
    let t = |name: &str| f32_tensor(name, &[1.0, 2.0, 3.0, 4.0]);
    safetensors_file(&[t("a"), t("b"), t("c")])
}

/// 200 with the merged file's headers; `keep` of its bytes sent, then the connection closes.
fn merge_answer(keep: usize) -> Vec<u8> {
    let file = merged_file();
    let mut out = format!(
        "HTTP/1.1 200 OK\r\ncontent-type: application/octet-stream\r\ncontent-length: {}\r\n\
         x-codemerge-selected: 1\r\nx-codemerge-weights: 1\r\nx-codemerge-method: linear\r\n\
         connection: close\r\n\r\n",
        file.len()
    )
    .into_bytes();
    out.extend_from_slice(&file[..keep.min(file.len())]);
    out
}

fn error_answer() -> Vec<u8> {
    let body = r#"{"error": {"code": "internal", "message": "the listing failed"}}"#;
    format!(
        "HTTP/1.1 500 Internal Server Error\r\ncontent-type: application/json\r\n\
         content-length: {}\r\nconnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// What a merge into `out` left in `w`: the names of the entries there beginning with `out`.
fn left_behind(w: &Path, out: &str) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(w)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(out))
        .collect();
    names.sort();
    names
}

#[tokio::test]
async fn a_merge_into_a_directory_is_named_only_once_complete() {
    let tmp = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let s = Server::start(tmp.path());
    let c = client();
    create(&c, &s, "hf", json!({"fingerprint_dim": 3})).await;
    let d = w.join("ckpt");
    write_dir(&d, &directory(0));
    let (code, out, err) = codemerge(
        &s.base,
        w,
        &["push", "hf", "ckpt", "--fingerprint", "1,0,0"],
    );
    assert_eq!(code, 0, "{out}{err}");
    let merge = |url: &str, out: &str| {
        let args = [
            "merge",
            "hf",
            "--strategy",
            "explicit",
            "--seqs",
            "1",
            "--weights",
            "1",
        ];
        let mut args = args.to_vec();
        args.extend(["--method", "linear", "-o", out, "--shard-size", "16"]);
        codemerge(url, w, &args)
    };

    // Refused by the server (no entry 7): exit 1, nothing named `m1`, no `m1.partial`.
    let args = [
        "merge",
        "hf",
        "--strategy",
        "explicit",
        "--seqs",
        "7",
        "--weights",
        "1",
    ];
    let (code, _, err) = codemerge(
        &s.base,
        w,
        &[&args[..], &["-o", "m1", "--shard-size", "16"]].concat(),
    );
    assert_eq!(code, 1, "{err}");
    assert_eq!(left_behind(w, "m1"), Vec::<String>::new());

    // Cut off in the second shard: exit 3, and the first shard, written whole, is gone too.
    let cut = fake_server(1, |_| merge_answer(merged_file().len() - 20));
    let (code, _, err) = merge(&cut, "m2");
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("cut off"), "{err}");
    assert_eq!(left_behind(w, "m2"), Vec::<String>::new());

    // Every shard written, then the side files cannot be listed: still no `m3`.
    let listing_fails = fake_server(2, |request| match request.contains("/merge") {
        true => merge_answer(usize::MAX),
        false => error_answer(),
    });
    let (code, _, err) = merge(&listing_fails, "m3");
    assert_eq!(code, 3, "{err}");
    assert_eq!(left_behind(w, "m3"), Vec::<String>::new());

    // A `.partial` a killed run left is cleared; the merge lands whole under its name.
    write_dir(
        &w.join("m4.partial"),
        &[(
            "file",
            "model-00009-of-00009.safetensors".into(),
            b"stale".to_vec(),
        )],
    );
    let (code, out, err) = merge(&s.base, "m4");
    assert_eq!(code, 0, "{out}{err}");
    assert_eq!(left_behind(w, "m4"), vec!["m4".to_string()]);
    let mut files: Vec<String> = std::fs::read_dir(w.join("m4"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let shards = files.iter().filter(|f| f.ends_with(".safetensors")).count();
    assert!(
        shards > 1 && !files.iter().any(|f| f.contains("00009")),
        "{files:?}"
    );
    assert!(files.contains(&"config.json".to_string()), "{files:?}");

    // An existing empty directory is fine; a non-empty one is a usage error that touches nothing.
    std::fs::create_dir(w.join("m5")).unwrap();
    let (code, out, err) = merge(&s.base, "m5/");
    assert_eq!(code, 0, "{out}{err}");
    assert_eq!(left_behind(w, "m5"), vec!["m5".to_string()]);
    let (code, _, err) = merge(&s.base, "m5");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not empty"), "{err}");
    assert_eq!(
        std::fs::read_dir(w.join("m5")).unwrap().count(),
        files.len()
    );
    assert_eq!(left_behind(w, "m5"), vec!["m5".to_string()]);
}

/// `good`'s shards, config and index with side files of `big` bytes each (sent from one shared
/// buffer) and a last one of `last` bytes.
fn with_side_files(good: &Dir, big: &bytes::Bytes, count: usize, last: usize) -> Form {
    let small: Dir = good
        .iter()
        .filter(|f| f.1 != "tokenizer.json")
        .cloned()
        .collect();
    let mut form = form_of(fingerprint(0), &small);
    let sizes = std::iter::repeat_n(big.len(), count).chain([last]);
    for (i, n) in sizes.enumerate() {
        let body = reqwest::Body::from(big.slice(..n));
        let part = Part::stream_with_length(body, n as u64).file_name(format!("side-{i}.bin"));
        form = form.part("file", part);
    }
    form
}

#[tokio::test]
async fn side_files_may_total_256_mib_and_not_a_byte_more() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(tmp.path());
    let c = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .no_proxy()
        .build()
        .unwrap();
    create(&c, &s, "hf", json!({"fingerprint_dim": 3})).await;
    let good = directory(0);
    // The limits of src/codebook/ingest/files.rs: 64 MiB a file, 256 MiB in all.
    let (per_file, total) = (64usize << 20, 256usize << 20);
    let small: usize = good
        .iter()
        .filter(|f| f.0 == "file" && f.1 != "tokenizer.json")
        .map(|f| f.2.len())
        .sum();
    let big = bytes::Bytes::from((0..per_file).map(|j| (j * 7) as u8).collect::<Vec<u8>>());
    let last = total - 3 * per_file - small;

    // One byte over, in the last byte of the last file: 413, nothing stored.
    let form = with_side_files(&good, &big, 3, last + 1);
    let (st, body) = upload(&c, &s, "hf", form).await;
    assert_eq!(
        (st, body["error"]["code"].as_str()),
        (413, Some("payload_too_large")),
        "{body}"
    );
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(msg.contains(&format!("over {total} bytes in all")), "{msg}");
    let (_, list) = get_json(&c, &s, "/v1/codebooks/hf/entries").await;
    assert_eq!(list["entries"], json!([]), "nothing was stored");
    assert!(
        eventually(std::time::Duration::from_secs(10), || chunk_files(
            tmp.path()
        )
        .is_empty())
        .await,
        "no chunk outlives the refused upload"
    );

    // Exactly the limit: stored, and listed with every byte.
    let (st, body) = upload(&c, &s, "hf", with_side_files(&good, &big, 3, last)).await;
    assert_eq!(st, 201, "{body}");
    let (_, files) = get_json(&c, &s, "/v1/codebooks/hf/entries/1/files").await;
    let side: u64 = files["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == "file")
        .map(|f| f["bytes"].as_u64().unwrap())
        .sum();
    assert_eq!(side, total as u64, "{files}");
    let got = get_bytes(&c, &s, "/v1/codebooks/hf/entries/1/files/side-3.bin").await;
    assert!(
        got.len() == last && got[..] == big[..last],
        "the last side file, byte for byte"
    );
}
