//! A bounded file cache of recent merge outputs (`cache/` in the data directory), least recently
//! used out first. Entries are written while the first answer streams (a tee) and become visible
//! only when complete. The cache is emptied at open: it is an optimisation, never the truth.

use std::collections::HashMap;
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

#[derive(Default)]
struct Inner {
    entries: HashMap<String, Entry>,
    total_bytes: u64,
    clock: u64,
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
    /// the cache at most, so one huge merge does not flush everything else).
    pub fn writer(&self, key: &str, bytes: u64) -> Option<CacheWriter<'_>> {
        if self.max_bytes == 0 || bytes > self.max_bytes / 4 {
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

    #[test]
    fn complete_outputs_are_cached_and_the_least_recently_used_go_first() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FileCache::open(dir.path(), 400).unwrap();
        for key in ["a", "b", "c"] {
            let mut w = cache.writer(key, 100).unwrap();
            w.write(&[key.as_bytes()[0]; 100]);
            w.finish();
        }
        assert!(cache.get("a").is_some());
        // d pushes the total over 400: b, the least recently used, goes.
        let mut w = cache.writer("d", 100).unwrap();
        w.write(&[b'd'; 100]);
        w.finish();
        let mut w = cache.writer("e", 100).unwrap();
        w.write(&[b'e'; 100]);
        w.finish();
        assert!(cache.get("b").is_none());
        assert!(cache.get("a").is_some());
        assert_eq!(
            std::fs::read(dir.path().join("e")).unwrap(),
            vec![b'e'; 100]
        );
        // A partial output never enters.
        let mut w = cache.writer("f", 100).unwrap();
        w.write(&[b'f'; 50]);
        w.finish();
        assert!(cache.get("f").is_none());
        // Over a quarter of the cache: not cached at all.
        assert!(cache.writer("g", 101).is_none());
        assert_eq!(cache.hits.load(Ordering::Relaxed), 2);
    }
}
