//! Faults: a full disk answers 507 and loses nothing; a corrupted chunk is caught
//! by its hash and never served; a client that hangs up mid-download or mid-merge stops the
//! server's work and leaves no pin behind.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::common::*;
use serde_json::json;

/// A small tmpfs mounted for one test, unmounted when dropped (also when the test fails).
pub(crate) struct Tmpfs {
    pub(crate) path: PathBuf,
}

impl Tmpfs {
    /// [`mount`](Self::mount), or None when it cannot and CODEMERGE_SKIP_TMPFS=1 says to skip
    /// the test (knowingly: it prints why); panics otherwise.
    pub(crate) fn mount_or_skip(parent: &Path, size: &str) -> Option<Tmpfs> {
        match Tmpfs::mount(parent, size) {
            Ok(fs) => Some(fs),
            Err(why) if std::env::var("CODEMERGE_SKIP_TMPFS").as_deref() == Ok("1") => {
                eprintln!("SKIPPED (CODEMERGE_SKIP_TMPFS=1): cannot mount a tmpfs: {why}");
                None
            }
            Err(why) => panic!(
                "this test needs to mount a small tmpfs (root, mount -t tmpfs) and could not: {why}. \
                 Run it as root, or set CODEMERGE_SKIP_TMPFS=1 to skip it knowingly"
            ),
        }
    }

    /// Mounts a tmpfs of `size` (e.g. "8m") on a fresh directory under `parent`; Err says why not.
    fn mount(parent: &Path, size: &str) -> Result<Tmpfs, String> {
        let path = parent.join("tmpfs");
        std::fs::create_dir_all(&path).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&path)
            .output()
            .map_err(|e| format!("running mount: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "mount -t tmpfs failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(Tmpfs { path })
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.path).status();
    }
}

fn unique_checkpoint(i: usize, floats: usize) -> Vec<u8> {
    let v: Vec<f32> = (0..floats).map(|j| (i * floats + j) as f32).collect();
    safetensors_file(&[f32_tensor("w", &v)])
}

#[tokio::test]
async fn a_full_disk_answers_507_loses_nothing_and_recovers_after_deletes() {
    let dir = tempfile::tempdir().unwrap();
    let Some(fs) = Tmpfs::mount_or_skip(dir.path(), "8m") else {
        return;
    };
    let data = fs.path.join("data");
    // The server is declared after the mount guard, so it is killed before the unmount.
    let s = Server::start_with(
        &data,
        &["--min-free-bytes", "1048576", "--compress", "none"],
    );
    let c = client();
    create(&c, &s, "full", json!({"fingerprint_dim": 3})).await;
    create(&c, &s, "small", json!({"fingerprint_dim": 3})).await;
    let floats = 64 * 1024; // 256 KiB per checkpoint, each one unique
    let mut stored: Vec<(&str, u64, Vec<u8>)> = Vec::new();
    let big = Filler {
        book: "full",
        first: 0,
        floats,
        fingerprint_tail: [1.0, 0.0],
    };
    let refused = fill_until_507(&c, &s, &big, 200, &mut stored).await;
    eprintln!("stored {} entries before 507", stored.len());
    let refused = refused.expect("the 8 MiB disk filled up and an upload answered 507");
    assert!(
        stored.len() >= 3,
        "several uploads fit before the disk filled"
    );
    // Then small ones, until the last bytes are gone too: here the index (sled) rather than
    // a chunk file may be the write that finds the disk full.
    let small = Filler {
        book: "small",
        first: 10_000,
        floats: 16,
        fingerprint_tail: [0.0, 1.0],
    };
    let small_refused = fill_until_507(&c, &s, &small, 5000, &mut stored)
        .await
        .is_some();
    eprintln!("stored {} entries before the second 507", stored.len());
    assert!(small_refused, "small uploads also fill the disk");
    let count =
        |book: &str, stored: &[(&str, u64, Vec<u8>)]| stored.iter().filter(|e| e.0 == book).count();
    for book in ["full", "small"] {
        let (_, cb) = get_json(&c, &s, &format!("/v1/codebooks/{book}")).await;
        assert_eq!(
            cb["stats"]["entries"],
            count(book, &stored),
            "the refused uploads ({refused} and the last small one) are absent"
        );
    }
    assert_eq!(
        staged_files(&data),
        0,
        "the refused upload left no staged chunk"
    );
    // Everything acknowledged before is intact, and the server still answers.
    check_intact(&c, &s, &stored, "on a full disk").await;
    for book in ["full", "small"] {
        let (st, lev) = get_json(&c, &s, &format!("/v1/codebooks/{book}/leverage")).await;
        assert_eq!(st, 200, "{lev}");
        assert_eq!(lev["n"], count(book, &stored));
    }
    // Deleting entries frees room, and uploads work again.
    for (book, seq, _) in stored.drain(..4) {
        let r = c
            .delete(s.url(&format!("/v1/codebooks/{book}/entries/{seq}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 204, "delete on a full disk");
    }
    let ck = unique_checkpoint(1000, floats);
    let (st, body) = upload(&c, &s, "full", entry_form(&[9.0, 1.0, 0.0], ck.clone())).await;
    assert_eq!(st, 201, "an upload after deletes: {body}");
    stored.push(("full", body["seq"].as_u64().unwrap(), ck));
    let ck = unique_checkpoint(99_999, 16);
    let (st, body) = upload(&c, &s, "small", entry_form(&[9.0, 0.0, 1.0], ck.clone())).await;
    assert_eq!(st, 201, "a small upload after deletes: {body}");
    stored.push(("small", body["seq"].as_u64().unwrap(), ck));
    // And all of it survives a restart.
    s.kill9();
    let s = Server::start_with(
        &data,
        &["--min-free-bytes", "1048576", "--compress", "none"],
    );
    for book in ["full", "small"] {
        let (_, cb) = get_json(&c, &s, &format!("/v1/codebooks/{book}")).await;
        assert_eq!(cb["stats"]["entries"], count(book, &stored));
    }
    check_intact(&c, &s, &stored, "after the restart").await;
}

/// Unique checkpoints for one codebook: upload `i` holds `floats` values made from `first + i`,
/// with the fingerprint `[i, fingerprint_tail]`.
struct Filler {
    book: &'static str,
    first: usize,
    floats: usize,
    fingerprint_tail: [f32; 2],
}

/// Uploads `f`'s checkpoints until one answers 507 `insufficient_storage` (at most `tries`),
/// keeping the acknowledged ones in `stored`; returns the refused upload's index.
async fn fill_until_507(
    c: &reqwest::Client,
    s: &Server,
    f: &Filler,
    tries: usize,
    stored: &mut Vec<(&'static str, u64, Vec<u8>)>,
) -> Option<usize> {
    for i in 0..tries {
        let ck = unique_checkpoint(f.first + i, f.floats);
        let [y, z] = f.fingerprint_tail;
        let (st, body) = upload(c, s, f.book, entry_form(&[i as f32, y, z], ck.clone())).await;
        match st {
            201 => stored.push((f.book, body["seq"].as_u64().unwrap(), ck)),
            507 => {
                assert_eq!(body["error"]["code"], "insufficient_storage", "{body}");
                return Some(i);
            }
            other => panic!(
                "{} upload {i} answered {other}: {body}; log: {:?}",
                f.book,
                s.log.lock().unwrap()
            ),
        }
    }
    None
}

/// Every stored checkpoint downloads byte for byte.
async fn check_intact(
    c: &reqwest::Client,
    s: &Server,
    stored: &[(&str, u64, Vec<u8>)],
    when: &str,
) {
    for (book, seq, ck) in stored {
        let got = c
            .get(s.url(&format!("/v1/codebooks/{book}/entries/{seq}/checkpoint")))
            .send()
            .await
            .unwrap();
        assert_eq!(got.status().as_u16(), 200, "entry {book}/{seq} {when}");
        assert!(
            got.bytes().await.unwrap() == ck[..],
            "entry {book}/{seq} changed {when}"
        );
    }
}

/// Fills `dir`'s file system with a ballast file, then frees `leave` bytes of it.
fn ballast(dir: &Path, leave: u64) -> PathBuf {
    use std::io::Write;
    let path = dir.join("ballast");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0xa5u8; 4096];
    let mut len = 0u64;
    while f.write_all(&block).is_ok() {
        len += 4096;
    }
    let _ = f.flush();
    f.set_len(len.saturating_sub(leave)).unwrap();
    path
}

#[tokio::test]
async fn a_disk_full_at_any_point_of_an_upload_answers_507_and_freeing_space_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let Some(fs) = Tmpfs::mount_or_skip(dir.path(), "16m") else {
        return;
    };
    let data = fs.path.join("data");
    const MIN_FREE: u64 = 512 * 1024;
    let s = Server::start_with(&data, &["--min-free-bytes", &MIN_FREE.to_string()]);
    let c = client();
    create(&c, &s, "b", json!({"fingerprint_dim": 3})).await;
    let mut stored: Vec<(u64, Vec<u8>)> = Vec::new();
    let mut i = 0usize;
    let mut next = || {
        i += 1;
        (i, unique_checkpoint(i, 1024))
    };
    let (n, ck) = next();
    let (st, body) = upload(&c, &s, "b", entry_form(&[n as f32, 1.0, 0.0], ck.clone())).await;
    assert_eq!(st, 201, "{body}");
    stored.push((body["seq"].as_u64().unwrap(), ck));
    // Leave less and less room, from above the headroom to nothing: the upload is refused at
    // a different write each time (a staged chunk, the commit), or fits.
    let mut refusals = 0;
    for leave_kib in (0..=MIN_FREE / 1024 + 96).rev().step_by(8) {
        let b = ballast(&fs.path, leave_kib * 1024);
        let (n, ck) = next();
        let (st, body) = upload(&c, &s, "b", entry_form(&[n as f32, 1.0, 0.0], ck.clone())).await;
        match st {
            201 => stored.push((body["seq"].as_u64().unwrap(), ck)),
            507 => {
                assert_eq!(body["error"]["code"], "insufficient_storage");
                refusals += 1;
            }
            other => panic!(
                "with {leave_kib} KiB free an upload answered {other}: {body}; log: {:?}",
                s.log.lock().unwrap()
            ),
        }
        std::fs::remove_file(&b).unwrap();
        // With room again, the server works again, without a restart.
        let (n, ck) = next();
        let (st, body) = upload(&c, &s, "b", entry_form(&[n as f32, 1.0, 0.0], ck.clone())).await;
        assert_eq!(
            st,
            201,
            "after a full disk at {leave_kib} KiB free and space freed again: {body}; log: {:?}",
            s.log.lock().unwrap()
        );
        stored.push((body["seq"].as_u64().unwrap(), ck));
        let (seq, _) = stored.remove(0);
        let r = c
            .delete(s.url(&format!("/v1/codebooks/b/entries/{seq}")))
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.status().as_u16(),
            204,
            "a delete after the disk was full at {leave_kib} KiB"
        );
    }
    assert!(refusals > 0, "the ballast filled the disk at least once");
    let (_, cb) = get_json(&c, &s, "/v1/codebooks/b").await;
    assert_eq!(cb["stats"]["entries"], stored.len());
    s.kill9();
    let s = Server::start(&data);
    for (seq, ck) in &stored {
        let got = c
            .get(s.url(&format!("/v1/codebooks/b/entries/{seq}/checkpoint")))
            .send()
            .await
            .unwrap();
        assert_eq!(got.status().as_u16(), 200, "entry {seq} after the restart");
        assert!(got.bytes().await.unwrap() == ck[..], "entry {seq} changed");
    }
}

/// A checkpoint of `tensors` tensors of a bit over 4 MiB each: two chunks per tensor.
fn big_checkpoint(x: f32, tensors: usize) -> Vec<u8> {
    let ts: Vec<T> = (0..tensors)
        .map(|i| {
            let v: Vec<f32> = (0..(4 << 20) / 4 + 1000)
                .map(|j| x + i as f32 + j as f32 * 1e-6)
                .collect();
            f32_tensor(&format!("t{i:02}"), &v)
        })
        .collect();
    safetensors_file(&ts)
}

#[tokio::test]
async fn a_corrupted_chunk_is_reported_never_served_and_named_in_the_log() {
    let dir = tempfile::tempdir().unwrap();
    // A chunk checked within the window is not hashed again, and uploads read their chunks
    // back (a check) right away: a 1 s window, and the reads below start after it has passed.
    // Stored raw, so that the byte flipped below is a byte of the tensor.
    let s = Server::start_with(
        dir.path(),
        &["--verify-window-seconds", "1", "--compress", "none"],
    );
    let c = client();
    create(&c, &s, "x", json!({"fingerprint_dim": 3})).await;
    let good: Vec<f32> = (0..16_384).map(|i| i as f32).collect();
    let bad: Vec<f32> = (0..16_384).map(|i| -(i as f32) - 1.0).collect();
    let ck1 = safetensors_file(&[f32_tensor("w", &good)]);
    let ck2 = safetensors_file(&[f32_tensor("w", &bad)]);
    assert_eq!(
        upload(&c, &s, "x", entry_form(&[1.0, 0.0, 0.0], ck1.clone()))
            .await
            .0,
        201
    );
    assert_eq!(
        upload(&c, &s, "x", entry_form(&[0.0, 1.0, 0.0], ck2.clone()))
            .await
            .0,
        201
    );
    let checks = || chunk_checks(&c, &s);
    // The read-backs check every chunk written, once, by the CRC each upload took of the
    // bytes it hashed: no BLAKE3.
    let written = std::fs::read_dir(dir.path().join("chunks"))
        .unwrap()
        .map(|d| std::fs::read_dir(d.unwrap().path()).unwrap().count())
        .sum::<usize>() as f64;
    assert!(
        eventually_async(Duration::from_secs(10), || async {
            checks().await == (0.0, written)
        })
        .await,
        "the read-backs' checks of {written} chunks: {:?}",
        checks().await
    );
    // Flip one byte of entry 2's tensor chunk on disk.
    let hex = flip_a_byte_of(dir.path(), &bad);
    tokio::time::sleep(Duration::from_millis(1100)).await;

    // The download: small enough to be checked before the answer starts, so a clean 500.
    // Past the window, its chunks by the CRC of the read-back: the tensor's differs, and
    // BLAKE3, for it alone, confirms.
    let r = c
        .get(s.url("/v1/codebooks/x/entries/2/checkpoint"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 500);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "data_corrupted");
    let (hashed, crc) = checks().await;
    assert!(hashed == 1.0 && crc >= written + 1.0, "{hashed} {crc}");
    // The intact entry still downloads whole, checked by CRCs alone.
    let r = c
        .get(s.url("/v1/codebooks/x/entries/1/checkpoint"))
        .send()
        .await
        .unwrap();
    assert!(r.bytes().await.unwrap() == ck1[..]);
    let (hashed_1, crc_1) = checks().await;
    assert!(
        hashed_1 == hashed && crc_1 > crc,
        "{hashed} {crc} -> {hashed_1} {crc_1}"
    );
    // A merge that reads it is cut off with an error (its answer has started: the merged
    // bytes are computed as they are sent), never completed; one that does not still works.
    for (seqs, must_fail) in [(vec![1, 2], true), (vec![1], false)] {
        let sent = client()
            .post(s.url("/v1/codebooks/x/merge"))
            .json(&json!({"strategy": "explicit", "seqs": seqs, "weights": "uniform"}))
            .send()
            .await;
        let (status, body) = match sent {
            Ok(r) => (
                r.status().as_u16(),
                r.bytes().await.map_err(|e| e.to_string()),
            ),
            // Cut before the response head was flushed.
            Err(e) => (0, Err(e.to_string())),
        };
        match (must_fail, status, body) {
            (false, 200, Ok(b)) => assert_eq!(read_f32(&b, "w"), good),
            (true, 0 | 200, Err(_)) => {}
            (true, 500, Ok(b)) => {
                let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
                assert_eq!(v["error"]["code"], "data_corrupted");
            }
            (f, st, b) => panic!(
                "merge of {seqs:?} (should fail: {f}) answered {st}: {:?}",
                b.map(|b| b.len())
            ),
        }
    }
    assert!(
        eventually(Duration::from_secs(10), || s
            .log
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(&hex) && l.contains("corrupted")))
        .await,
        "the log names the corrupted chunk {hex}: {:?}",
        s.log.lock().unwrap()
    );
}

/// Flips one byte of the stored chunk that holds exactly `values` (stored raw), and returns
/// its name. The file is replaced by a rename, not rewritten in place: the upload's read-back
/// may still have it mapped, and truncating a mapped file is a SIGBUS for the server, not the
/// bit flip these tests are about.
fn flip_a_byte_of(data_dir: &Path, values: &[f32]) -> String {
    let tensor_bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let hex = blake3::hash(&tensor_bytes).to_hex().to_string();
    let path = data_dir.join("chunks").join(&hex[..2]).join(&hex);
    let mut bytes = std::fs::read(&path).expect("the values are one chunk named by its hash");
    bytes[1000] ^= 0x40;
    let flipped = path.with_extension("flipped");
    std::fs::write(&flipped, &bytes).unwrap();
    std::fs::rename(&flipped, &path).unwrap();
    hex
}

/// A download reads its chunks on several threads, ahead of the one it sends: a chunk found
/// corrupted far into the stream (past the part checked before the answer starts, and read by
/// a thread other than the first) cuts the download short, never sends the bad bytes or a
/// complete-looking body, leaves no pin or thread behind, and other downloads go on.
#[tokio::test]
async fn a_chunk_corrupted_deep_in_a_download_cuts_it_short_and_the_rest_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(
        dir.path(),
        &["--verify-window-seconds", "1", "--compress", "none"],
    );
    let c = client();
    create(&c, &s, "x", json!({"fingerprint_dim": 3})).await;
    // 7 tensors of a bit over 4 MiB: 14 chunks, the 4 MiB ones at offsets 0, 4, 8, ... MiB.
    let tensors = 7;
    let cks = [big_checkpoint(1.0, tensors), big_checkpoint(50.0, tensors)];
    for (fp, ck) in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]].iter().zip(&cks) {
        let (st, body) = upload(&c, &s, "x", entry_form(fp, ck.clone())).await;
        assert_eq!(st, 201, "{body}");
    }
    // Entry 1's tensor t05 starts past 20 MiB into the file.
    let t05: Vec<f32> = (0..(4 << 20) / 4)
        .map(|j| 1.0 + 5.0 + j as f32 * 1e-6)
        .collect();
    let hex = flip_a_byte_of(dir.path(), &t05);
    tokio::time::sleep(Duration::from_millis(1100)).await;

    for _ in 0..2 {
        let got = tokio::time::timeout(Duration::from_secs(60), async {
            let r = c
                .get(s.url("/v1/codebooks/x/entries/1/checkpoint"))
                .send()
                .await;
            match r {
                Ok(r) => (
                    r.status().as_u16(),
                    r.bytes().await.map_err(|e| e.to_string()),
                ),
                Err(e) => (0, Err(e.to_string())),
            }
        })
        .await
        .expect("the download ends instead of hanging");
        match got {
            (0 | 200, Err(_)) => {}
            (500, Ok(b)) => {
                let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
                assert_eq!(v["error"]["code"], "data_corrupted");
            }
            (st, b) => panic!(
                "a download of a corrupted entry answered {st} with {:?} bytes (of {})",
                b.map(|b| b.len()),
                cks[0].len()
            ),
        }
    }
    // The intact entry downloads whole, as often as asked.
    for _ in 0..3 {
        let r = c
            .get(s.url("/v1/codebooks/x/entries/2/checkpoint"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        assert!(r.bytes().await.unwrap() == cks[1][..]);
    }
    // No pin is left behind: deleting the corrupted entry frees its chunks (those not shared).
    let before = chunk_files(dir.path()).len();
    let r = c
        .delete(s.url("/v1/codebooks/x/entries/1"))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    assert!(
        eventually(Duration::from_secs(10), || chunk_files(dir.path()).len()
            <= before - 2 * tensors)
        .await,
        "entry 1's chunks are freed: {} of {before} left",
        chunk_files(dir.path()).len()
    );
    assert!(
        eventually(Duration::from_secs(10), || s
            .log
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(&hex) && l.contains("corrupted")))
        .await,
        "the log names the corrupted chunk {hex}"
    );
}

/// merged bytes sent so far, from /metrics.
async fn merged_bytes(c: &reqwest::Client, s: &Server) -> u64 {
    metric(c, s, "codemerge_merged_bytes_total").await as u64
}

#[tokio::test]
async fn a_client_that_hangs_up_mid_download_or_mid_merge_leaves_no_pin_behind() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "d", json!({"fingerprint_dim": 3})).await;
    // 40 MiB each: more than the socket buffers hold, so the server is mid-stream at the hang-up.
    let tensors = 10;
    for (i, fp) in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]].iter().enumerate() {
        let (st, body) = upload(
            &c,
            &s,
            "d",
            entry_form(fp, big_checkpoint(100.0 * i as f32, tensors)),
        )
        .await;
        assert_eq!(st, 201, "{body}");
    }
    assert!(chunk_files(dir.path()).len() > 4 * tensors);

    // A download read for one piece, then dropped.
    let mut r = c
        .get(s.url("/v1/codebooks/d/entries/1/checkpoint"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(r.chunk().await.unwrap().is_some());
    drop(r);
    // A merge read for one piece, then dropped: the server stops producing it.
    let before = merged_bytes(&c, &s).await;
    let mut r = c
        .post(s.url("/v1/codebooks/d/merge"))
        .json(&json!({"strategy": "explicit", "seqs": [1, 2], "weights": "uniform"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let len: u64 = r.headers()["content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(r.chunk().await.unwrap().is_some());
    drop(r);
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let sent = loop {
        let sent = merged_bytes(&c, &s).await;
        if sent != before || std::time::Instant::now() > deadline {
            break sent;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let stopped = sent != before;
    assert!(stopped, "the merge job ended after the hang-up");
    assert!(
        sent - before < len,
        "the merge stopped early: {} of {len} bytes",
        sent - before
    );

    // Deleting everything now frees every chunk: nothing is pinned by the dead streams.
    let r = c.delete(s.url("/v1/codebooks/d")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert!(
        eventually(Duration::from_secs(30), || chunk_files(dir.path())
            .is_empty())
        .await,
        "chunks left pinned after the hang-ups: {}",
        chunk_files(dir.path()).len()
    );
}
