//! Checkpoint directories on the client's side: what `save_pretrained` writes (one
//! `model.safetensors`, or shards and their `model.safetensors.index.json`, beside
//! `config.json` and the tokenizer's files) pushed as one entry, pulled back file for file,
//! and a merge written as such a directory.
//!
//! - **Push** sends every regular file at the top of the directory: `*.safetensors` files as
//!   `checkpoint` parts, shards first in name order, and every other file as a `file` part.
//!   Hidden files and subdirectories are left out (and named on stderr). A file that is not
//!   safetensors must be at most the server's side-file limit, checked before anything is sent.
//! - **Pull** lists the stored checkpoint's files and downloads each into the directory.
//! - **Merge** into a directory splits the streamed merged file into shards of at most
//!   `--shard-size` bytes of tensor data (a larger tensor gets a shard of its own), as
//!   `save_pretrained` does: `model-00001-of-0000N.safetensors` and an index, or one
//!   `model.safetensors` when everything fits; each shard keeps the merged file's
//!   `__metadata__`. The first selected entry's side files (not its index) are copied beside
//!   them, so that the directory loads as it is. All of it is written into `DIR.partial`
//!   ([`PartialDir`]), created before the request is sent and renamed to `DIR` once the last
//!   file is complete, so a merge cut off or refused at any point leaves no `DIR` that looks
//!   whole (and removes its `DIR.partial`; one a killed run left is cleared by the next). `DIR`
//!   may exist if it is empty; a non-empty one is a usage error before anything is sent,
//!   rather than a mix of an earlier merge's shards with this one's.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use reqwest::multipart::{Form, Part};
use reqwest::{Method, Response};
use serde_json::{json, Value};
use tokio::io::AsyncWriteExt;

use super::client::{file_body, partial_path, usage, CliError, Client, Result};
use crate::codebook::ingest::files::{INDEX_SUFFIX, MAX_SIDE_FILE_BYTES};
use crate::safetensors::{build_header, parse_header, Limits, TensorInfo};

/// Whether `path` names a directory (an existing one, or one spelled with a trailing `/`).
pub async fn is_dir_arg(path: &Path) -> bool {
    path.as_os_str().to_string_lossy().ends_with('/')
        || tokio::fs::metadata(path).await.is_ok_and(|m| m.is_dir())
}

/// The parts a checkpoint directory is pushed as: `(part, file name, path)`.
async fn dir_files(dir: &Path) -> Result<Vec<(&'static str, String, PathBuf)>> {
    let cannot = |e: std::io::Error| usage(format!("cannot read {}: {e}", dir.display()));
    let mut rd = tokio::fs::read_dir(dir).await.map_err(cannot)?;
    let (mut shards, mut side) = (Vec::new(), Vec::new());
    while let Some(e) = rd.next_entry().await.map_err(cannot)? {
        let name = e.file_name().to_string_lossy().into_owned();
        let meta = tokio::fs::metadata(e.path()).await.map_err(cannot)?;
        if name.starts_with('.') || !meta.is_file() {
            eprintln!(
                "leaving out {} (not a regular file at the top of the directory)",
                e.path().display()
            );
            continue;
        }
        if name.ends_with(".safetensors") {
            shards.push(("checkpoint", name, e.path()));
        } else if meta.len() > MAX_SIDE_FILE_BYTES {
            return Err(usage(format!(
                "{} is {} bytes; files beside the checkpoint may be at most {MAX_SIDE_FILE_BYTES} \
                 (only .safetensors files may be larger): move it out of the directory",
                e.path().display(),
                meta.len()
            )));
        } else {
            side.push(("file", name, e.path()));
        }
    }
    if shards.is_empty() {
        return Err(usage(format!(
            "{} holds no .safetensors file; push takes a checkpoint file or a directory with one",
            dir.display()
        )));
    }
    shards.sort();
    side.sort();
    shards.extend(side);
    Ok(shards)
}

/// `form` with the checkpoint at `path`: a file as one `checkpoint` part, a directory as its
/// files.
pub async fn checkpoint_parts(mut form: Form, path: &Path) -> Result<Form> {
    let takes = "push takes a .safetensors file or a checkpoint directory";
    let files = if tokio::fs::metadata(path).await.is_ok_and(|m| m.is_dir()) {
        dir_files(path).await?
    } else {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
        vec![("checkpoint", name.unwrap_or_default(), path.to_path_buf())]
    };
    for (part, name, file) in files {
        let (body, len) = file_body(&file, takes).await?;
        let p = Part::stream_with_length(body, len)
            .file_name(name)
            .mime_str("application/octet-stream")
            .map_err(|e| usage(e.to_string()))?;
        form = form.part(part, p);
    }
    Ok(form)
}

/// The file names of a stored checkpoint (`stored`: its path, `.../entries/{seq}` or
/// `.../base`), with their kinds.
pub async fn stored_files(c: &Client, stored: &str) -> Result<Vec<(String, String)>> {
    let v = c.get_json(&format!("{stored}/files")).await?;
    let files = v["files"].as_array().cloned().unwrap_or_default();
    let mut out = Vec::with_capacity(files.len());
    for f in files {
        let name = f["name"].as_str().unwrap_or("").to_string();
        // The server checks names at upload; a client writes none that could leave `out`.
        if name.is_empty() || name.contains('/') || name.starts_with('.') {
            return Err(CliError::Server(format!(
                "the server listed a file named `{name}`"
            )));
        }
        out.push((name, f["kind"].as_str().unwrap_or("").to_string()));
    }
    Ok(out)
}

/// Downloads the files of stored checkpoint `stored` into directory `out`, or only those
/// `keep` says; the files and bytes written.
pub async fn pull_files(
    c: &Client,
    stored: &str,
    out: &Path,
    keep: impl Fn(&str, &str) -> bool,
) -> Result<(usize, u64)> {
    let files = stored_files(c, stored).await?;
    tokio::fs::create_dir_all(out)
        .await
        .map_err(|e| usage(format!("cannot create {}: {e}", out.display())))?;
    let (mut n, mut bytes) = (0, 0);
    for (name, kind) in files.iter().filter(|(n, k)| keep(n, k)) {
        let _ = kind;
        let r = c.request(Method::GET, &format!("{stored}/files/{name}"));
        bytes += c.download(r, &out.join(name)).await?.bytes;
        n += 1;
    }
    Ok((n, bytes))
}

/// A directory written as a whole or not at all: its files go into `out.partial`, which
/// [`finish`](Self::finish) renames to `out`; dropped before that, it is removed.
pub struct PartialDir {
    partial: PathBuf,
    out: PathBuf,
    done: bool,
}

impl PartialDir {
    /// An empty `out.partial` (a left-over of an interrupted run is removed first); `out` must
    /// not exist, or be an empty directory.
    pub async fn create(out: &Path) -> Result<PartialDir> {
        if let Ok(m) = tokio::fs::metadata(out).await {
            let empty = m.is_dir() && is_empty_dir(out).await?;
            if !empty {
                let what = if m.is_dir() {
                    "a directory that is not empty"
                } else {
                    "a file"
                };
                return Err(usage(format!(
                    "{} is {what}; a merged directory is written only where nothing is: remove \
                     it or choose another -o",
                    out.display()
                )));
            }
        }
        let partial = partial_path(out);
        let cannot = |e: std::io::Error| usage(format!("cannot create {}: {e}", partial.display()));
        match tokio::fs::symlink_metadata(&partial).await {
            Ok(m) if m.is_dir() => tokio::fs::remove_dir_all(&partial).await.map_err(cannot)?,
            Ok(_) => tokio::fs::remove_file(&partial).await.map_err(cannot)?,
            Err(_) => {}
        }
        tokio::fs::create_dir_all(&partial).await.map_err(cannot)?;
        Ok(PartialDir {
            partial,
            out: out.to_path_buf(),
            done: false,
        })
    }

    /// Where the files go until [`finish`](Self::finish).
    pub fn path(&self) -> &Path {
        &self.partial
    }

    /// Every file is complete: the directory takes its name.
    pub async fn finish(mut self) -> Result<()> {
        let cannot = |e: std::io::Error| {
            usage(format!(
                "cannot move {} to {}: {e}",
                self.partial.display(),
                self.out.display()
            ))
        };
        if tokio::fs::metadata(&self.out).await.is_ok() {
            tokio::fs::remove_dir(&self.out).await.map_err(cannot)?;
        }
        tokio::fs::rename(&self.partial, &self.out)
            .await
            .map_err(cannot)?;
        self.done = true;
        Ok(())
    }
}

impl Drop for PartialDir {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.partial);
        }
    }
}

async fn is_empty_dir(dir: &Path) -> Result<bool> {
    let cannot = |e: std::io::Error| usage(format!("cannot read {}: {e}", dir.display()));
    let mut rd = tokio::fs::read_dir(dir).await.map_err(cannot)?;
    Ok(rd.next_entry().await.map_err(cannot)?.is_none())
}

/// Parses a size: bytes, or with a unit (`KB`, `MB`, `GB` are powers of 1000 and `KiB`,
/// `MiB`, `GiB` of 1024, as `save_pretrained`'s `max_shard_size`).
pub fn parse_size(s: &str) -> Result<u64> {
    let t = s.trim();
    let split = t
        .find(|c: char| !c.is_ascii_digit() && c != '.')
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let mult: u64 = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 1,
        "KB" => 1_000,
        "MB" => 1_000_000,
        "GB" => 1_000_000_000,
        "KIB" => 1 << 10,
        "MIB" => 1 << 20,
        "GIB" => 1 << 30,
        _ => 0,
    };
    match num.parse::<f64>() {
        Ok(x) if mult > 0 && x > 0.0 => Ok((x * mult as f64) as u64),
        _ => Err(usage(format!(
            "--shard-size must be a size such as 5GB, 500MB or 2GiB, got `{s}`"
        ))),
    }
}

/// The shards a merged file's tensors go to: runs of tensors in data order whose data stays
/// within `max` (a tensor over `max` alone).
fn shard_plan(tensors: &[TensorInfo], max: u64) -> Vec<Vec<TensorInfo>> {
    let mut shards: Vec<Vec<TensorInfo>> = Vec::new();
    let mut size = 0u64;
    for t in tensors {
        let fresh = shards
            .last()
            .is_none_or(|s| !s.is_empty() && size + t.nbytes() > max);
        if fresh {
            shards.push(Vec::new());
            size = 0;
        }
        size += t.nbytes();
        shards.last_mut().expect("pushed").push(t.clone());
    }
    shards
}

/// Shard `i` of `n`'s file name, as `save_pretrained` names them.
fn shard_name(i: usize, n: usize) -> String {
    if n == 1 {
        "model.safetensors".into()
    } else {
        format!("model-{:05}-of-{n:05}.safetensors", i + 1)
    }
}

/// Streams the merged file of `resp` into directory `out` as shards of at most `max` bytes of
/// data each, with an index when there are several; the bytes written.
pub async fn write_sharded(mut resp: Response, out: &Path, max: u64) -> Result<u64> {
    let cut = |e: reqwest::Error| CliError::Server(format!("the merged file was cut off: {e}"));
    let mut pending: Vec<u8> = Vec::new();
    // The 8-byte length and the header, then the data, in the order of the header's offsets.
    while pending.len() < 8 || pending.len() < 8 + header_len(&pending) {
        match resp.chunk().await.map_err(cut)? {
            Some(b) => pending.extend_from_slice(&b),
            None => {
                return Err(CliError::Server(
                    "the merged file ended in its header".into(),
                ))
            }
        }
    }
    let hl = header_len(&pending);
    let limits = Limits {
        max_header_bytes: hl as u64,
        max_tensors: usize::MAX,
    };
    let header = parse_header(&pending[8..8 + hl], &limits)
        .map_err(|e| CliError::Server(format!("the merged file's header does not parse: {e}")))?;
    let mut data = pending.split_off(8 + hl);
    let plan = shard_plan(&header.tensors, max);
    tokio::fs::create_dir_all(out)
        .await
        .map_err(|e| usage(format!("cannot create {}: {e}", out.display())))?;
    let mut written = 0u64;
    let mut weight_map = BTreeMap::new();
    for (i, tensors) in plan.iter().enumerate() {
        let name = shard_name(i, plan.len());
        let layout: Vec<_> = tensors.iter().map(|t| t.layout()).collect();
        let (prefix, _) = build_header(&layout, header.metadata.as_ref())
            .map_err(|e| CliError::Server(format!("cannot write shard headers: {e}")))?;
        let mut left: u64 = tensors.iter().map(|t| t.nbytes()).sum();
        let path = out.join(&name);
        let cannot = |e: std::io::Error| usage(format!("cannot write {}: {e}", path.display()));
        let mut f = tokio::fs::File::create(&path).await.map_err(cannot)?;
        f.write_all(&prefix).await.map_err(cannot)?;
        written += prefix.len() as u64 + left;
        while left > 0 {
            if data.is_empty() {
                match resp.chunk().await.map_err(cut)? {
                    Some(b) => data = b.to_vec(),
                    None => return Err(CliError::Server("the merged file was cut off".into())),
                }
            }
            let take = (left as usize).min(data.len());
            f.write_all(&data[..take]).await.map_err(cannot)?;
            data.drain(..take);
            left -= take as u64;
        }
        f.flush().await.map_err(cannot)?;
        for t in tensors {
            weight_map.insert(t.name.clone(), json!(name));
        }
    }
    if plan.len() > 1 {
        let index = json!({
            "metadata": {"total_size": header.data_bytes},
            "weight_map": Value::Object(weight_map.into_iter().collect()),
        });
        let path = out.join(format!("model{INDEX_SUFFIX}"));
        let text = serde_json::to_vec_pretty(&index).expect("JSON");
        tokio::fs::write(&path, &text)
            .await
            .map_err(|e| usage(format!("cannot write {}: {e}", path.display())))?;
        written += text.len() as u64;
    }
    Ok(written)
}

/// The header length a safetensors file's first 8 bytes give (0 before they are all in).
fn header_len(b: &[u8]) -> usize {
    match b.get(..8) {
        Some(n) => u64::from_le_bytes(n.try_into().expect("8 bytes")) as usize,
        None => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(name: &str, bytes: u64) -> TensorInfo {
        TensorInfo {
            name: name.into(),
            dtype: "U8".into(),
            shape: vec![bytes],
            begin: 0,
            end: bytes,
        }
    }

    #[test]
    fn shards_fill_up_to_the_size_and_a_large_tensor_stands_alone() {
        let ts = [t("a", 4), t("b", 5), t("c", 20), t("d", 1), t("e", 9)];
        let plan = shard_plan(&ts, 10);
        let names: Vec<Vec<&str>> = plan
            .iter()
            .map(|s| s.iter().map(|t| t.name.as_str()).collect())
            .collect();
        assert_eq!(names, vec![vec!["a", "b"], vec!["c"], vec!["d", "e"]]);
        assert_eq!(shard_name(1, 3), "model-00002-of-00003.safetensors");
        assert_eq!(shard_name(0, 1), "model.safetensors");
    }

    #[test]
    fn sizes_read_as_save_pretrained_reads_them() {
        assert_eq!(parse_size("5GB").unwrap(), 5_000_000_000);
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("1.5MB").unwrap(), 1_500_000);
        assert_eq!(parse_size("4096").unwrap(), 4096);
        assert!(parse_size("5 parsecs").is_err());
        assert!(parse_size("0").is_err());
    }
}
