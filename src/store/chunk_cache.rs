//! A bounded cache of chunks in local files, for a chunk store whose chunks live elsewhere (an
//! object store): what was read or written recently is read again at local-file speed (mapped,
//! as the file engine does), the least recently used goes first past `--chunk-cache-bytes`.
//!
//! It is only a cache. Its files are never fsynced, so the directory is emptied at open rather
//! than trusted after a crash. Its files are named by hash like the file engine's and checked
//! the same way on read (`ChunkReader`); a fetched chunk enters only when its hash matches.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use super::chunks::{map_whole, read_ranges_of};
use super::{ChunkBytes, ChunkId, StoreError};

pub(super) struct ChunkCache {
    dir: PathBuf,
    max_bytes: u64,
    lru: Mutex<Lru>,
    counter: AtomicU64,
}

/// The cached chunks by last use: `tick` counts uses, `by_use` orders them oldest first.
#[derive(Default)]
struct Lru {
    tick: u64,
    by_id: HashMap<ChunkId, (u64, u64)>,
    by_use: BTreeMap<u64, ChunkId>,
    bytes: u64,
}

impl Lru {
    fn touch(&mut self, id: &ChunkId) -> bool {
        let Some((used, _)) = self.by_id.get_mut(id) else {
            return false;
        };
        self.by_use.remove(used);
        self.tick += 1;
        *used = self.tick;
        self.by_use.insert(self.tick, *id);
        true
    }

    fn forget(&mut self, id: &ChunkId) -> bool {
        let Some((used, bytes)) = self.by_id.remove(id) else {
            return false;
        };
        self.by_use.remove(&used);
        self.bytes -= bytes;
        true
    }
}

impl ChunkCache {
    /// A cache in `dir` holding at most `max_bytes` (0: nothing is cached). Whatever `dir`
    /// held is removed.
    pub(super) fn open(dir: &Path, max_bytes: u64) -> Result<ChunkCache, StoreError> {
        let io = |e| StoreError::from_io("emptying the chunk cache", e);
        match fs::remove_dir_all(dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(e)),
            _ => {}
        }
        fs::create_dir_all(dir.join("tmp")).map_err(io)?;
        Ok(ChunkCache {
            dir: dir.to_path_buf(),
            max_bytes,
            lru: Mutex::new(Lru::default()),
            counter: AtomicU64::new(0),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Lru> {
        self.lru.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn path(&self, id: &ChunkId) -> PathBuf {
        self.dir.join(id.to_hex())
    }

    /// The cached file of `id`, opened, counting as a use; None when it is not cached.
    fn open_file(&self, id: &ChunkId) -> Option<File> {
        let mut lru = self.lock();
        if !lru.touch(id) {
            return None;
        }
        // Opened under the lock, so an eviction cannot remove it in between.
        File::open(self.path(id)).ok()
    }

    /// `id`'s bytes, mapped, when cached.
    pub(super) fn load(&self, id: &ChunkId) -> Option<ChunkBytes> {
        map_whole(&self.open_file(id)?).ok()
    }

    /// The bytes at `ranges` of `id` when cached (see `ChunkStore::read_ranges`).
    pub(super) fn read_ranges(
        &self,
        id: &ChunkId,
        ranges: &[(u64, usize)],
    ) -> Option<Result<Vec<u8>, StoreError>> {
        Some(read_ranges_of(&self.open_file(id)?, id, ranges))
    }

    /// `id`'s length when cached.
    pub(super) fn len(&self, id: &ChunkId) -> Option<u64> {
        self.lock().by_id.get(id).map(|&(_, bytes)| bytes)
    }

    /// Keeps `data` as chunk `id` (whose hash the caller checked), evicting the least recently
    /// used past the bound. Best effort: a cache that cannot write just caches less.
    pub(super) fn insert(&self, id: &ChunkId, data: &[u8]) {
        let bytes = data.len() as u64;
        if bytes > self.max_bytes || self.lock().touch(id) {
            return;
        }
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self.dir.join("tmp").join(format!("{}.{n}", id.to_hex()));
        if let Err(e) = File::create(&tmp).and_then(|mut f| f.write_all(data)) {
            tracing::debug!(error = %e, "could not write to the chunk cache");
            let _ = fs::remove_file(&tmp);
            return;
        }
        let mut lru = self.lock();
        if lru.by_id.contains_key(id) || fs::rename(&tmp, self.path(id)).is_err() {
            let _ = fs::remove_file(&tmp);
            return;
        }
        lru.tick += 1;
        let tick = lru.tick;
        lru.by_id.insert(*id, (tick, bytes));
        lru.by_use.insert(tick, *id);
        lru.bytes += bytes;
        while lru.bytes > self.max_bytes {
            let Some((_, oldest)) = lru.by_use.pop_first() else {
                break;
            };
            let (_, b) = lru.by_id.remove(&oldest).expect("the two maps agree");
            lru.bytes -= b;
            // A reader that mapped it keeps its mapping.
            let _ = fs::remove_file(self.path(&oldest));
        }
    }

    /// Drops `id` (its chunk was deleted from the store).
    pub(super) fn remove(&self, id: &ChunkId) {
        let mut lru = self.lock();
        if lru.forget(id) {
            let _ = fs::remove_file(self.path(id));
        }
    }

    /// Bytes cached now.
    #[cfg(test)]
    fn bytes(&self) -> u64 {
        self.lock().bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(i: u8, len: usize) -> (ChunkId, Vec<u8>) {
        let data: Vec<u8> = (0..len).map(|j| (j as u8).wrapping_mul(i)).collect();
        (ChunkId::of(&data), data)
    }

    fn files(dir: &Path) -> usize {
        fs::read_dir(dir)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_type().unwrap().is_file())
            .count()
    }

    /// Past its bound the least recently used chunk goes (a read counts as a use), files and
    /// count agree, and a chunk larger than the whole cache is not kept.
    #[test]
    fn evicts_the_least_recently_used_past_its_bound() {
        let dir = tempfile::tempdir().unwrap();
        let cache = ChunkCache::open(dir.path(), 3000).unwrap();
        let (a, b, c) = (chunk(1, 1000), chunk(2, 1000), chunk(3, 1000));
        for (id, data) in [&a, &b, &c] {
            cache.insert(id, data);
        }
        assert_eq!(cache.bytes(), 3000);
        assert_eq!(cache.load(&a.0).unwrap().as_ref().as_ref(), &a.1[..]);
        let d = chunk(4, 1000);
        cache.insert(&d.0, &d.1);
        assert!(cache.load(&b.0).is_none(), "b was the least recently used");
        for (id, data) in [&a, &c, &d] {
            assert_eq!(cache.load(id).unwrap().as_ref().as_ref(), &data[..]);
        }
        assert_eq!((cache.bytes(), files(dir.path())), (3000, 3));
        assert_eq!(
            cache
                .read_ranges(&c.0, &[(10, 5), (990, 10)])
                .unwrap()
                .unwrap(),
            [&c.1[10..15], &c.1[990..]].concat()
        );
        let big = chunk(5, 3001);
        cache.insert(&big.0, &big.1);
        assert!(cache.load(&big.0).is_none());
        cache.remove(&a.0);
        assert_eq!(
            (cache.bytes(), files(dir.path()), cache.len(&a.0)),
            (2000, 2, None)
        );
        assert_eq!(cache.len(&c.0), Some(1000));
    }

    /// A cache opened on a directory starts empty: its files were never synced.
    #[test]
    fn opens_empty() {
        let dir = tempfile::tempdir().unwrap();
        let (id, data) = chunk(7, 100);
        ChunkCache::open(dir.path(), 1 << 20)
            .unwrap()
            .insert(&id, &data);
        let again = ChunkCache::open(dir.path(), 1 << 20).unwrap();
        assert!(again.load(&id).is_none());
        assert_eq!(files(dir.path()), 0);
    }
}
