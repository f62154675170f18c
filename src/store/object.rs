//! [`ChunkStore`] on an object store (S3 and S3-compatible servers through the `object_store`
//! crate): chunk `ab12…` is the object `PREFIX/chunks/ab12…`, with a bounded local cache
//! ([`ChunkCache`]) in front.
//!
//! - A write is a PUT that may only create (`If-None-Match: *`). "Already exists" (412) is
//!   `Staging::Found`: the decoded bytes of a name are always the same, but its stored form
//!   may be another writer's frame, so the writer reads that one's references (`deps`) and
//!   never caches its own bytes for it. Some servers (Garage) ignore the condition and replace
//!   the object: [`ChunkStore::keeps_first`] finds out once, with a probe object written twice
//!   under `PREFIX/probes/`, and such a store gets no frame that needs others (compression
//!   stores byte planes alone there). Whether a chunk is stored is the index's knowledge
//!   (reference counts), never the bucket's. A PUT is durable when it returns, so `publish`
//!   has nothing left to do; an object no commit came to reference is deleted when the
//!   upload's pins go, or swept at the next open, like a staged file.
//! - A chunk written or read goes into the cache too, so the next merge of the newest top-K
//!   reads local files. `prefetch` starts fetching into the cache in the background and a load
//!   of the same chunk meanwhile waits for that fetch instead of making its own.
//! - The trimming sample's ranges of an uncached chunk are one ranged GET.
//! - A server that cannot be reached, refuses or times out is [`StoreError::Unavailable`] (a
//!   503 for the client): each request is retried with backoff for a few seconds first, and
//!   the next request tries again, so service resumes by itself when the server is back.
//!
//! The domain code is synchronous; the object store's client is async. Requests run on a small
//! runtime of this store's own (`store::runtime`).

use std::collections::HashMap;
use std::future::Future;
use std::path::Path as LocalPath;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use bytes::Bytes;
use futures_util::future::{BoxFuture, FutureExt, Shared};
use futures_util::StreamExt;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};

use super::chunk_cache::ChunkCache;
use super::runtime::Runtime;
use super::{ChunkBytes, ChunkId, ChunkStore, Staged, Staging, StoreError};

/// Where chunks live in a bucket: `s3://BUCKET/PREFIX` (PREFIX may be empty).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Bucket {
    pub bucket: String,
    pub prefix: String,
}

impl Bucket {
    /// Parses `s3://BUCKET/PREFIX`.
    pub fn parse(url: &str) -> Result<Bucket, String> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| format!("{url:?}: a chunk store is `s3://BUCKET/PREFIX`"))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(format!("{url:?} names no bucket (`s3://BUCKET/PREFIX`)"));
        }
        let prefix = prefix.trim_matches('/').to_string();
        if Path::parse(&prefix).is_err() {
            return Err(format!(
                "{url:?}: the prefix {prefix:?} is not a valid object path"
            ));
        }
        Ok(Bucket {
            bucket: bucket.to_string(),
            prefix,
        })
    }

    pub fn url(&self) -> String {
        format!("s3://{}/{}", self.bucket, self.prefix)
    }
}

/// A fetch of one chunk, shared by whoever wants it while it runs.
type Fetch = Shared<BoxFuture<'static, Result<Bytes, FetchError>>>;

#[derive(Clone, Debug)]
enum FetchError {
    Missing,
    /// The bytes the server sent do not have the chunk's hash (they are never cached or
    /// handed out: a reader that checked the chunk recently would not hash them again).
    Corrupt,
    Unavailable(String),
}

pub struct ObjectChunkStore {
    remote: Arc<dyn ObjectStore>,
    /// `PREFIX/chunks`: the parent of every chunk's object.
    root: Path,
    url: String,
    cache: Arc<ChunkCache>,
    fetching: Arc<Mutex<HashMap<ChunkId, Fetch>>>,
    rt: Runtime,
    /// `PREFIX/probes`: where [`ChunkStore::keeps_first`] writes its probe.
    probes: Path,
    /// Whether the server honours `If-None-Match: *`, once a probe found out.
    creates_only: OnceLock<bool>,
}

/// Each request is retried with backoff for at most this long before the client hears 503.
const RETRY_FOR: Duration = Duration::from_secs(5);

impl ObjectChunkStore {
    /// Chunks in `bucket` on the S3 server that the standard AWS environment names
    /// (`AWS_ENDPOINT_URL` or `AWS_ENDPOINT`, `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
    /// `AWS_REGION`; `AWS_ALLOW_HTTP=true` for a plain-http endpoint), path-style, with the
    /// cache in `cache_dir`. `settings` override the environment, by the same names in lower
    /// case (`aws_endpoint_url`, ...): tests pass them.
    pub fn s3(
        bucket: &Bucket,
        settings: &[(&str, &str)],
        cache_dir: &LocalPath,
        cache_bytes: u64,
    ) -> Result<ObjectChunkStore, StoreError> {
        use object_store::aws::AmazonS3ConfigKey as Key;
        use object_store::ClientConfigKey as Client;
        let bad = |e: object_store::Error| StoreError::Io(format!("configuring S3: {e}"));
        let retry = object_store::RetryConfig {
            max_retries: 4,
            retry_timeout: RETRY_FOR,
            ..Default::default()
        };
        let mut s3 = object_store::aws::AmazonS3Builder::from_env()
            .with_bucket_name(&bucket.bucket)
            .with_retry(retry)
            .with_config(Key::Client(Client::ConnectTimeout), "2s")
            .with_config(Key::Client(Client::Timeout), "60s");
        for (k, v) in settings {
            s3 = s3.with_config(k.parse().map_err(bad)?, *v);
        }
        let s3 = s3.build().map_err(bad)?;
        ObjectChunkStore::new(Arc::new(s3), bucket, cache_dir, cache_bytes)
    }

    fn new(
        remote: Arc<dyn ObjectStore>,
        bucket: &Bucket,
        cache_dir: &LocalPath,
        cache_bytes: u64,
    ) -> Result<ObjectChunkStore, StoreError> {
        let rt = Runtime::new("object-store", 2)
            .map_err(|e| StoreError::from_io("starting the object store's runtime", e))?;
        let prefix = Path::parse(&bucket.prefix)
            .map_err(|e| StoreError::Io(format!("the chunk prefix: {e}")))?;
        Ok(ObjectChunkStore {
            remote,
            root: prefix.clone().join("chunks"),
            url: bucket.url(),
            cache: Arc::new(ChunkCache::open(cache_dir, cache_bytes)?),
            fetching: Default::default(),
            rt,
            probes: prefix.join("probes"),
            creates_only: OnceLock::new(),
        })
    }

    /// Whether a second create-only PUT of one object is refused: writes an object of its own
    /// name twice, then deletes it.
    fn probe_creates_only(&self) -> Result<bool, StoreError> {
        let name = format!("{:016x}", rand::random::<u64>());
        let (remote, path) = (self.remote.clone(), self.probes.clone().join(name));
        let probed = self.run(async move {
            let put = || {
                let create = PutOptions::from(PutMode::Create);
                remote.put_opts(&path, PutPayload::from_static(b"probe"), create)
            };
            let first = put().await;
            let second = match first {
                Ok(_) => put().await,
                Err(e) => Err(e),
            };
            let _ = remote.delete(&path).await;
            match second {
                Ok(_) | Err(object_store::Error::NotImplemented { .. }) => Ok(false),
                Err(object_store::Error::AlreadyExists { .. })
                | Err(object_store::Error::Precondition { .. }) => Ok(true),
                Err(e) => Err(e),
            }
        });
        probed.map_err(|e| self.unavailable("probing conditional writes", e))
    }

    fn object(&self, id: &ChunkId) -> Path {
        self.root.clone().join(id.to_hex())
    }

    /// Runs `fut` on the store's runtime and waits for it.
    fn run<T: Send + 'static>(&self, fut: impl Future<Output = T> + Send + 'static) -> T {
        self.rt.run(fut)
    }

    fn unavailable(&self, what: &str, e: impl std::fmt::Display) -> StoreError {
        StoreError::Unavailable(format!("{what} at {}: {e}", self.url))
    }

    fn error(&self, id: &ChunkId, what: &str, e: object_store::Error) -> StoreError {
        match e {
            object_store::Error::NotFound { .. } => StoreError::MissingChunk(*id),
            e => self.unavailable(what, e),
        }
    }

    /// The fetch of `id` into the cache: the one already running, or a new one.
    fn fetch(&self, id: &ChunkId) -> Fetch {
        let mut fetching = self.fetching.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(f) = fetching.get(id) {
            return f.clone();
        }
        let (remote, path, cache, map, id) = (
            self.remote.clone(),
            self.object(id),
            self.cache.clone(),
            self.fetching.clone(),
            *id,
        );
        let url = self.url.clone();
        let fetch = async move {
            let got = match remote.get(&path).await {
                Ok(r) => r.bytes().await,
                Err(e) => Err(e),
            };
            let got = match got {
                // A frame is checked once decoded (`Framed`), as its name is its decoded bytes'.
                Ok(b) if super::codec::is_frame(&b) || ChunkId::of(&b) == id => {
                    cache.insert(&id, &b);
                    Ok(b)
                }
                Ok(_) => Err(FetchError::Corrupt),
                Err(object_store::Error::NotFound { .. }) => Err(FetchError::Missing),
                Err(e) => Err(FetchError::Unavailable(format!(
                    "reading a chunk at {url}: {e}"
                ))),
            };
            map.lock().unwrap_or_else(|p| p.into_inner()).remove(&id);
            got
        }
        .boxed()
        .shared();
        fetching.insert(id, fetch.clone());
        // Runs whether or not anyone waits for it (a prefetch does not).
        self.rt.spawn(fetch.clone());
        fetch
    }
}

impl ChunkStore for ObjectChunkStore {
    /// The stored form found is cached only when it must be `data` itself: raw bytes of the
    /// same length (a frame is never as long as the bytes it decodes to: a delta or byte
    /// planes is kept only when smaller, a codec-0 wrapper is longer). Another form is read,
    /// and cached, from the bucket when it is used.
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        let (remote, path) = (self.remote.clone(), self.object(id));
        let payload = PutPayload::from(Bytes::copy_from_slice(data));
        let put = self.run(async move {
            if let Ok(meta) = remote.head(&path).await {
                return Ok(Some(meta.size));
            }
            let create = PutOptions::from(PutMode::Create);
            match remote.put_opts(&path, payload, create).await {
                Ok(_) => Ok(None),
                Err(object_store::Error::AlreadyExists { .. })
                | Err(object_store::Error::Precondition { .. }) => {
                    remote.head(&path).await.map(|m| Some(m.size))
                }
                Err(e) => Err(e),
            }
        });
        let found = put.map_err(|e| self.unavailable("writing a chunk", e))?;
        let raw = !super::codec::is_frame(data);
        if found.is_none_or(|n| raw && n == data.len() as u64) {
            self.cache.insert(id, data);
        }
        let how = match found {
            Some(_) => Staging::Found,
            None => Staging::New,
        };
        Ok(Staged {
            id: *id,
            tmp: None,
            how,
        })
    }

    fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        let (remote, path) = (self.remote.clone(), self.object(id));
        let payload = PutPayload::from(Bytes::copy_from_slice(data));
        let put = self.run(async move { remote.put(&path, payload).await });
        put.map_err(|e| self.unavailable("writing a chunk", e))?;
        self.cache.remove(id);
        self.cache.insert(id, data);
        Ok(Staged {
            id: *id,
            tmp: None,
            how: Staging::Over,
        })
    }

    /// The writes were made by `stage`, which found out there whether the chunk was stored.
    fn publish(&self, _staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError> {
        Ok(Vec::new())
    }

    fn keeps_first(&self) -> Result<bool, StoreError> {
        if let Some(known) = self.creates_only.get() {
            return Ok(*known);
        }
        let known = self.probe_creates_only()?;
        if !known {
            tracing::warn!(chunks = %self.url, "the S3 server replaces objects on a create-only PUT (If-None-Match: *): compressed chunks are stored without references to others");
        }
        Ok(*self.creates_only.get_or_init(|| known))
    }

    fn refresh(&self, id: &ChunkId) {
        self.cache.remove(id);
    }

    fn discard(&self, _staged: Vec<Staged>) {}

    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError> {
        let bytes = self.load(id)?.as_ref().as_ref().to_vec();
        if ChunkId::of(&bytes) != *id {
            return Err(StoreError::CorruptChunk(*id));
        }
        Ok(bytes)
    }

    fn load(&self, id: &ChunkId) -> Result<ChunkBytes, StoreError> {
        if let Some(b) = self.cache.load(id) {
            return Ok(b);
        }
        match self.run(self.fetch(id)) {
            Ok(b) => Ok(Box::new(b)),
            Err(FetchError::Missing) => Err(StoreError::MissingChunk(*id)),
            Err(FetchError::Corrupt) => Err(StoreError::CorruptChunk(*id)),
            Err(FetchError::Unavailable(e)) => Err(StoreError::Unavailable(e)),
        }
    }

    fn prefetch(&self, id: &ChunkId) {
        if self.cache.len(id).is_none() {
            drop(self.fetch(id));
        }
    }

    fn read_ranges(&self, id: &ChunkId, ranges: &[(u64, usize)]) -> Result<Vec<u8>, StoreError> {
        if let Some(r) = self.cache.read_ranges(id, ranges) {
            return r;
        }
        let len = self.len(id)?;
        let mut spans = Vec::with_capacity(ranges.len());
        for &(off, n) in ranges {
            let end = off.checked_add(n as u64).filter(|&e| e <= len);
            spans.push(off..end.ok_or(StoreError::CorruptChunk(*id))?);
        }
        let (remote, path) = (self.remote.clone(), self.object(id));
        let parts = self
            .run(async move { remote.get_ranges(&path, &spans).await })
            .map_err(|e| self.error(id, "reading chunk ranges", e))?;
        Ok(parts.concat())
    }

    fn len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        if let Some(n) = self.cache.len(id) {
            return Ok(n);
        }
        let (remote, path) = (self.remote.clone(), self.object(id));
        let meta = self.run(async move { remote.head(&path).await });
        Ok(meta
            .map_err(|e| self.error(id, "reading a chunk's length", e))?
            .size)
    }

    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError> {
        match self.len(id) {
            Ok(_) => Ok(true),
            Err(StoreError::MissingChunk(_)) => Ok(false),
            Err(e) => Err(e),
        }
    }

    fn remove(&self, id: &ChunkId) -> Result<(), StoreError> {
        self.cache.remove(id);
        let (remote, path) = (self.remote.clone(), self.object(id));
        match self.run(async move { remote.delete(&path).await }) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.unavailable("removing a chunk", e)),
        }
    }

    fn list(&self) -> Result<Vec<ChunkId>, StoreError> {
        let (remote, root) = (self.remote.clone(), self.root.clone());
        let listed = self.run(async move {
            let mut ids = Vec::new();
            let mut objects = remote.list(Some(&root));
            while let Some(meta) = objects.next().await {
                if let Some(id) = meta?.location.filename().and_then(ChunkId::from_hex) {
                    ids.push(id);
                }
            }
            Ok::<_, object_store::Error>(ids)
        });
        listed.map_err(|e| self.unavailable("listing chunks", e))
    }

    fn available_bytes(&self) -> Result<Option<u64>, StoreError> {
        Ok(None)
    }

    fn clean_temporaries(&self) -> Result<usize, StoreError> {
        Ok(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_urls_parse_or_say_what_is_wrong() {
        let b = Bucket::parse("s3://ckpts/fleet/a/").unwrap();
        assert_eq!((b.bucket.as_str(), b.prefix.as_str()), ("ckpts", "fleet/a"));
        assert_eq!(Bucket::parse("s3://ckpts").unwrap().prefix, "");
        for bad in ["ckpts/x", "s3:///x", "file:///tmp"] {
            assert!(Bucket::parse(bad).is_err(), "{bad}");
        }
    }
}
