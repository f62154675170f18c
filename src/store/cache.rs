//! A bounded file cache of recent merge outputs (`cache/` in the data directory), least recently
//! used out first. Entries are written while an answer streams (a tee) and become visible only
//! when complete. The cache is emptied at open: it is an optimisation, never the truth.
//!
//! An output enters on its second request, not its first: the cache remembers the last
//! [`SEEN_KEYS`] keys asked for once, and only a key it remembers gets a writer. Most merges are
//! asked for once (an adaptation step's teacher merges the newest entries, which the next push
//! changes), and writing an output into fresh page-cache pages costs more than computing it on
//! this kind of machine (docs/PERFORMANCE.md, "The merge cache's admission"): a one-off merge no
//! longer pays for a copy nobody reads, and a repeated one is computed twice, then served.

use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use super::StoreError;

struct Entry {
    bytes: u64,
    used: u64,
}

/// Keys asked for once that the cache remembers (64-character hashes, each held twice: under
/// 1 MiB in all).
pub const SEEN_KEYS: usize = 4096;

#[derive(Default)]
struct Inner {
    entries: HashMap<String, Entry>,
    total_bytes: u64,
    clock: u64,
    /// Keys asked for once and not cached, oldest first (`seen_set` holds the same keys).
    seen: VecDeque<String>,
    seen_set: HashSet<String>,
}

impl Inner {
    /// Whether `key` was asked for before (and is forgotten now, since it gets its writer);
    /// otherwise it is remembered, the oldest remembered key forgotten past [`SEEN_KEYS`].
    fn second_request(&mut self, key: &str) -> bool {
        if self.seen_set.remove(key) {
            self.seen.retain(|k| k != key);
            return true;
        }
        if self.seen.len() == SEEN_KEYS {
            if let Some(oldest) = self.seen.pop_front() {
                self.seen_set.remove(&oldest);
            }
        }
        self.seen.push_back(key.to_string());
        self.seen_set.insert(key.to_string());
        false
    }
}

pub struct FileCache {
    dir: PathBuf,
    max_bytes: u64,
    inner: Mutex<Inner>,
    counter: AtomicU64,
    pub hits: AtomicU64,
    pub misses: AtomicU64,
}

impl FileCache {
    /// `max_bytes` 0 disables the cache.
    pub fn open(dir: &Path, max_bytes: u64) -> Result<FileCache, StoreError> {
        let io = |e| StoreError::from_io("preparing the merge cache", e);
        if dir.exists() {
            fs::remove_dir_all(dir).map_err(io)?;
        }
        fs::create_dir_all(dir.join("tmp")).map_err(io)?;
        Ok(FileCache {
            dir: dir.to_path_buf(),
            max_bytes,
            inner: Mutex::new(Inner::default()),
            counter: AtomicU64::new(0),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn path(&self, key: &str) -> PathBuf {
        self.dir.join(key)
    }

    /// The cached output for `key`, opened (an open file stays readable even if evicted).
    pub fn get(&self, key: &str) -> Option<File> {
        let mut inner = self.lock();
        inner.clock += 1;
        let clock = inner.clock;
        let found = match inner.entries.get_mut(key) {
            Some(e) => {
                e.used = clock;
                File::open(self.path(key)).ok()
            }
            None => None,
        };
        let counter = if found.is_some() {
            &self.hits
        } else {
            &self.misses
        };
        counter.fetch_add(1, Ordering::Relaxed);
        found
    }

    /// A writer for an output of `bytes` bytes, or None when it would not fit (a quarter of
    /// the cache at most, so one huge merge does not flush everything else) or when this is
    /// the first request for `key` (see the module's doc).
    pub fn writer(&self, key: &str, bytes: u64) -> Option<CacheWriter<'_>> {
        if self.max_bytes == 0 || bytes > self.max_bytes / 4 || !self.lock().second_request(key) {
            return None;
        }
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self.dir.join("tmp").join(format!("{key}.{n}"));
        let file = File::create(&tmp).ok()?;
        Some(CacheWriter {
            cache: self,
            key: key.to_string(),
            tmp,
            file: Some(file),
            written: 0,
            expected: bytes,
        })
    }

    fn insert(&self, key: &str, tmp: &Path, bytes: u64) {
        let mut inner = self.lock();
        if fs::rename(tmp, self.path(key)).is_err() {
            let _ = fs::remove_file(tmp);
            return;
        }
        inner.clock += 1;
        let used = inner.clock;
        if let Some(old) = inner.entries.insert(key.to_string(), Entry { bytes, used }) {
            inner.total_bytes -= old.bytes;
        }
        inner.total_bytes += bytes;
        while inner.total_bytes > self.max_bytes {
            let Some(oldest) = inner
                .entries
                .iter()
                .min_by_key(|(_, e)| e.used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some(e) = inner.entries.remove(&oldest) {
                inner.total_bytes -= e.bytes;
                let _ = fs::remove_file(self.path(&oldest));
            }
        }
    }
}

/// Receives an output as it streams; it enters the cache only if all of it arrived.
pub struct CacheWriter<'a> {
    cache: &'a FileCache,
    key: String,
    tmp: PathBuf,
    file: Option<File>,
    written: u64,
    expected: u64,
}

impl CacheWriter<'_> {
    pub fn write(&mut self, data: &[u8]) {
        if let Some(f) = &mut self.file {
            if f.write_all(data).is_err() {
                self.file = None;
            }
            self.written += data.len() as u64;
        }
    }

    pub fn finish(mut self) {
        if self.file.take().is_some() && self.written == self.expected {
            self.cache.insert(&self.key, &self.tmp, self.written);
        }
    }
}

impl Drop for CacheWriter<'_> {
    fn drop(&mut self) {
        // Not finished (or not inserted): the partial file goes.
        let _ = fs::remove_file(&self.tmp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The writer of `key`'s second request (the first gets none).
    fn admitted<'a>(cache: &'a FileCache, key: &str, bytes: u64) -> CacheWriter<'a> {
        assert!(
            cache.writer(key, bytes).is_none(),
            "{key}: admitted on its first request"
        );
        cache
            .writer(key, bytes)
            .expect("admitted on its second request")
    }

    #[test]
    fn complete_outputs_are_cached_and_the_least_recently_used_go_first() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FileCache::open(dir.path(), 400).unwrap();
        for key in ["a", "b", "c"] {
            let mut w = admitted(&cache, key, 100);
            w.write(&[key.as_bytes()[0]; 100]);
            w.finish();
        }
        assert!(cache.get("a").is_some());
        // d pushes the total over 400: b, the least recently used, goes.
        let mut w = admitted(&cache, "d", 100);
        w.write(&[b'd'; 100]);
        w.finish();
        let mut w = admitted(&cache, "e", 100);
        w.write(&[b'e'; 100]);
        w.finish();
        assert!(cache.get("b").is_none());
        assert!(cache.get("a").is_some());
        assert_eq!(
            std::fs::read(dir.path().join("e")).unwrap(),
            vec![b'e'; 100]
        );
        // A partial output never enters, and its key must be asked for twice again.
        let mut w = admitted(&cache, "f", 100);
        w.write(&[b'f'; 50]);
        w.finish();
        assert!(cache.get("f").is_none());
        assert!(cache.writer("f", 100).is_none());
        // Over a quarter of the cache: not cached at all, however often asked for.
        for _ in 0..3 {
            assert!(cache.writer("g", 101).is_none());
        }
        assert_eq!(cache.hits.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn a_key_asked_for_once_is_forgotten_after_seen_keys_others() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FileCache::open(dir.path(), 1 << 20).unwrap();
        assert!(cache.writer("once", 10).is_none());
        for i in 0..SEEN_KEYS - 1 {
            assert!(cache.writer(&format!("k{i}"), 10).is_none());
        }
        // Still remembered: SEEN_KEYS keys in all.
        let w = cache.writer("once", 10).expect("remembered");
        drop(w);
        // Forgotten once SEEN_KEYS other keys came after it.
        assert!(cache.writer("twice", 10).is_none());
        for i in 0..SEEN_KEYS {
            assert!(cache.writer(&format!("m{i}"), 10).is_none());
        }
        assert!(
            cache.writer("twice", 10).is_none(),
            "forgotten, so a first request again"
        );
        assert!(cache.writer("twice", 10).is_some());
        let inner = cache.lock();
        assert_eq!(inner.seen.len(), inner.seen_set.len());
        assert!(inner.seen.len() <= SEEN_KEYS);
    }
}
