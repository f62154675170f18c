//! One function per subcommand: build the request, send it, print the answer. Human text on
//! stdout by default, the server's JSON with `--json`; progress and errors on stderr.

use std::path::{Path, PathBuf};

use reqwest::multipart::Form;
use reqwest::Method;
use serde_json::{json, Map, Value};

use super::client::{self, file_body, read_json, usage, Client, Result};
use super::dir;
use super::progress::human_bytes;
use super::*;

pub async fn run(cmd: ClientCommand) -> Result<()> {
    match cmd {
        ClientCommand::Ls(a) => ls(a).await,
        ClientCommand::Show(a) => show(a).await,
        ClientCommand::Create(a) => create(a).await,
        ClientCommand::Push(a) => push(a).await,
        ClientCommand::Pull(a) => pull(a).await,
        ClientCommand::Export(a) => export(a).await,
        ClientCommand::Import(a) => import(a).await,
        ClientCommand::Merge(a) => merge(*a).await,
        ClientCommand::Pin(a) => pin(a, true).await,
        ClientCommand::Unpin(a) => pin(a, false).await,
        ClientCommand::Rm(a) => rm(a).await,
        ClientCommand::Stats(a) => stats(a).await,
    }
}

fn client(s: &ServerOpts) -> Result<Client> {
    Client::new(&s.url, s.token.clone().filter(|t| !t.is_empty()))
}

/// A codebook name goes into the path as is; the server's rule (`[A-Za-z0-9._-]`) needs no
/// escaping, and anything else is refused here rather than sent somewhere unexpected.
fn cb_path(name: &str) -> Result<String> {
    if name.is_empty()
        || !name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
    {
        return Err(usage(format!(
            "`{name}` is not a codebook name (letters, digits, `.`, `_`, `-`)"
        )));
    }
    Ok(format!("/v1/codebooks/{name}"))
}

fn print_json(v: &Value) {
    println!(
        "{}",
        serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string())
    );
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

/// `--x JSON` or `--x @FILE`.
fn json_arg(flag: &str, v: &str) -> Result<Value> {
    let text = match v.strip_prefix('@') {
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| usage(format!("{flag}: cannot read {path}: {e}")))?,
        None => v.to_string(),
    };
    serde_json::from_str(&text).map_err(|e| usage(format!("{flag}: not valid JSON: {e}")))
}

/// A vector given as a JSON file (an array, or an object holding one under `key`) or as a
/// comma-separated list of numbers.
fn vector_arg(flag: &str, key: &str, v: &str) -> Result<Vec<f64>> {
    let path = Path::new(v);
    if path.is_file() {
        let text = std::fs::read_to_string(path)
            .map_err(|e| usage(format!("{flag}: cannot read {v}: {e}")))?;
        let doc: Value = serde_json::from_str(&text)
            .map_err(|e| usage(format!("{flag}: {v} is not JSON: {e}")))?;
        let arr = doc.get(key).unwrap_or(&doc);
        return serde_json::from_value(arr.clone()).map_err(|_| {
            usage(format!(
                "{flag}: {v} holds neither a JSON array of numbers nor {{\"{key}\": [...]}}"
            ))
        });
    }
    v.split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|_| {
            usage(format!(
                "{flag}: `{v}` is neither a file nor a comma-separated list of numbers"
            ))
        })
}

async fn ls(a: LsArgs) -> Result<()> {
    let c = client(&a.server)?;
    let Some(name) = a.codebook else {
        let v = c.get_json("/v1/codebooks").await?;
        if a.server.json {
            print_json(&v);
            return Ok(());
        }
        println!(
            "{:<32} {:>8} {:>12} {:>12}",
            "NAME", "ENTRIES", "LOGICAL", "STORED"
        );
        for cb in v["codebooks"].as_array().into_iter().flatten() {
            let s = &cb["stats"];
            println!(
                "{:<32} {:>8} {:>12} {:>12}",
                cb["name"].as_str().unwrap_or(""),
                u(&s["entries"]),
                human_bytes(u(&s["logical_bytes"])),
                human_bytes(u(&s["stored_bytes"]))
            );
        }
        return Ok(());
    };
    let base = cb_path(&name)?;
    // Page through; `--limit` caps the total.
    let mut after = a.after.unwrap_or(0);
    let mut left = a.limit.unwrap_or(u64::MAX);
    let mut all = Vec::new();
    while left > 0 {
        let page = left.min(1000);
        let v = c
            .get_json(&format!("{base}/entries?after={after}&limit={page}"))
            .await?;
        let entries = v["entries"].as_array().cloned().unwrap_or_default();
        left -= (entries.len() as u64).min(left);
        all.extend(entries);
        match v["next"].as_u64() {
            Some(n) => after = n,
            None => break,
        }
    }
    if a.server.json {
        print_json(&json!({ "entries": all }));
        return Ok(());
    }
    println!(
        "{:>8}  {:<25} {:>12}  {:<6}  METADATA",
        "SEQ", "CREATED_AT", "LOGICAL", "PINNED"
    );
    for e in &all {
        let pinned = if e["pinned"].as_bool() == Some(true) {
            "yes"
        } else {
            ""
        };
        println!(
            "{:>8}  {:<25} {:>12}  {:<6}  {}",
            u(&e["seq"]),
            e["created_at"].as_str().unwrap_or(""),
            human_bytes(u(&e["logical_bytes"])),
            pinned,
            e["metadata"]
        );
    }
    Ok(())
}

async fn show(a: ShowArgs) -> Result<()> {
    let c = client(&a.server)?;
    let base = cb_path(&a.codebook)?;
    let v = match a.seq {
        None => c.get_json(&base).await?,
        Some(seq) => {
            let mut v = c.get_json(&format!("{base}/entries/{seq}")).await?;
            if a.fingerprint {
                let fp = c
                    .get_json(&format!("{base}/entries/{seq}/fingerprint"))
                    .await?;
                v["fingerprint"] = fp["fingerprint"].clone();
            }
            v
        }
    };
    print_json(&v);
    Ok(())
}

async fn create(a: CreateArgs) -> Result<()> {
    let c = client(&a.server)?;
    let path = cb_path(&a.codebook)?;
    let mut config = match &a.config {
        Some(v) => json_arg("--config", v)?,
        None => json!({}),
    };
    let Some(obj) = config.as_object_mut() else {
        return Err(usage("--config must be a JSON object"));
    };
    if let Some(p) = &a.preset {
        obj.insert("preset".into(), json!(p));
    }
    if let Some(d) = a.fingerprint_dim {
        obj.insert("fingerprint_dim".into(), json!(d));
    }
    if let Some(d) = a.feature_dim {
        obj.insert("feature_dim".into(), json!(d));
    }
    let resp = c.send(c.request(Method::PUT, &path).json(&config)).await?;
    let created = resp.status() == reqwest::StatusCode::CREATED;
    let v = read_json(resp).await?;
    if a.server.json {
        print_json(&v);
    } else if created {
        println!("created codebook {}", a.codebook);
    } else {
        println!("codebook {} exists with this config", a.codebook);
    }
    Ok(())
}

async fn push(a: PushArgs) -> Result<()> {
    let c = client(&a.server)?;
    let base = cb_path(&a.codebook)?;
    if a.base {
        return push_base(&c, &a, &base).await;
    }
    let form = entry_form(&a).await?;
    let resp = c
        .send(
            c.request(Method::POST, &format!("{base}/entries"))
                .multipart(form),
        )
        .await?;
    let replay = resp.status() == reqwest::StatusCode::OK;
    let v = read_json(resp).await?;
    if a.server.json {
        print_json(&v);
    } else {
        report_pushed(&a.codebook, &v, replay);
    }
    Ok(())
}

/// `push --base`: the file is the codebook's base checkpoint, streamed as the raw body.
async fn push_base(c: &Client, a: &PushArgs, base: &str) -> Result<()> {
    let path = format!("{base}/base");
    let v = if tokio::fs::metadata(&a.file).await.is_ok_and(|m| m.is_dir()) {
        let form = dir::checkpoint_parts(Form::new(), &a.file).await?;
        c.json(c.request(Method::PUT, &path).multipart(form))
            .await?
    } else {
        let takes = "push takes a .safetensors file or a checkpoint directory";
        put_file(c, &path, &a.file, "application/octet-stream", takes).await?
    };
    if a.server.json {
        print_json(&v);
    } else {
        println!(
            "stored the base of {} ({})",
            a.codebook,
            human_bytes(u(&v["logical_bytes"]))
        );
    }
    Ok(())
}

/// The entry upload's multipart form. Everything small is read and checked before the
/// checkpoint starts streaming, so a bad flag fails before any byte is sent.
async fn entry_form(a: &PushArgs) -> Result<Form> {
    let mut form = Form::new();
    if let Some(fp) = &a.fingerprint {
        let z = vector_arg("--fingerprint", "fingerprint", fp)?;
        form = form.text("fingerprint", json!(z).to_string());
    }
    if let Some(f) = &a.features {
        let x = vector_arg("--features", "features", f)?;
        form = form.text("features", json!(x).to_string());
    }
    if let Some(m) = &a.metadata {
        let m = json_arg("--metadata", m)?;
        if !m.is_object() {
            return Err(usage("--metadata must be a JSON object"));
        }
        form = form.text("metadata", m.to_string());
    }
    if let Some(p) = &a.parent {
        if p != "base" && p.parse::<u64>().is_err() {
            return Err(usage(format!(
                "--parent must be a seq or `base`, got `{p}`"
            )));
        }
        form = form.text("parent", p.clone());
    }
    if let Some(k) = &a.key {
        form = form.text("key", k.clone());
    }
    dir::checkpoint_parts(form, &a.file).await
}

/// One line for a stored (or replayed) entry, and one for the entries its push evicted.
fn report_pushed(codebook: &str, v: &Value, replay: bool) {
    if replay {
        println!(
            "entry {} of {codebook} (already pushed with this key; nothing stored)",
            u(&v["seq"]),
        );
    } else {
        println!(
            "entry {} of {codebook}: {}, {} newly stored",
            u(&v["seq"]),
            human_bytes(u(&v["logical_bytes"])),
            human_bytes(u(&v["stored_bytes"]))
        );
    }
    let evicted: Vec<String> = v["evicted"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|s| s.to_string())
        .collect();
    if !evicted.is_empty() {
        println!("evicted entries {}", evicted.join(","));
    }
}

/// `pull`: one file, or (for a checkpoint stored as several files, or `-o DIR`) a directory
/// of its files as they were pushed.
async fn pull(a: PullArgs) -> Result<()> {
    let c = client(&a.server)?;
    let base = cb_path(&a.codebook)?;
    let (stored, default_name) = if a.what == "base" {
        (format!("{base}/base"), "base".to_string())
    } else {
        let seq: u64 = a
            .what
            .parse()
            .map_err(|_| usage(format!("expected an entry seq or `base`, got `{}`", a.what)))?;
        (format!("{base}/entries/{seq}"), format!("entry-{seq}"))
    };
    let to_dir = match &a.output {
        Some(out) => dir::is_dir_arg(out).await,
        None => dir::stored_files(&c, &stored).await?.len() > 1,
    };
    if to_dir {
        let out = a.output.unwrap_or_else(|| PathBuf::from(&default_name));
        let (files, n) = dir::pull_files(&c, &stored, &out, |_, _| true).await?;
        if a.server.json {
            print_json(&json!({"output": out, "files": files, "bytes": n}));
        } else {
            println!(
                "wrote {files} files into {} ({})",
                out.display(),
                human_bytes(n)
            );
        }
        return Ok(());
    }
    let path = if a.what == "base" {
        stored
    } else {
        format!("{stored}/checkpoint")
    };
    let out = a
        .output
        .unwrap_or_else(|| PathBuf::from(format!("{default_name}.safetensors")));
    let n = c.download(c.request(Method::GET, &path), &out).await?.bytes;
    report_written(a.server.json, &out, n);
    Ok(())
}

/// PUTs the file at `file` to `path` as a raw, streamed body (`takes` says what a path that is
/// not a regular file should have been); the server's JSON answer.
async fn put_file(
    c: &Client,
    path: &str,
    file: &Path,
    content_type: &str,
    takes: &str,
) -> Result<Value> {
    let (body, len) = file_body(file, takes).await?;
    let r = c
        .request(Method::PUT, path)
        .header(reqwest::header::CONTENT_LENGTH, len)
        .header(reqwest::header::CONTENT_TYPE, content_type)
        .body(body);
    c.json(r).await
}

/// What a download wrote, as text or (`--json`) JSON.
fn report_written(as_json: bool, out: &Path, n: u64) {
    if as_json {
        print_json(&json!({"output": out, "bytes": n}));
    } else {
        println!("wrote {} ({})", out.display(), human_bytes(n));
    }
}

async fn export(a: ExportArgs) -> Result<()> {
    let c = client(&a.server)?;
    let path = format!("{}/archive", cb_path(&a.codebook)?);
    let out = a
        .output
        .unwrap_or_else(|| PathBuf::from(format!("{}.tar", a.codebook)));
    let n = c.download(c.request(Method::GET, &path), &out).await?.bytes;
    report_written(a.server.json, &out, n);
    Ok(())
}

async fn import(a: ImportArgs) -> Result<()> {
    let c = client(&a.server)?;
    let name = match &a.name {
        Some(n) => n.clone(),
        None => archive_name(&a.file)?,
    };
    let path = format!("{}/archive", cb_path(&name)?);
    let takes = "import takes one archive file";
    let v = put_file(&c, &path, &a.file, "application/x-tar", takes).await?;
    if a.server.json {
        print_json(&v);
    } else {
        println!(
            "imported {name}: {} entries ({}, {} newly stored)",
            u(&v["entries"]),
            human_bytes(u(&v["logical_bytes"])),
            human_bytes(u(&v["stored_bytes"]))
        );
    }
    Ok(())
}

/// The codebook name an archive file gives when `--name` does not: its name without `.tar`.
fn archive_name(file: &Path) -> Result<String> {
    let stem = file.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let name = stem.strip_suffix(".tar").unwrap_or(stem);
    if name.is_empty() {
        return Err(usage(format!(
            "cannot tell a codebook name from {}; give one with --name",
            file.display()
        )));
    }
    Ok(name.to_string())
}

async fn merge(a: MergeArgs) -> Result<()> {
    let c = client(&a.server)?;
    let base = cb_path(&a.codebook)?;
    let mut req = Map::new();
    let mut put = |k: &str, v: Value| {
        if !v.is_null() {
            req.insert(k.to_string(), v);
        }
    };
    put("strategy", json!(a.strategy));
    put("k", json!(a.k));
    put("seed", json!(a.seed));
    put("seqs", json!(a.seqs));
    put(
        "weights",
        match a.weights.as_deref() {
            None => Value::Null,
            Some(w @ ("leverage" | "uniform")) => json!(w),
            Some(w) => json!(vector_arg("--weights", "weights", w)?),
        },
    );
    put("lambda", json!(a.lambda));
    put("normalization", json!(a.normalization));
    put("center", json!(a.center));
    put("method", json!(a.method));
    put("renormalize", json!(a.renormalize));
    put("normalize", json!(a.normalize));
    put("density", json!(a.density));
    put("rescale", json!(a.rescale));
    put("gamma", json!(a.gamma));
    put("epsilon", json!(a.epsilon));
    put("scale", json!(a.scale));
    put("tensors", json!(a.tensors));
    put("t", json!(a.t));
    put("use_base", json!(a.use_base));
    put("max_iter", json!(a.max_iter));
    put("tol", json!(a.tol));
    put("filter_wise", json!(a.filter_wise));
    put("nuslerp_flatten", json!(a.nuslerp_flatten));
    put("nuslerp_row_wise", json!(a.nuslerp_row_wise));
    put("select_topk", json!(a.select_topk));
    let merge = c
        .request(Method::POST, &format!("{base}/merge"))
        .json(&Value::Object(req));
    let got = if a.shard_size.is_some() || dir::is_dir_arg(&a.output).await {
        let max = dir::parse_size(a.shard_size.as_deref().unwrap_or(DEFAULT_SHARD_SIZE))?;
        merge_into_dir(&c, &base, merge, &a.output, max).await?
    } else {
        c.download(merge, &a.output).await?
    };
    let header = |h: &str| {
        got.headers
            .get(h)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    };
    let (selected, weights, method) = (
        header("x-codemerge-selected"),
        header("x-codemerge-weights"),
        header("x-codemerge-method"),
    );
    let n = got.bytes;
    if a.server.json {
        let list = |s: &str| -> Vec<Value> {
            s.split(',')
                .filter(|x| !x.is_empty())
                .filter_map(|x| serde_json::from_str(x).ok())
                .collect()
        };
        print_json(&json!({
            "output": a.output, "bytes": n, "method": method,
            "selected": list(&selected), "weights": list(&weights),
        }));
    } else {
        println!(
            "merged entries {selected} (weights {weights}) with {method} into {} ({})",
            a.output.display(),
            human_bytes(n)
        );
    }
    Ok(())
}

/// `merge -o DIR`'s shard size when `--shard-size` is not given: `save_pretrained`'s default.
const DEFAULT_SHARD_SIZE: &str = "5GB";

/// A merge written as a checkpoint directory: shards of at most `max` data bytes (an index
/// when several), and the first selected entry's side files, named `out` only once complete.
async fn merge_into_dir(
    c: &Client,
    base: &str,
    merge: reqwest::RequestBuilder,
    out: &Path,
    max: u64,
) -> Result<client::Downloaded> {
    let dest = dir::PartialDir::create(out).await?;
    let resp = c.send(merge).await?;
    let headers = resp.headers().clone();
    let mut bytes = dir::write_sharded(resp, dest.path(), max).await?;
    let selected = headers
        .get("x-codemerge-selected")
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse::<u64>().ok());
    if let Some(first) = selected {
        let side = |name: &str, kind: &str| kind == "file" && !name.ends_with(".index.json");
        let stored = format!("{base}/entries/{first}");
        bytes += dir::pull_files(c, &stored, dest.path(), side).await?.1;
    }
    dest.finish().await?;
    Ok(client::Downloaded { headers, bytes })
}

async fn pin(a: PinArgs, pinned: bool) -> Result<()> {
    let c = client(&a.server)?;
    let path = format!("{}/entries/{}", cb_path(&a.codebook)?, a.seq);
    let r = c
        .request(Method::PATCH, &path)
        .json(&json!({ "pinned": pinned }));
    let entry = c.json(r).await?;
    if a.server.json {
        print_json(&entry);
    } else {
        let state = if pinned { "pinned" } else { "unpinned" };
        println!("{state} entry {} of {}", a.seq, a.codebook);
    }
    Ok(())
}

async fn rm(a: RmArgs) -> Result<()> {
    let c = client(&a.server)?;
    let base = cb_path(&a.codebook)?;
    let (path, what) = match a.seq {
        Some(seq) => (
            format!("{base}/entries/{seq}"),
            format!("entry {seq} of {}", a.codebook),
        ),
        None if a.yes => (base, format!("codebook {}", a.codebook)),
        None => {
            return Err(usage(format!(
            "removing the whole codebook {} and its entries needs --yes (or give an entry's seq)",
            a.codebook
        )))
        }
    };
    c.send(c.request(Method::DELETE, &path)).await?;
    if a.server.json {
        print_json(&json!({ "removed": what }));
    } else {
        println!("removed {what}");
    }
    Ok(())
}

/// The value of an unlabelled series in Prometheus text.
fn metric(text: &str, name: &str) -> u64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse::<f64>().ok())
        .unwrap_or(0.0) as u64
}

async fn stats(a: StatsArgs) -> Result<()> {
    let c = client(&a.server)?;
    let codebooks: Vec<Value> = match &a.codebook {
        Some(name) => vec![c.get_json(&cb_path(name)?).await?],
        None => c.get_json("/v1/codebooks").await?["codebooks"]
            .as_array()
            .cloned()
            .unwrap_or_default(),
    };
    let resp = c.send(c.request(Method::GET, "/metrics")).await?;
    let text = resp.text().await.map_err(|e| c.transport(e))?;
    let counters = [
        "codemerge_uploaded_bytes_total",
        "codemerge_stored_bytes_total",
        "codemerge_dedup_saved_bytes_total",
        "codemerge_merged_bytes_total",
        "codemerge_merges_total",
    ];
    if a.server.json {
        let server: Map<String, Value> = counters
            .iter()
            .map(|n| (n.to_string(), json!(metric(&text, n))))
            .collect();
        let cbs: Vec<Value> = codebooks
            .iter()
            .map(|cb| json!({"name": cb["name"], "stats": cb["stats"]}))
            .collect();
        print_json(&json!({"codebooks": cbs, "server": server}));
        return Ok(());
    }
    println!(
        "{:<32} {:>8} {:>12} {:>12} {:>7}",
        "NAME", "ENTRIES", "LOGICAL", "STORED", "RATIO"
    );
    let (mut entries, mut logical, mut stored) = (0, 0, 0);
    for cb in &codebooks {
        let s = &cb["stats"];
        let (e, l, st) = (
            u(&s["entries"]),
            u(&s["logical_bytes"]),
            u(&s["stored_bytes"]),
        );
        (entries, logical, stored) = (entries + e, logical + l, stored + st);
        println!(
            "{:<32} {:>8} {:>12} {:>12} {:>7}",
            cb["name"].as_str().unwrap_or(""),
            e,
            human_bytes(l),
            human_bytes(st),
            ratio(l, st)
        );
    }
    if a.codebook.is_none() {
        println!(
            "{:<32} {:>8} {:>12} {:>12} {:>7}",
            "(all)",
            entries,
            human_bytes(logical),
            human_bytes(stored),
            ratio(logical, stored)
        );
    }
    println!("\nsince the server started:");
    let [up, st, saved, merged, merges] = counters.map(|n| metric(&text, n));
    println!(
        "  uploaded {}, newly stored {}, saved by deduplication {}",
        human_bytes(up),
        human_bytes(st),
        human_bytes(saved)
    );
    println!("  {merges} merges, {} sent", human_bytes(merged));
    Ok(())
}

/// Logical over stored: how many times deduplication stretches the disk.
fn ratio(logical: u64, stored: u64) -> String {
    if stored == 0 {
        "-".into()
    } else {
        format!("{:.2}x", logical as f64 / stored as f64)
    }
}
