//! A commit whose answer is lost (the metadata's database went away after it committed and
//! before it said so) is a 503 to the client, and the server's memory may then not know of a
//! commit that happened. The next writer of that codebook reads it again from the metadata, so
//! seqs go on after the committed entry, its chunks are counted, and nothing is committed
//! twice. Driven through the real app on metadata that loses one answer on purpose.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use codemerge::codebook::metadata::{Change, Committed, KeyUse, KvMetadata, Metadata};
use codemerge::codebook::records::{CodebookRecord, EntryRecord};
use codemerge::codebook::{Error, Result, Service};
use codemerge::store::{ChunkId, Storage};
use serde_json::{json, Value};

use crate::common::*;

/// The embedded metadata, except that the commit after `lose` is set commits and then
/// answers as if the database had gone.
struct LosesAnAnswer {
    inner: KvMetadata,
    lose: AtomicBool,
}

impl Metadata for LosesAnAnswer {
    fn codebooks(&self) -> Result<Vec<CodebookRecord>> {
        self.inner.codebooks()
    }
    fn codebook(&self, name: &str) -> Result<Option<CodebookRecord>> {
        self.inner.codebook(name)
    }
    fn entries(&self, name: &str) -> Result<Vec<EntryRecord>> {
        self.inner.entries(name)
    }
    fn fingerprints(&self, name: &str) -> Result<Vec<(u64, Vec<f32>)>> {
        self.inner.fingerprints(name)
    }
    fn key_use(&self, name: &str, key: &str) -> Result<Option<KeyUse>> {
        self.inner.key_use(name, key)
    }
    fn referenced(&self, id: &ChunkId) -> Result<bool> {
        self.inner.referenced(id)
    }
    fn referenced_chunks(&self) -> Result<Vec<ChunkId>> {
        self.inner.referenced_chunks()
    }
    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed> {
        let done = self.inner.commit(record, change)?;
        if self.lose.swap(false, Ordering::SeqCst) {
            return Err(Error::CommitUncertain("the answer was lost".into()));
        }
        Ok(done)
    }
    fn delete_codebook(&self, name: &str) -> Result<Committed> {
        self.inner.delete_codebook(name)
    }
}

#[tokio::test]
async fn a_commit_whose_answer_was_lost_is_read_back_before_the_next_change() {
    let dir = tempfile::tempdir().unwrap();
    let engines = codemerge::store::open(&Storage::embedded(dir.path()), 0).unwrap();
    let metadata = Arc::new(LosesAnAnswer {
        inner: KvMetadata::new(engines.index),
        lose: AtomicBool::new(false),
    });
    let limits = Default::default();
    let svc = Service::open_on(metadata.clone(), engines.chunks, engines.cache, limits).unwrap();
    let app = codemerge::app_on(svc, Default::default(), Default::default());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await });
    let c = client();
    let url = |p: &str| format!("{base}/v1/codebooks/car{p}");
    let r = c
        .put(url(""))
        .json(&json!({"fingerprint_dim": 3, "lambda": 0.5}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let post = |i: usize| {
        c.post(url("/entries"))
            .multipart(entry_form(&FP[i], example_checkpoint(i)))
            .send()
    };
    assert_eq!(post(0).await.unwrap().status(), 201);

    metadata.lose.store(true, Ordering::SeqCst);
    let r = post(1).await.unwrap();
    assert_eq!(
        r.status(),
        503,
        "the client hears that the outcome is unknown"
    );
    // The next upload finds entry 2 (it was committed) and takes seq 3.
    let r = post(2).await.unwrap();
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["seq"], json!(3), "{body}");
    let list: Value = c
        .get(url("/entries"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let seqs = seqs_of(&list["entries"]);
    assert_eq!(seqs, [1, 2, 3]);
    // Its checkpoint and its scores are there; deleting it releases what it holds.
    let got = c
        .get(url("/entries/2/checkpoint"))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert_eq!(got.to_vec(), example_checkpoint(1));
    let lev: Value = c
        .get(url("/leverage"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let fps: Vec<&[f32]> = FP[..3].iter().map(|f| &f[..]).collect();
    let want = crate::common::leverage::rows_leverage(&fps, 0.5);
    for (i, w) in want.iter().enumerate() {
        let got = lev["scores"][i]["score"].as_f64().unwrap();
        assert!(
            (got - w).abs() < 1e-6 * w.abs().max(1.0),
            "score {i}: {got} vs {w}"
        );
    }
    for seq in [1, 2, 3] {
        let r = c
            .delete(url(&format!("/entries/{seq}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 204);
    }
    let r = c.delete(url("")).send().await.unwrap();
    assert_eq!(r.status(), 204);
    let left = chunk_files(dir.path());
    assert!(
        left.is_empty(),
        "every chunk released, none twice: {left:?}"
    );
}
