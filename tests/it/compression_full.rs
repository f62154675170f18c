//! A full disk in the middle of a compressed upload (issue 14). The chunks live on a small
//! tmpfs; the store is wrapped so that right before the n-th frame of an upload is written the
//! disk is filled (another writer took the room after the upload's free-space check let it
//! in), and the write meets a real ENOSPC. The upload must answer 507 and store nothing, every
//! entry stored before must download byte for byte, and once the room is back the same upload
//! must go through, compressed.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use codemerge::codebook::{Limits, Service};
use codemerge::store::{
    cache::FileCache, migrate, open_index, ChunkId, ChunkStore, Engines, Framed, FsChunkStore,
};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::common::frame_hook::{FrameHook, Hooked};
use crate::common::*;
use crate::faults::Tmpfs;

/// Fills the chunks' disk up right before the n-th frame written after [`arm`].
///
/// [`arm`]: FillsUp::arm
struct FillsUp {
    disk: PathBuf,
    /// Frames still to be written before the disk fills, when armed.
    left: Mutex<Option<usize>>,
    ballast: Mutex<Option<PathBuf>>,
}

impl FillsUp {
    fn arm(&self, nth: usize) {
        *self.left.lock().unwrap() = Some(nth);
    }

    /// Fills the disk with a file of its own, to the last page.
    fn fill(&self) {
        let path = self.disk.join("ballast");
        let mut f = std::fs::File::create(&path).unwrap();
        for block in [64 << 10, 4096, 1] {
            let bytes = vec![0x5au8; block];
            while f.write_all(&bytes).is_ok() {}
        }
        *self.ballast.lock().unwrap() = Some(path);
    }

    /// Frees the room again; false if the disk was never filled.
    fn free(&self) -> bool {
        let Some(path) = self.ballast.lock().unwrap().take() else {
            return false;
        };
        std::fs::remove_file(path).unwrap();
        true
    }
}

impl FrameHook for FillsUp {
    fn before(&self, _id: &ChunkId) {
        let fill = {
            let mut left = self.left.lock().unwrap();
            match left.as_mut() {
                Some(n) if *n <= 1 => {
                    *left = None;
                    true
                }
                Some(n) => {
                    *n -= 1;
                    false
                }
                None => false,
            }
        };
        if fill {
            self.fill();
        }
    }
}

/// Values per tensor: 1 MiB of F32, one chunk.
const N: usize = 1 << 18;

/// A step of a trajectory: three F32 tensors (three frames per upload).
fn step_file(w: &[Vec<f32>]) -> Vec<u8> {
    let bytes: Vec<Vec<u8>> = w
        .iter()
        .map(|t| t.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![N], b);
            (format!("t{i}"), v.unwrap())
        })
        .collect();
    safetensors::tensor::serialize(views, None).unwrap()
}

/// The base and `steps` checkpoints, each weight moved by about 1e-5 of itself per step.
fn trajectory(steps: usize) -> (Vec<u8>, Vec<Vec<u8>>) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    let mut w: Vec<Vec<f32>> = (0..3)
        .map(|_| (0..N).map(|_| rng.gen_range(-0.05f32..0.05)).collect())
        .collect();
    let base = step_file(&w);
    let mut out = Vec::new();
    for _ in 0..steps {
        for x in w.iter_mut().flatten() {
            *x *= 1.0 + 1e-5 * rng.gen_range(-1.7f32..1.7);
        }
        out.push(step_file(&w));
    }
    (base, out)
}

/// The service with its index and merge cache in `dir` and its chunks on `disk`, compressing,
/// behind a [`FillsUp`].
fn open(dir: &Path, disk: &Path) -> (Arc<Service>, Arc<Hooked<FillsUp>>) {
    let index = open_index(dir).unwrap();
    let fs = FsChunkStore::open(&disk.join("chunks")).unwrap();
    let framed: Arc<dyn ChunkStore> = Arc::new(Framed::new(Arc::new(fs)));
    let empty = || Ok(framed.list()?.is_empty());
    migrate::check_chunk_location(index.as_ref(), "files", &empty).unwrap();
    let store = Arc::new(Hooked {
        inner: framed,
        hook: FillsUp {
            disk: disk.to_path_buf(),
            left: Mutex::default(),
            ballast: Mutex::default(),
        },
    });
    let engines = Engines {
        index,
        chunks: store.clone(),
        cache: Arc::new(FileCache::open(&dir.join("cache"), 0).unwrap()),
    };
    let limits = Limits {
        compress: true,
        min_free_bytes: 64 << 10,
        ..Default::default()
    };
    (Service::open(engines, limits).unwrap(), store)
}

async fn upload_to(c: &reqwest::Client, base: &str, i: usize, file: &[u8]) -> (u16, Value) {
    let r = c
        .post(format!("{base}/v1/codebooks/t/entries"))
        .multipart(entry_form(&[i as f32, 1.0], file.to_vec()))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

async fn get(c: &reqwest::Client, base: &str, path: &str) -> (u16, Vec<u8>) {
    let r = c.get(format!("{base}{path}")).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.bytes().await.unwrap().to_vec())
}

/// The base and every entry in `stored` download as pushed.
async fn check_intact(
    c: &reqwest::Client,
    base: &str,
    file: &[u8],
    stored: &[(u64, Vec<u8>)],
    when: &str,
) {
    assert!(
        get(c, base, "/v1/codebooks/t/base").await == (200, file.to_vec()),
        "the base {when}"
    );
    for (seq, want) in stored {
        let path = format!("/v1/codebooks/t/entries/{seq}/checkpoint");
        let (st, got) = get(c, base, &path).await;
        assert_eq!(st, 200, "entry {seq} {when}");
        assert!(got == *want, "entry {seq} changed {when}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_disk_full_mid_encode_answers_507_stores_nothing_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let Some(disk) = Tmpfs::mount_or_skip(dir.path(), "24m") else {
        return;
    };
    let (base_file, steps) = trajectory(6);
    let (svc, store) = open(&dir.path().join("data"), &disk.path);
    let app = codemerge::app_on(svc.clone(), Default::default(), Default::default());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let serving = tokio::spawn(async move {
        let graceful = async {
            let _ = stopped.await;
        };
        axum::serve(listener, app)
            .with_graceful_shutdown(graceful)
            .await
    });
    let c = client();
    let r = c.put(format!("{base}/v1/codebooks/t"));
    let r = r.json(&json!({"fingerprint_dim": 2})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let r = c.put(format!("{base}/v1/codebooks/t/base"));
    let r = r.body(base_file.clone()).send().await.unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    let mut stored: Vec<(u64, Vec<u8>)> = Vec::new();
    for (i, f) in steps[..3].iter().enumerate() {
        let (st, body) = upload_to(&c, &base, i, f).await;
        assert_eq!(st, 201, "{body}");
        stored.push((body["seq"].as_u64().unwrap(), f.clone()));
    }

    // The disk fills before the first, the second and the third frame of an upload.
    for (nth, f) in (1..=3).zip(&steps[3..]) {
        let files = chunk_files(&disk.path);
        store.arm(nth);
        let (st, body) = upload_to(&c, &base, 10 + nth, f).await;
        assert_eq!(st, 507, "disk full before frame {nth}: {body}");
        assert_eq!(body["error"]["code"], "insufficient_storage", "{body}");
        let filled = store.ballast.lock().unwrap().is_some();
        assert!(filled, "the disk was filled before frame {nth}");
        assert_eq!(staged_files(&disk.path), 0, "nothing staged is left");
        assert_eq!(chunk_files(&disk.path), files, "no chunk of it is stored");
        let (_, list) = get(&c, &base, "/v1/codebooks/t/entries").await;
        let list: Value = serde_json::from_slice(&list).unwrap();
        assert_eq!(seqs_of(&list["entries"]).len(), stored.len(), "{list}");
        check_intact(&c, &base, &base_file, &stored, "on the full disk").await;

        // Room again: the same upload goes through, compressed.
        assert!(store.free());
        let (st, body) = upload_to(&c, &base, 10 + nth, f).await;
        assert_eq!(st, 201, "after the room came back: {body}");
        stored.push((body["seq"].as_u64().unwrap(), f.clone()));
    }
    check_intact(&c, &base, &base_file, &stored, "after the room came back").await;
    let (_, cb) = get(&c, &base, "/v1/codebooks/t").await;
    let cb: Value = serde_json::from_slice(&cb).unwrap();
    let ratio = cb["stats"]["stored_bytes"].as_f64().unwrap()
        / cb["stats"]["logical_bytes"].as_f64().unwrap();
    assert!(ratio < 0.6, "still stored compressed: {}", cb["stats"]);

    drop(c);
    stop.send(()).unwrap();
    serving.await.unwrap().unwrap();
    let weak = Arc::downgrade(&svc);
    drop((svc, store));
    while weak.strong_count() > 0 {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
