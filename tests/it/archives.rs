//! Codebook archives (`GET`/`PUT /v1/codebooks/{name}/archive`): a codebook exported from the
//! embedded engines and imported into PostgreSQL + S3 comes back with the same seqs, records,
//! byte-identical checkpoints and base, and scores that agree with a float64 computation of
//! their own; it survives `kill -9`, and exporting it again gives the same bytes. Cut,
//! corrupted and hostile archives are 4xx, create nothing and leave no chunk behind.
//!
//! The tar files are read and written here by code of this file's own (ustar, octal sizes,
//! pax `path` records for names ustar cannot hold), not the server's.

use serde_json::{json, Value};

use crate::common::leverage::rows_leverage;
use crate::common::*;

/// Members of a ustar archive, in order (name, bytes), a pax extended header's `path` record
/// naming the member after it; panics on anything else.
fn members(tar: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut at = 0;
    let mut path = None;
    while tar[at..at + 512].iter().any(|&b| b != 0) {
        let h = &tar[at..at + 512];
        let field = |r: std::ops::Range<usize>| {
            String::from_utf8(h[r].split(|&b| b == 0).next().unwrap().to_vec()).unwrap()
        };
        let (prefix, name) = (field(345..500), field(0..100));
        let name = if prefix.is_empty() {
            name
        } else {
            format!("{prefix}/{name}")
        };
        let size_text = std::str::from_utf8(&h[124..135]).unwrap();
        let size = usize::from_str_radix(size_text, 8).unwrap();
        assert_eq!(&h[257..263], b"ustar\0");
        let data = tar[at + 512..at + 512 + size].to_vec();
        match h[156] {
            b'x' => {
                let text = String::from_utf8(data).unwrap();
                let (len, record) = text.split_once(' ').unwrap();
                assert_eq!(len.parse::<usize>().unwrap(), text.len(), "one record");
                let p = record.strip_prefix("path=").unwrap().strip_suffix('\n');
                path = Some(p.unwrap().to_string());
            }
            b'0' => out.push((path.take().unwrap_or(name), data)),
            t => panic!("member type {t}"),
        }
        at += 512 + size.div_ceil(512) * 512;
    }
    assert!(tar[at..].iter().all(|&b| b == 0) && tar.len() - at >= 1024);
    out
}

/// A ustar header for `name` claiming `size` bytes, of tar type `kind`.
fn header(name: &str, size: usize, kind: u8) -> Vec<u8> {
    let mut h = vec![0u8; 512];
    let (prefix, name) = match name.len() > 100 {
        true => name.rsplit_once('/').unwrap(),
        false => ("", name),
    };
    h[..name.len()].copy_from_slice(name.as_bytes());
    h[345..345 + prefix.len()].copy_from_slice(prefix.as_bytes());
    h[100..107].copy_from_slice(b"0000644");
    h[108..115].copy_from_slice(b"0000000");
    h[116..123].copy_from_slice(b"0000000");
    h[124..135].copy_from_slice(format!("{size:011o}").as_bytes());
    h[136..147].copy_from_slice(b"00000000000");
    h[156] = kind;
    h[257..265].copy_from_slice(b"ustar\x0000");
    h[148..156].fill(b' ');
    let sum: u32 = h.iter().map(|&b| u32::from(b)).sum();
    h[148..155].copy_from_slice(format!("{sum:06o}\0").as_bytes());
    h
}

/// A pax `path` record for `name`: its length in decimal counts the record's own bytes.
fn path_record(name: &str) -> Vec<u8> {
    let rest = " path=\n".len() + name.len();
    let digits = (1..).find(|&d| (rest + d).to_string().len() == d).unwrap();
    format!("{} path={name}\n", rest + digits).into_bytes()
}

/// A pax extended header member whose records are `records`.
fn extended(records: &[u8]) -> Vec<u8> {
    let mut out = header("PaxHeaders/x", records.len(), b'x');
    out.extend_from_slice(records);
    out.resize(out.len().next_multiple_of(512), 0);
    out
}

/// Whether ustar's fields hold `name`: 100 bytes, or a folder of up to 155 and 100 after it.
fn fits_ustar(name: &str) -> bool {
    name.len() <= 100
        || name
            .rsplit_once('/')
            .is_some_and(|(folder, file)| folder.len() <= 155 && file.len() <= 100)
}

/// A tar of `members`, each a regular file whose header tells its true size, led by a pax
/// `path` record when ustar cannot hold its name.
fn tar(members: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, data) in members {
        if !fits_ustar(name) {
            out.extend(extended(&path_record(name)));
            out.extend(header(&name[..100], data.len(), b'0'));
            out.extend_from_slice(data);
            out.resize(out.len().next_multiple_of(512), 0);
            continue;
        }
        out.extend(header(name, data.len(), b'0'));
        out.extend_from_slice(data);
        out.resize(out.len().next_multiple_of(512), 0);
    }
    out.resize(out.len() + 1024, 0);
    out
}

async fn get_archive(c: &reqwest::Client, s: &Server, name: &str) -> Vec<u8> {
    let r = c
        .get(s.url(&format!("/v1/codebooks/{name}/archive")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "application/x-tar");
    let len: usize = r.headers()["content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let body = r.bytes().await.unwrap().to_vec();
    assert_eq!(body.len(), len);
    body
}

async fn put_archive(c: &reqwest::Client, s: &Server, name: &str, body: Vec<u8>) -> (u16, Value) {
    let url = s.url(&format!("/v1/codebooks/{name}/archive"));
    let r = c.put(url).body(body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// A codebook with a base, evictions (so seqs have gaps), pins and metadata; returns the
/// fingerprints pushed, by seq.
async fn fill(c: &reqwest::Client, s: &Server, name: &str) -> Vec<(u64, Vec<f32>)> {
    let cfg = json!({"fingerprint_dim": 3, "capacity": 4, "lambda": 0.01});
    create(c, s, name, cfg).await;
    let base = safetensors_file(&[
        f32_tensor("w", &[0.5, -1.0, 2.0]),
        i64_tensor("steps", &[7]),
    ]);
    let r = c
        .put(s.url(&format!("/v1/codebooks/{name}/base")))
        .body(base)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let mut pushed = Vec::new();
    for i in 1..=7u64 {
        let x = i as f32;
        let z = vec![x.sin(), (2.0 * x).cos(), 1.0 + 0.1 * x];
        let file = safetensors_file(&[
            f32_tensor("w", &[x, -x, 0.25 * x]),
            i64_tensor("steps", &[7]),
        ]);
        let form = entry_form(&z, file).text("metadata", json!({"step": i}).to_string());
        let (st, body) = upload(c, s, name, form).await;
        assert_eq!(st, 201, "{body}");
        pushed.push((i, z));
        if i == 2 {
            let url = s.url(&format!("/v1/codebooks/{name}/entries/2"));
            let r = c
                .patch(url)
                .json(&json!({"pinned": true}))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 200);
        }
    }
    pushed
}

async fn scores(c: &reqwest::Client, s: &Server, name: &str) -> Vec<(u64, f64)> {
    let (st, body) = get_json(c, s, &format!("/v1/codebooks/{name}/leverage")).await;
    assert_eq!(st, 200, "{body}");
    let pair = |e: &Value| (e["seq"].as_u64().unwrap(), e["score"].as_f64().unwrap());
    body["scores"]
        .as_array()
        .unwrap()
        .iter()
        .map(pair)
        .collect()
}

async fn entries(c: &reqwest::Client, s: &Server, name: &str) -> Value {
    let (st, body) = get_json(c, s, &format!("/v1/codebooks/{name}/entries")).await;
    assert_eq!(st, 200);
    body["entries"].clone()
}

#[tokio::test]
async fn a_codebook_moves_from_the_embedded_engines_to_postgres_and_s3_whole() {
    let dir = tempfile::tempdir().unwrap();
    let origin = Server::start(dir.path());
    let c = client();
    let pushed = fill(&c, &origin, "run").await;
    let archive = get_archive(&c, &origin, "run").await;

    // The layout, read with this file's own tar reader.
    let m = members(&archive);
    let names: Vec<&str> = m.iter().map(|(n, _)| n.as_str()).collect();
    let kept = seqs_of(&entries(&c, &origin, "run").await);
    assert_eq!(kept.len(), 4);
    assert!(
        kept.contains(&2),
        "the pinned entry is never evicted: {kept:?}"
    );
    let mut want = vec!["codebook.json".to_string(), "base.safetensors".to_string()];
    for seq in &kept {
        for f in ["entry.json", "fingerprint.f32", "checkpoint.safetensors"] {
            want.push(format!("entries/{seq}/{f}"));
        }
    }
    assert_eq!(names, want);
    let descriptor: Value = serde_json::from_slice(&m[0].1).unwrap();
    assert_eq!(
        descriptor["version"], 1,
        "without checkpoint directories, the layout servers before them read"
    );
    assert_eq!(descriptor["next_seq"], 8);
    assert_eq!(descriptor["entries"], 4);

    let engine = Engine::pg_s3();
    let fleet_dir = tempfile::tempdir().unwrap();
    let fleet = engine.start(fleet_dir.path());
    let (st, body) = put_archive(&c, &fleet, "moved", archive.clone()).await;
    assert_eq!(st, 201, "{body}");
    assert_eq!(
        (body["name"].as_str(), body["entries"].as_u64()),
        (Some("moved"), Some(4))
    );

    // kill -9 right after the 201: the import was durable.
    fleet.kill9();
    let fleet = engine.start(fleet_dir.path());
    assert_same_codebook(&c, (&origin, "run"), (&fleet, "moved"), &kept).await;

    // Scores against float64 of this suite's own, from the fingerprints pushed.
    let rows: Vec<&[f32]> = kept
        .iter()
        .map(|s| pushed.iter().find(|(q, _)| q == s).unwrap().1.as_slice())
        .collect();
    let want = rows_leverage(&rows, 0.01);
    for ((seq, got), w) in scores(&c, &fleet, "moved").await.iter().zip(&want) {
        assert!((got - w).abs() <= 1e-9 * w.abs(), "seq {seq}: {got} vs {w}");
    }

    // The same state exports to the same bytes; seqs go on from the origin's next seq.
    assert_eq!(get_archive(&c, &fleet, "moved").await, archive);
    let file = safetensors_file(&[f32_tensor("w", &[1.0, 2.0, 3.0]), i64_tensor("steps", &[7])]);
    let (st, body) = upload(&c, &fleet, "moved", entry_form(&[0.0, 1.0, 2.0], file)).await;
    assert_eq!((st, body["seq"].as_u64()), (201, Some(8)), "{body}");

    // A name that is taken: 409, and the codebook there is untouched.
    let (st, body) = put_archive(&c, &fleet, "moved", archive).await;
    assert_eq!(
        (st, body["error"]["code"].as_str()),
        (409, Some("codebook_exists")),
        "{body}"
    );
    assert_eq!(
        entries(&c, &fleet, "moved").await.as_array().unwrap().len(),
        4
    );
}

/// Codebook `a` on one server and `b` on another hold the same config, entries, checkpoints,
/// base and scores.
async fn assert_same_codebook(
    c: &reqwest::Client,
    a: (&Server, &str),
    b: (&Server, &str),
    seqs: &[u64],
) {
    let (_, ca) = get_json(c, a.0, &format!("/v1/codebooks/{}", a.1)).await;
    let (_, cb) = get_json(c, b.0, &format!("/v1/codebooks/{}", b.1)).await;
    assert_eq!(ca["config"], cb["config"]);
    assert_eq!(ca["stats"]["logical_bytes"], cb["stats"]["logical_bytes"]);
    assert_eq!(entries(c, a.0, a.1).await, entries(c, b.0, b.1).await);
    let base = |n: &str| format!("/v1/codebooks/{n}/base");
    assert_eq!(
        get_bytes(c, a.0, &base(a.1)).await,
        get_bytes(c, b.0, &base(b.1)).await
    );
    for seq in seqs {
        let path = |n: &str| format!("/v1/codebooks/{n}/entries/{seq}/checkpoint");
        assert_eq!(
            get_bytes(c, a.0, &path(a.1)).await,
            get_bytes(c, b.0, &path(b.1)).await
        );
    }
    let (sa, sb) = (scores(c, a.0, a.1).await, scores(c, b.0, b.1).await);
    assert_eq!(sa.len(), sb.len());
    for ((qa, xa), (qb, xb)) in sa.iter().zip(&sb) {
        assert_eq!(qa, qb);
        assert!(
            (xa - xb).abs() <= 1e-12 * xa.abs(),
            "seq {qa}: {xa} vs {xb}"
        );
    }
}

/// Replaces member `name`'s bytes with what `f` makes of them.
fn with(
    m: &[(String, Vec<u8>)],
    name: &str,
    f: impl Fn(&[u8]) -> Vec<u8>,
) -> Vec<(String, Vec<u8>)> {
    let mut out = m.to_vec();
    let i = out
        .iter()
        .position(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no {name}"));
    out[i].1 = f(&out[i].1);
    out
}

/// The descriptor with `key` set to `value`.
fn descriptor_with(m: &[(String, Vec<u8>)], key: &str, value: Value) -> Vec<u8> {
    tar(&with(m, "codebook.json", |b| {
        let mut d: Value = serde_json::from_slice(b).unwrap();
        d[key] = value.clone();
        d.to_string().into_bytes()
    }))
}

/// The archive with member `at`'s header claiming `size` bytes (its data unchanged).
fn lying_size(m: &[(String, Vec<u8>)], at: usize, size: usize) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, (name, data)) in m.iter().enumerate() {
        out.extend(header(name, if i == at { size } else { data.len() }, b'0'));
        out.extend_from_slice(data);
        out.resize(out.len().next_multiple_of(512), 0);
    }
    out.resize(out.len() + 1024, 0);
    out
}

/// Hostile variants of a valid archive `a` (members `m`, first entry `e1`, second `e2`):
/// (what, archive, status, error code).
fn hostile(
    a: &[u8],
    m: &[(String, Vec<u8>)],
    e1: u64,
    e2: u64,
) -> Vec<(&'static str, Vec<u8>, u16, &'static str)> {
    let entry = |seq: u64, f: &str| format!("entries/{seq}/{f}");
    let ckpt = m
        .iter()
        .position(|(n, _)| *n == entry(e1, "checkpoint.safetensors"))
        .unwrap();
    let renamed = |from: &str, to: &str| {
        let mut r = m.to_vec();
        r.iter_mut()
            .filter(|(n, _)| n == from)
            .for_each(|(n, _)| *n = to.to_string());
        tar(&r)
    };
    let first_entry: Vec<_> = m
        .iter()
        .filter(|(n, _)| n.starts_with(&format!("entries/{e1}/")))
        .cloned()
        .collect();
    let mut twice = m[..2].to_vec();
    twice.extend(first_entry.iter().cloned());
    twice.extend(first_entry.iter().cloned());
    let mut swapped = m[..2].to_vec();
    swapped.extend(
        m.iter()
            .filter(|(n, _)| n.starts_with(&format!("entries/{e2}/")))
            .cloned(),
    );
    swapped.extend(first_entry.iter().cloned());
    let mut link = m.to_vec();
    link.truncate(1);
    let mut link_tar = tar(&link);
    link_tar.truncate(link_tar.len() - 1024);
    link_tar.extend(header("base.safetensors", 0, b'2'));
    link_tar.resize(link_tar.len() + 1024, 0);
    let nan = f32::NAN.to_le_bytes();
    let other_schema =
        safetensors_file(&[f32_tensor("v", &[1.0, 2.0, 3.0]), i64_tensor("steps", &[7])]);
    let mut corrupted = a.to_vec();
    // A letter of the base's member name, in the header after the descriptor's.
    corrupted[512 + m[0].1.len().next_multiple_of(512) + 3] ^= 0x20;
    let ia = "invalid_archive";
    vec![
        ("an empty body", Vec::new(), 422, ia),
        (
            "not a tar",
            b"hello, this is not an archive".repeat(40),
            422,
            ia,
        ),
        ("a cut in a checkpoint", a[..a.len() / 2].to_vec(), 422, ia),
        ("no end marker", a[..a.len() - 1024].to_vec(), 422, ia),
        ("a corrupted header", corrupted, 422, ia),
        (
            "a path outside",
            renamed(
                &entry(e1, "entry.json"),
                &format!("../entries/{e1}/entry.json"),
            ),
            422,
            ia,
        ),
        (
            "an absolute path",
            renamed("codebook.json", "/codebook.json"),
            422,
            ia,
        ),
        ("a seq twice", tar(&twice), 422, ia),
        ("seqs out of order", tar(&swapped), 422, ia),
        ("a symlink", link_tar, 422, ia),
        (
            "a short fingerprint",
            tar(&with(m, &entry(e1, "fingerprint.f32"), |b| b[..8].to_vec())),
            422,
            ia,
        ),
        (
            "a NaN fingerprint",
            tar(&with(m, &entry(e1, "fingerprint.f32"), |b| {
                [&nan, &b[4..]].concat()
            })),
            422,
            "non_finite_value",
        ),
        (
            "a size that says more",
            lying_size(m, ckpt, m[ckpt].1.len() + 700),
            422,
            "invalid_safetensors",
        ),
        (
            "a size that says less",
            lying_size(m, ckpt, m[ckpt].1.len() - 8),
            422,
            "invalid_safetensors",
        ),
        (
            "another schema",
            tar(&with(m, &entry(e2, "checkpoint.safetensors"), |_| {
                other_schema.clone()
            })),
            422,
            "schema_mismatch",
        ),
        (
            "a seq the record denies",
            tar(&with(m, &entry(e1, "entry.json"), |b| {
                let mut e: Value = serde_json::from_slice(b).unwrap();
                e["seq"] = json!(e1 + 100);
                e.to_string().into_bytes()
            })),
            422,
            ia,
        ),
        (
            "a seq past next_seq",
            descriptor_with(m, "next_seq", json!(e1)),
            422,
            ia,
        ),
        (
            "another format version",
            descriptor_with(m, "version", json!(3)),
            422,
            ia,
        ),
        (
            "an unknown descriptor field",
            descriptor_with(m, "owner", json!("me")),
            422,
            ia,
        ),
        (
            "more entries promised",
            descriptor_with(m, "entries", json!(9)),
            422,
            ia,
        ),
        (
            "an invalid config",
            descriptor_with(m, "config", {
                let d: Value = serde_json::from_slice(&m[0].1).unwrap();
                let mut c = d["config"].clone();
                c["fingerprint_dim"] = json!(0);
                c
            }),
            422,
            "invalid_config",
        ),
        (
            "an empty checkpoint",
            tar(&with(m, &entry(e1, "checkpoint.safetensors"), |_| {
                Vec::new()
            })),
            422,
            "invalid_safetensors",
        ),
        (
            "a member after the end marker",
            {
                let mut after = a.to_vec();
                after.extend(header("extra", 0, b'0'));
                after.resize(after.len() + 1024, 0);
                after
            },
            422,
            ia,
        ),
        (
            "a base promised but absent",
            tar(&m
                .iter()
                .filter(|(n, _)| n != "base.safetensors")
                .cloned()
                .collect::<Vec<_>>()),
            422,
            ia,
        ),
    ]
}

#[tokio::test]
async fn cut_corrupted_and_hostile_archives_create_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let origin = Server::start(dir.path());
    let c = client();
    fill(&c, &origin, "run").await;
    let archive = get_archive(&c, &origin, "run").await;
    let m = members(&archive);
    let kept = seqs_of(&entries(&c, &origin, "run").await);

    let empty_dir = tempfile::tempdir().unwrap();
    let s = Server::start(empty_dir.path());
    for (what, body, status, code) in hostile(&archive, &m, kept[0], kept[1]) {
        let (st, answer) = put_archive(&c, &s, "x", body).await;
        assert_eq!(
            (st, answer["error"]["code"].as_str()),
            (status, Some(code)),
            "{what}: {answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.len() > 20, "{what}: {message}");
        assert_eq!(get_json(&c, &s, "/v1/codebooks/x").await.0, 404, "{what}");
        assert_eq!(
            chunk_files(empty_dir.path()).len(),
            0,
            "{what} left chunks behind"
        );
    }
    // After all that, the archive itself imports.
    let (st, body) = put_archive(&c, &s, "x", archive).await;
    assert_eq!(st, 201, "{body}");
    assert_eq!(seqs_of(&entries(&c, &s, "x").await), kept);
}

#[tokio::test]
async fn readers_export_and_only_admins_import() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.json");
    let t = json!([
        {"token": "r-secret", "role": "reader"},
        {"token": "w-secret", "role": "writer"},
        {"token": "a-secret", "role": "admin"},
    ]);
    std::fs::write(&tokens, t.to_string()).unwrap();
    let s = Server::start_with(
        &dir.path().join("data"),
        &["--tokens", tokens.to_str().unwrap()],
    );
    let c = client();
    let r = c
        .put(s.url("/v1/codebooks/a"))
        .bearer_auth("a-secret")
        .json(&json!({"fingerprint_dim": 2}));
    assert_eq!(r.send().await.unwrap().status().as_u16(), 201);
    let get = |token: &'static str| {
        c.get(s.url("/v1/codebooks/a/archive"))
            .bearer_auth(token)
            .send()
    };
    let archive = get("r-secret").await.unwrap();
    assert_eq!(archive.status().as_u16(), 200);
    let archive = archive.bytes().await.unwrap().to_vec();
    assert_eq!(
        members(&archive).len(),
        1,
        "an empty codebook is its descriptor alone"
    );
    let put = |token: &'static str| {
        c.put(s.url("/v1/codebooks/b/archive"))
            .bearer_auth(token)
            .body(archive.clone())
            .send()
    };
    assert_eq!(put("r-secret").await.unwrap().status().as_u16(), 403);
    assert_eq!(put("w-secret").await.unwrap().status().as_u16(), 403);
    assert_eq!(put("a-secret").await.unwrap().status().as_u16(), 201);
    let unauth = c
        .get(s.url("/v1/codebooks/a/archive"))
        .send()
        .await
        .unwrap();
    assert_eq!(unauth.status().as_u16(), 401);
}

/// The descriptor of an empty codebook's archive with `next_seq` set to `next`.
async fn empty_with_next_seq(c: &reqwest::Client, s: &Server, next: u64) -> Vec<u8> {
    create(c, s, "empty", json!({"fingerprint_dim": 2})).await;
    let m = members(&get_archive(c, s, "empty").await);
    descriptor_with(&m, "next_seq", json!(next))
}

#[tokio::test]
async fn a_next_seq_no_server_could_have_written_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    // Seqs start at 1 (seq 0 names no member an import reads) and stay in i64 (PostgreSQL's
    // bigint); the next upload's seq is next_seq, and the one after it next_seq + 1.
    for next in [0, i64::MAX as u64 + 1, u64::MAX] {
        let body = empty_with_next_seq(&c, &s, next).await;
        let (st, answer) = put_archive(&c, &s, "x", body).await;
        assert_eq!(
            (st, answer["error"]["code"].as_str()),
            (422, Some("invalid_archive")),
            "next_seq {next}: {answer}"
        );
        assert_eq!(get_json(&c, &s, "/v1/codebooks/x").await.0, 404);
    }
    // A next seq past the entries (evicted ones) is kept: the next upload takes it.
    let body = empty_with_next_seq(&c, &s, 1000).await;
    let (st, answer) = put_archive(&c, &s, "x", body).await;
    assert_eq!(st, 201, "{answer}");
    let file = safetensors_file(&[f32_tensor("w", &[1.0])]);
    let (st, entry) = upload(&c, &s, "x", entry_form(&[1.0, 0.5], file)).await;
    assert_eq!((st, entry["seq"].as_u64()), (201, Some(1000)), "{entry}");
}

#[tokio::test]
async fn metadata_the_server_accepted_comes_back_through_an_archive() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "run", json!({"fingerprint_dim": 2})).await;
    // 64 KiB of metadata as sent; the server keeps the numbers, and writes 1e15 back as
    // 1000000000000000.0.
    let numbers = vec!["1e15"; 60 * 1024 / 5].join(",");
    let metadata = format!("{{\"a\":[{numbers}]}}");
    assert!(metadata.len() <= 64 * 1024);
    let file = safetensors_file(&[f32_tensor("w", &[1.0])]);
    let form = entry_form(&[1.0, 0.5], file).text("metadata", metadata);
    let (st, body) = upload(&c, &s, "run", form).await;
    assert_eq!(st, 201, "{body}");
    let archive = get_archive(&c, &s, "run").await;
    let (st, answer) = put_archive(&c, &s, "copy", archive).await;
    assert_eq!(st, 201, "{answer}");
    let (_, original) = get_json(&c, &s, "/v1/codebooks/run/entries/1").await;
    let (_, copy) = get_json(&c, &s, "/v1/codebooks/copy/entries/1").await;
    assert_eq!(copy["metadata"], original["metadata"]);
}

#[tokio::test]
async fn the_schema_outlives_the_entries_that_fixed_it() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "run", json!({"fingerprint_dim": 2})).await;
    let file = safetensors_file(&[f32_tensor("w", &[1.0, 2.0])]);
    let (st, body) = upload(&c, &s, "run", entry_form(&[1.0, 0.5], file)).await;
    assert_eq!(st, 201, "{body}");
    assert_eq!(delete(&c, &s, "/v1/codebooks/run/entries/1").await, 204);
    let archive = get_archive(&c, &s, "run").await;
    let (st, answer) = put_archive(&c, &s, "copy", archive).await;
    assert_eq!(st, 201, "{answer}");
    // The first checkpoint fixed the schema; its entry is gone, the schema is not.
    let other = || safetensors_file(&[f32_tensor("v", &[1.0])]);
    for name in ["run", "copy"] {
        let (st, body) = upload(&c, &s, name, entry_form(&[1.0, 0.5], other())).await;
        assert_eq!(
            (st, body["error"]["code"].as_str()),
            (422, Some("schema_mismatch")),
            "{name}: {body}"
        );
    }
    // A schema that names a tensor twice is none a checkpoint fixes.
    let m = members(&get_archive(&c, &s, "run").await);
    let w = json!({"name": "w", "dtype": "F32", "shape": [2]});
    let twice = descriptor_with(&m, "schema", json!({"tensors": [w, w]}));
    let (st, answer) = put_archive(&c, &s, "twice", twice).await;
    assert_eq!(
        (st, answer["error"]["code"].as_str()),
        (422, Some("invalid_archive")),
        "{answer}"
    );
}

#[tokio::test]
async fn an_export_outlives_the_evictions_of_what_it_sends() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(
        &c,
        &s,
        "run",
        json!({"fingerprint_dim": 2, "capacity": 3, "eviction": "oldest"}),
    )
    .await;
    let file = |i: u64| {
        let values: Vec<f32> = (0..1 << 22).map(|j| (i * 7 + j) as f32).collect();
        safetensors_file(&[f32_tensor("w", &values)])
    };
    let z = |i: u64| vec![(i as f32).sin(), (i as f32).cos()];
    for i in 1..=3 {
        let (st, body) = upload(&c, &s, "run", entry_form(&z(i), file(i))).await;
        assert_eq!(st, 201, "{body}");
    }
    // The answer starts (its snapshot pinned; 48 MiB, more than the server and the socket
    // buffer), then every entry in it is evicted.
    let mut answer = c
        .get(s.url("/v1/codebooks/run/archive"))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 200);
    let len = answer.content_length().unwrap() as usize;
    let mut body = answer.chunk().await.unwrap().unwrap().to_vec();
    for i in 4..=6 {
        let (st, up) = upload(&c, &s, "run", entry_form(&z(i), file(i))).await;
        assert_eq!(st, 201, "{up}");
    }
    assert_eq!(seqs_of(&entries(&c, &s, "run").await), vec![4, 5, 6]);
    while let Some(piece) = answer.chunk().await.unwrap() {
        body.extend_from_slice(&piece);
    }
    assert_eq!(body.len(), len);
    let m = members(&body);
    for seq in 1..=3u64 {
        let name = format!("entries/{seq}/checkpoint.safetensors");
        let got = &m.iter().find(|(n, _)| *n == name).unwrap().1;
        assert!(*got == file(seq), "{name} is not what was uploaded");
    }
    let (st, answer) = put_archive(&c, &s, "old", body).await;
    assert_eq!(st, 201, "{answer}");
    assert_eq!(seqs_of(&entries(&c, &s, "old").await), vec![1, 2, 3]);
}

/// Files of a checkpoint directory in upload order: (a shard, file name, bytes).
type Dir = Vec<(bool, String, Vec<u8>)>;

const SHARDS: [&str; 2] = [
    "model-00001-of-00002.safetensors",
    "model-00002-of-00002.safetensors",
];

/// The tensors of checkpoint `i`: `a` (5 values) and `b` (3), `c` (4), and `steps`.
fn values(i: usize) -> [Vec<f32>; 3] {
    let v = |n: usize, k: f32| {
        (0..n)
            .map(|j| (i as f32 + 1.0) * k + j as f32 * 0.25)
            .collect()
    };
    [v(5, 1.0), v(3, -2.0), v(4, 0.5)]
}

/// A `save_pretrained`-like directory of checkpoint `i`: `a` and `b` in the first shard, `c`
/// and `steps` in the second, an index, a config and a tokenizer (over one 4 MiB chunk when
/// `big`); `odd` adds a side file whose name ends in `.safetensors`.
fn directory(i: usize, big: bool, odd: bool) -> Dir {
    let [a, b, c] = values(i);
    let pt = [("format", "pt")];
    let s1 = safetensors_file_with(&[f32_tensor("a", &a), f32_tensor("b", &b)], &pt);
    let s2 = safetensors_file_with(
        &[f32_tensor("c", &c), i64_tensor("steps", &[i as i64])],
        &pt,
    );
    let [n1, n2] = SHARDS;
    let index = json!({"metadata": {"total_size": 64},
        "weight_map": {"a": n1, "b": n1, "c": n2, "steps": n2}});
    let len = if big { 5 << 20 } else { 3000 };
    let tokenizer: Vec<u8> = (0..len).map(|j: usize| (j * 31 + i) as u8).collect();
    let mut d = vec![
        (true, n1.to_string(), s1),
        (
            false,
            "config.json".into(),
            br#"{"model_type": "tiny"}"#.to_vec(),
        ),
        (true, n2.to_string(), s2),
        (
            false,
            "model.safetensors.index.json".into(),
            index.to_string().into_bytes(),
        ),
        (false, "tokenizer.json".into(), tokenizer),
    ];
    if odd {
        d.push((false, "extra.safetensors".into(), b"not a shard".to_vec()));
    }
    d
}

/// The multipart parts of `dir`: `checkpoint` parts for shards, `file` parts for the rest.
fn dir_form(mut form: reqwest::multipart::Form, dir: &Dir) -> reqwest::multipart::Form {
    for (shard, name, bytes) in dir {
        let part = reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone());
        form = form.part(if *shard { "checkpoint" } else { "file" }, part);
    }
    form
}

/// `dir` in the order its archive members come: shards, then side files, each in upload
/// order.
fn member_order(dir: &Dir) -> Vec<(bool, String, Vec<u8>)> {
    let (mut shards, side): (Dir, Dir) = dir.iter().cloned().partition(|f| f.0);
    shards.extend(side);
    shards
}

fn listing(dir: &Dir) -> Value {
    let names = |shard: bool| -> Vec<&str> {
        let files = dir.iter().filter(|f| f.0 == shard);
        files.map(|f| f.1.as_str()).collect()
    };
    json!({"shards": names(true), "side": names(false)})
}

/// A codebook `hf` with a directory base (checkpoint 9), directory entries 1 (checkpoint 0,
/// its tokenizer over one chunk when `big`) and 3 (checkpoint 1, with a side file named like a shard),
/// and entry 2, one file (checkpoint 2); returns the directories by seq (0 for the base).
async fn fill_directories(c: &reqwest::Client, s: &Server, big: bool) -> Vec<(u64, Dir)> {
    create(c, s, "hf", json!({"fingerprint_dim": 3})).await;
    let fp = |z: [f32; 3]| {
        reqwest::multipart::Form::new().text("fingerprint", serde_json::to_string(&z).unwrap())
    };
    let (d1, d3) = (directory(0, big, false), directory(1, false, true));
    let (st, body) = upload(c, s, "hf", dir_form(fp([1.0, 0.0, 0.0]), &d1)).await;
    assert_eq!(st, 201, "{body}");
    let [a, b, cc] = values(2);
    let one = safetensors_file(&[
        f32_tensor("a", &a),
        f32_tensor("b", &b),
        f32_tensor("c", &cc),
        i64_tensor("steps", &[2]),
    ]);
    let (st, body) = upload(c, s, "hf", entry_form(&[0.0, 1.0, 0.0], one)).await;
    assert_eq!(st, 201, "{body}");
    let (st, body) = upload(c, s, "hf", dir_form(fp([0.0, 0.0, 1.0]), &d3)).await;
    assert_eq!(st, 201, "{body}");
    let base = directory(9, false, false);
    let r = c
        .put(s.url("/v1/codebooks/hf/base"))
        .multipart(dir_form(reqwest::multipart::Form::new(), &base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    vec![(0, base), (1, d1), (3, d3)]
}

/// The URL path of the base (seq 0) or an entry.
fn stored_path(name: &str, seq: u64) -> String {
    match seq {
        0 => format!("/v1/codebooks/{name}/base"),
        seq => format!("/v1/codebooks/{name}/entries/{seq}"),
    }
}

#[tokio::test]
async fn checkpoint_directories_travel_in_archives_file_for_file() {
    let dir = tempfile::tempdir().unwrap();
    let origin = Server::start(dir.path());
    let c = client();
    let dirs = fill_directories(&c, &origin, true).await;
    let archive = get_archive(&c, &origin, "hf").await;

    // The layout: each directory's files under its folder, shards first, as pushed.
    let m = members(&archive);
    let mut want: Vec<(String, Option<Vec<u8>>)> = vec![("codebook.json".into(), None)];
    let files_of = |seq: u64, want: &mut Vec<(String, Option<Vec<u8>>)>| {
        let d = &dirs.iter().find(|d| d.0 == seq).unwrap().1;
        for (_, file, bytes) in member_order(d) {
            let folder = if seq == 0 {
                "base".to_string()
            } else {
                format!("entries/{seq}/files")
            };
            want.push((format!("{folder}/{file}"), Some(bytes)));
        }
    };
    files_of(0, &mut want);
    for seq in 1..=3 {
        want.push((format!("entries/{seq}/entry.json"), None));
        want.push((format!("entries/{seq}/fingerprint.f32"), None));
        match seq {
            2 => want.push(("entries/2/checkpoint.safetensors".into(), None)),
            _ => files_of(seq, &mut want),
        }
    }
    assert_eq!(m.len(), want.len());
    for ((name, bytes), (want_name, want_bytes)) in m.iter().zip(&want) {
        assert_eq!(name, want_name);
        if let Some(w) = want_bytes {
            assert!(bytes == w, "{name} is not the file pushed");
        }
    }
    let descriptor: Value = serde_json::from_slice(&m[0].1).unwrap();
    assert_eq!(descriptor["version"], 2);
    assert_eq!(descriptor["base_files"], listing(&dirs[0].1));
    let entry = |seq: u64| -> Value {
        let at = m
            .iter()
            .position(|(n, _)| *n == format!("entries/{seq}/entry.json"));
        serde_json::from_slice(&m[at.unwrap()].1).unwrap()
    };
    assert_eq!(entry(1)["files"], listing(&dirs[1].1));
    assert_eq!(entry(3)["files"]["side"][3], "extra.safetensors");
    assert!(entry(2).get("files").is_none());

    // Imported under a new name (into PostgreSQL + S3): the same files, byte for byte,
    // listed the same.
    let other_dir = tempfile::tempdir().unwrap();
    let engine = Engine::pg_s3();
    let other = engine.start(other_dir.path());
    let (st, body) = put_archive(&c, &other, "moved", archive.clone()).await;
    assert_eq!((st, body["entries"].as_u64()), (201, Some(3)), "{body}");
    for (seq, d) in &dirs {
        let (_, la) = get_json(&c, &origin, &format!("{}/files", stored_path("hf", *seq))).await;
        let (st, lb) = get_json(&c, &other, &format!("{}/files", stored_path("moved", *seq))).await;
        assert_eq!((st, &la), (200, &lb), "files of {seq}");
        assert_eq!(lb["files"].as_array().unwrap().len(), d.len());
        for (shard, file, bytes) in d {
            let got = get_bytes(
                &c,
                &other,
                &format!("{}/files/{file}", stored_path("moved", *seq)),
            )
            .await;
            assert!(got == *bytes, "{seq}: {file} differs from what was pushed");
            let kind = lb["files"]
                .as_array()
                .unwrap()
                .iter()
                .find(|f| f["name"] == *file);
            let want_kind = if *shard { "safetensors" } else { "file" };
            assert_eq!(kind.unwrap()["kind"], want_kind, "{seq}: {file}");
        }
    }
    for seq in 1..=3 {
        let path = |n: &str| format!("/v1/codebooks/{n}/entries/{seq}/checkpoint");
        assert_eq!(
            get_bytes(&c, &origin, &path("hf")).await,
            get_bytes(&c, &other, &path("moved")).await
        );
    }
    let (_, ca) = get_json(&c, &origin, "/v1/codebooks/hf").await;
    let (_, cb) = get_json(&c, &other, "/v1/codebooks/moved").await;
    assert_eq!(ca["stats"]["logical_bytes"], cb["stats"]["logical_bytes"]);

    // A merge over the three: the same bytes on both servers, and the weighted sum in f64.
    let w = [0.5, 0.3, 0.2];
    let req = json!({"strategy": "explicit", "seqs": [1, 2, 3], "weights": w, "method": "linear"});
    let (_, merged) = merge_bytes(&c, &origin, "hf", req.clone()).await;
    let (_, moved) = merge_bytes(&c, &other, "moved", req).await;
    assert!(
        merged == moved,
        "the imported codebook merges to other bytes"
    );
    let checkpoint_of = [0, 2, 1];
    for (t, name) in ["a", "b", "c"].iter().enumerate() {
        let want: Vec<f64> = (0..values(0)[t].len())
            .map(|e| {
                (0..3)
                    .map(|i| w[i] * values(checkpoint_of[i])[t][e] as f64)
                    .sum()
            })
            .collect();
        assert_close(&read_f32(&moved, name), &want, 1e-6);
    }

    // Exported again, the same archive.
    assert_eq!(get_archive(&c, &other, "moved").await, archive);
}

/// Hostile variants of archive members `m` of [`fill_directories`]' codebook, whose entry 1
/// is `d1`: (what, archive, status, error code).
fn hostile_directories(
    m: &[(String, Vec<u8>)],
    d1: &Dir,
) -> Vec<(&'static str, Vec<u8>, u16, &'static str)> {
    let file = |f: &str| format!("entries/1/files/{f}");
    let with_listing = |m: &[(String, Vec<u8>)], edit: &dyn Fn(&mut Value)| {
        with(m, "entries/1/entry.json", |b| {
            let mut e: Value = serde_json::from_slice(b).unwrap();
            edit(&mut e["files"]);
            e.to_string().into_bytes()
        })
    };
    let renamed = |to: &str| {
        let mut r = with_listing(m, &|l| l["side"][0] = json!(to));
        let at = r
            .iter()
            .position(|(n, _)| *n == file("config.json"))
            .unwrap();
        r[at].0 = file(to);
        tar(&r)
    };
    let config_at = m
        .iter()
        .position(|(n, _)| *n == file("config.json"))
        .unwrap();
    let mut listed_twice = with_listing(m, &|l| {
        l["side"]
            .as_array_mut()
            .unwrap()
            .insert(0, json!("config.json"))
    });
    listed_twice.insert(config_at, m[config_at].clone());
    let mut sent_twice = m.to_vec();
    sent_twice.insert(config_at, m[config_at].clone());
    let lone: Vec<_> = with_listing(m, &|l| *l = json!({"shards": [SHARDS[0]], "side": []}))
        .into_iter()
        .filter(|(n, _)| !n.starts_with("entries/1/files/") || *n == file(SHARDS[0]))
        .collect();
    let missing: Vec<_> = m
        .iter()
        .filter(|(n, _)| *n != file("tokenizer.json"))
        .cloned()
        .collect();
    let unmapped = with(m, &file("model.safetensors.index.json"), |_| {
        let [n1, n2] = SHARDS;
        json!({"weight_map": {"a": n1, "b": n1, "c": n1, "steps": n2}})
            .to_string()
            .into_bytes()
    });
    let shard_as_side = with_listing(m, &|l| {
        *l = json!({"shards": [SHARDS[0]],
            "side": [SHARDS[1], "config.json", "model.safetensors.index.json", "tokenizer.json"]})
    });
    let tokenizer_at = m
        .iter()
        .position(|(n, _)| *n == file("tokenizer.json"))
        .unwrap();
    assert!(d1.iter().any(|f| f.1 == "tokenizer.json"));
    let ia = "invalid_archive";
    vec![
        ("a file name with a space", renamed("con fig.json"), 422, ia),
        (
            "a file name with a path",
            renamed("sub/config.json"),
            422,
            ia,
        ),
        (
            "a file name with a dot first",
            renamed(".config.json"),
            422,
            ia,
        ),
        ("a file listed twice", tar(&listed_twice), 422, ia),
        ("a file sent twice", tar(&sent_twice), 422, ia),
        ("a lone shard listed", tar(&lone), 422, ia),
        ("a listed file missing", tar(&missing), 422, ia),
        ("a shard the index maps elsewhere", tar(&unmapped), 422, ia),
        (
            "a shard listed as a side file",
            tar(&shard_as_side),
            422,
            ia,
        ),
        (
            "a side file over its limit",
            lying_size(m, tokenizer_at, (64 << 20) + 1),
            422,
            ia,
        ),
        (
            "a directory in a version 1 archive",
            descriptor_with(m, "version", json!(1)),
            422,
            ia,
        ),
        (
            "a shard that is not safetensors",
            tar(&with(m, &file(SHARDS[0]), |_| b"not safetensors".to_vec())),
            422,
            "invalid_safetensors",
        ),
    ]
}

#[tokio::test]
async fn hostile_checkpoint_directories_in_archives_create_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let origin = Server::start(dir.path());
    let c = client();
    // Small files: a refused archive's answer comes before the rest of its body is sent.
    let dirs = fill_directories(&c, &origin, false).await;
    let archive = get_archive(&c, &origin, "hf").await;
    let m = members(&archive);

    let empty_dir = tempfile::tempdir().unwrap();
    let s = Server::start(empty_dir.path());
    for (what, body, status, code) in hostile_directories(&m, &dirs[1].1) {
        let (st, answer) = put_archive(&c, &s, "x", body).await;
        assert_eq!(
            (st, answer["error"]["code"].as_str()),
            (status, Some(code)),
            "{what}: {answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.len() > 20, "{what}: {message}");
        assert_eq!(get_json(&c, &s, "/v1/codebooks/x").await.0, 404, "{what}");
        assert!(
            eventually(std::time::Duration::from_secs(5), || chunk_files(
                empty_dir.path()
            )
            .is_empty())
            .await,
            "{what} left chunks behind"
        );
    }
    let (st, body) = put_archive(&c, &s, "x", archive).await;
    assert_eq!(st, 201, "{body}");
}

/// A codebook `name` whose entry 1 is a checkpoint directory with a side file of a
/// `len`-byte name (holding `{}`); returns that file's name.
async fn with_file_name_of(c: &reqwest::Client, s: &Server, name: &str, len: usize) -> String {
    create(c, s, name, json!({"fingerprint_dim": 3})).await;
    let mut d = directory(0, false, false);
    let file = format!("{}.json", "n".repeat(len - 5));
    d.push((false, file.clone(), b"{}".to_vec()));
    let form = reqwest::multipart::Form::new().text("fingerprint", "[1, 0, 0]");
    let (st, body) = upload(c, s, name, dir_form(form, &d)).await;
    assert_eq!(st, 201, "{body}");
    file
}

#[tokio::test]
async fn file_names_of_100_101_and_255_bytes_travel_in_archives() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    // 100 bytes of file name fit a ustar name field (the folder goes in its prefix); 101 and
    // up to the 255 that uploads allow come in a pax `path` record.
    for len in [100, 101, 255] {
        let name = format!("n{len}");
        let file = with_file_name_of(&c, &s, &name, len).await;
        let archive = get_archive(&c, &s, &name).await;
        let m = members(&archive);
        let member = format!("entries/1/files/{file}");
        assert!(m.iter().any(|(n, d)| *n == member && d == b"{}"), "{len}");
        let extended = (0..archive.len()).step_by(512).any(|at| {
            let h = &archive[at..at + 512];
            h[156] == b'x' && &h[257..262] == b"ustar"
        });
        assert_eq!(
            extended,
            len > 100,
            "an extended header iff the name needs one"
        );
        if len == 100 {
            // No long name: this file's ustar writer, which knows the format and not the
            // server, gives the same bytes, as for every archive before pax.
            assert_eq!(tar(&m), archive);
        }
        let copy = format!("{name}-again");
        let (st, body) = put_archive(&c, &s, &copy, archive.clone()).await;
        assert_eq!(st, 201, "{body}");
        let path = format!("/v1/codebooks/{copy}/entries/1/files/{file}");
        assert_eq!(get_bytes(&c, &s, &path).await, b"{}");
        assert_eq!(
            get_archive(&c, &s, &copy).await,
            archive,
            "{len}: exported again"
        );
    }
}

#[tokio::test]
async fn hostile_pax_headers_are_refused_and_create_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let origin = Server::start(dir.path());
    let c = client();
    let file = with_file_name_of(&c, &origin, "long", 255).await;
    let m = members(&get_archive(&c, &origin, "long").await);
    let at = m.iter().position(|(n, _)| n.ends_with(&file)).unwrap();
    // The archive with member `at` led by an extended header holding `records`.
    let with_records = |records: &[u8]| {
        let mut out = tar(&m[..at]);
        out.truncate(out.len() - 1024);
        out.extend(extended(records));
        let (_, data) = &m[at];
        out.extend(header("stand-in.json", data.len(), b'0'));
        out.extend_from_slice(data);
        out.resize(out.len().next_multiple_of(512), 0);
        let mut rest = tar(&m[at + 1..]);
        out.append(&mut rest);
        out
    };
    let real = format!("entries/1/files/{file}");
    let mut longer = path_record(&real);
    longer.splice(0..3, b"999".iter().copied());
    let mut shorter = path_record(&real);
    shorter.splice(0..3, b"100".iter().copied());
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "its own records, as exported",
            with_records(&path_record(&real)),
        ),
        (
            "a length that is not a number",
            with_records(format!("2x7 path={real}\n").as_bytes()),
        ),
        ("a record longer than the header", with_records(&longer)),
        (
            "a record length short of its newline",
            with_records(&shorter),
        ),
        (
            "a path with `..`",
            with_records(&path_record("entries/1/files/../../../etc/passwd")),
        ),
        (
            "a path with `..` to the listed name",
            with_records(&path_record(&format!("entries/2/../1/files/{file}"))),
        ),
        (
            "an absolute path",
            with_records(&path_record(&format!("/{real}"))),
        ),
        (
            "a size record",
            with_records(&[path_record(&real), b"9 size=2\n".to_vec()].concat()),
        ),
    ];
    let (sane, cases) = cases.split_first().unwrap();
    // The harness itself builds an archive the server takes.
    let (st, answer) = put_archive(&c, &origin, "sane", sane.1.clone()).await;
    assert_eq!(st, 201, "{}: {answer}", sane.0);
    let path = format!("/v1/codebooks/sane/entries/1/files/{file}");
    assert_eq!(get_bytes(&c, &origin, &path).await, b"{}");
    let empty_dir = tempfile::tempdir().unwrap();
    let s = Server::start(empty_dir.path());
    for (what, body) in cases.iter().cloned() {
        let (st, answer) = put_archive(&c, &s, "x", body).await;
        assert_eq!(
            (st, answer["error"]["code"].as_str()),
            (422, Some("invalid_archive")),
            "{what}: {answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("extended header")
                || message.contains("component")
                || message.contains("absolute"),
            "{what}: {message}"
        );
        assert_eq!(get_json(&c, &s, "/v1/codebooks/x").await.0, 404, "{what}");
        assert!(
            eventually(std::time::Duration::from_secs(5), || chunk_files(
                empty_dir.path()
            )
            .is_empty())
            .await,
            "{what} left chunks behind"
        );
    }
}
