//! Two uploads that write the same new chunk at the same moment, each as a delta of a
//! different reference (the newest entry of its own codebook), on the file engine and on S3.
//! The chunk store is wrapped so that both have found the chunk absent before either writes
//! it: the race that concurrent uploads hit by chance, made certain. Then the codebook whose
//! reference the stored frame is a delta of is deleted, the server restarted (its sweep runs at
//! open), and the other codebook's entry must still download byte for byte.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use codemerge::codebook::{Limits, Service};
use codemerge::store::{
    cache::FileCache, migrate, open_index, Bucket, ChunkId, ChunkStore, Engines, Framed,
    FsChunkStore, ObjectChunkStore,
};
use rand::{Rng, SeedableRng};
use serde_json::json;

use crate::common::frame_hook::{FrameHook, Hooked};
use crate::common::s3::{S3Server, BUCKET};
use crate::common::*;

/// Holds the frame writes of one chunk until two have arrived, then lets them through one
/// after the other.
struct Gate {
    watch: Mutex<Option<ChunkId>>,
    /// (writes arrived, writes done)
    seen: Mutex<(usize, usize)>,
    moved: Condvar,
}

/// How long the first write waits for the second: a bound, so that a change that stops the
/// race from happening fails the test's `arrived` check instead of hanging it.
const WAIT: Duration = Duration::from_secs(30);

impl Gate {
    fn pass(&self, id: &ChunkId) {
        if *self.watch.lock().unwrap() != Some(*id) {
            return;
        }
        let mut seen = self.seen.lock().unwrap();
        seen.0 += 1;
        let me = seen.0;
        self.moved.notify_all();
        let ready = |s: &mut (usize, usize)| s.0 >= 2 && s.1 + 1 >= me;
        seen = self
            .moved
            .wait_timeout_while(seen, WAIT, |s| !ready(s))
            .unwrap()
            .0;
        drop(seen);
    }

    fn done(&self, id: &ChunkId) {
        if *self.watch.lock().unwrap() == Some(*id) {
            self.seen.lock().unwrap().1 += 1;
            self.moved.notify_all();
        }
    }
}

impl FrameHook for Gate {
    fn before(&self, id: &ChunkId) {
        self.pass(id);
    }
    fn after(&self, id: &ChunkId) {
        self.done(id);
    }
}

const N: usize = 1 << 18;

/// One F32 tensor of `N` values (1 MiB: one chunk).
fn file(w: &[f32]) -> Vec<u8> {
    let bytes: Vec<u8> = w.iter().flat_map(|x| x.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![N], &bytes);
    safetensors::tensor::serialize([("w", view.unwrap())], None).unwrap()
}

/// The new checkpoint, and two references each about 1e-5 of itself away from it.
fn checkpoints() -> (Vec<f32>, [Vec<f32>; 2]) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(14);
    let new: Vec<f32> = (0..N).map(|_| rng.gen_range(-0.05f32..0.05)).collect();
    let mut moved = || -> Vec<f32> {
        let m = new
            .iter()
            .map(|x| x * (1.0 + 1e-5 * rng.gen_range(-1.7f32..1.7)));
        m.collect()
    };
    let refs = [moved(), moved()];
    (new, refs)
}

fn chunk_of(w: &[f32]) -> ChunkId {
    ChunkId::of(&w.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
}

/// The service on `engine`'s chunks in `dir`, compressing, behind a [`Gate`].
fn open(engine: &Engine, dir: &std::path::Path) -> (Arc<Service>, Arc<Hooked<Gate>>) {
    let index = open_index(dir).unwrap();
    let (inner, location): (Arc<dyn ChunkStore>, String) = match engine {
        Engine::Files => (
            Arc::new(FsChunkStore::open(&dir.join("chunks")).unwrap()),
            "files".into(),
        ),
        Engine::S3(s3) | Engine::PgS3(_, s3) => {
            let bucket = Bucket::parse(&format!("s3://{BUCKET}/fleet")).unwrap();
            let settings = s3.settings();
            let settings: Vec<(&str, &str)> = settings
                .iter()
                .map(|(k, v)| (k.as_str(), v.as_str()))
                .collect();
            let cache = dir.join("chunk-cache");
            let store = ObjectChunkStore::s3(&bucket, &settings, &cache, 0).unwrap();
            (Arc::new(store), bucket.url())
        }
    };
    let framed: Arc<dyn ChunkStore> = Arc::new(Framed::new(inner));
    let empty = || Ok(framed.list()?.is_empty());
    migrate::check_chunk_location(index.as_ref(), &location, &empty).unwrap();
    let gate = Arc::new(Hooked {
        inner: framed,
        hook: Gate {
            watch: Mutex::default(),
            seen: Mutex::default(),
            moved: Condvar::new(),
        },
    });
    let engines = Engines {
        index,
        chunks: gate.clone(),
        cache: Arc::new(FileCache::open(&dir.join("cache"), 0).unwrap()),
    };
    let limits = Limits {
        compress: true,
        ..Default::default()
    };
    (Service::open(engines, limits).unwrap(), gate)
}

async fn upload_to(c: &reqwest::Client, base: &str, book: &str, w: &[f32]) {
    let r = c
        .post(format!("{base}/v1/codebooks/{book}/entries"))
        .multipart(entry_form(&[0.0, 1.0], file(w)))
        .send()
        .await
        .unwrap();
    let status = r.status();
    assert_eq!(status, 201, "{}", r.text().await.unwrap());
}

async fn same_chunk_as_deltas_of_two_references(engine: Engine) {
    let dir = tempfile::tempdir().unwrap();
    let (new, refs) = checkpoints();
    let (svc, gate) = open(&engine, dir.path());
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
    for (book, r) in ["a", "b"].iter().zip(&refs) {
        let r2 = c.put(format!("{base}/v1/codebooks/{book}"));
        let r2 = r2
            .json(&json!({"fingerprint_dim": 2}))
            .send()
            .await
            .unwrap();
        assert_eq!(r2.status(), 201);
        upload_to(&c, &base, book, r).await;
    }

    // The new checkpoint into both at once: each a delta of its codebook's newest entry.
    let x = chunk_of(&new);
    *gate.watch.lock().unwrap() = Some(x);
    tokio::join!(
        upload_to(&c, &base, "a", &new),
        upload_to(&c, &base, "b", &new)
    );
    assert_eq!(
        *gate.seen.lock().unwrap(),
        (2, 2),
        "both uploads wrote the chunk as a frame"
    );
    let stored = svc.chunks().deps(&x).unwrap();
    let (ra, rb) = (chunk_of(&refs[0]), chunk_of(&refs[1]));
    assert!(
        stored.first() == Some(&ra) || stored.first() == Some(&rb),
        "the stored frame is a delta of one of the references: {stored:?}"
    );
    // The codebook whose reference the stored frame needs goes; the other stays.
    let (gone, kept) = match stored.first() == Some(&ra) {
        true => ("a", "b"),
        false => ("b", "a"),
    };
    let r = c.delete(format!("{base}/v1/codebooks/{gone}")).send().await;
    assert_eq!(r.unwrap().status(), 204);
    drop(c);
    stop.send(()).unwrap();
    serving.await.unwrap().unwrap();
    let weak = Arc::downgrade(&svc);
    drop((svc, gate));
    // Requests' threads may still hold the service for a moment after their answers.
    while weak.strong_count() > 0 {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    // Started again (the sweep at open deletes what nothing references), then read back.
    let s = engine.start_with(dir.path(), &["--compress", "zstd"]);
    let c = client();
    let path = format!("/v1/codebooks/{kept}/entries/2/checkpoint");
    assert!(
        get_bytes(&c, &s, &path).await == file(&new),
        "entry 2 of `{kept}` reads back as pushed"
    );
    assert!(
        get_bytes(
            &c,
            &s,
            &format!("/v1/codebooks/{kept}/entries/1/checkpoint")
        )
        .await
            == file(&refs[usize::from(kept == "b")])
    );
    // And nothing is left once the survivor goes too.
    assert_eq!(delete(&c, &s, &format!("/v1/codebooks/{kept}")).await, 204);
    assert_eq!(
        engine.chunk_files(dir.path()),
        Vec::<std::path::PathBuf>::new()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_chunk_written_at_once_as_deltas_of_two_references_survives_the_other_going_on_files() {
    same_chunk_as_deltas_of_two_references(Engine::Files).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_chunk_written_at_once_as_deltas_of_two_references_survives_the_other_going_on_s3() {
    same_chunk_as_deltas_of_two_references(Engine::S3(S3Server::start())).await
}
