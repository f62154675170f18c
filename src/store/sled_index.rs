//! [`Index`] on sled 0.34: one tree, atomic batches, `flush` (fsync) before a commit returns.
//!
//! Values are kept small (records, fingerprints, counters): sled keeps values over ~128 KiB in
//! files it never fsyncs, so blobs go to the chunk store instead.

use std::path::Path;

use super::{Index, Op, Pair, StoreError};

pub struct SledIndex {
    db: sled::Db,
}

fn sled_err(context: &str, err: sled::Error) -> StoreError {
    match err {
        sled::Error::Io(io) => StoreError::from_io(context, io),
        other => StoreError::Index(format!("{context}: {other}")),
    }
}

impl SledIndex {
    pub fn open(path: &Path) -> Result<SledIndex, StoreError> {
        let db = sled::Config::new()
            .path(path)
            // The OS page cache already caches the index; keep the server's own footprint small.
            .cache_capacity(64 * 1024 * 1024)
            .open()
            .map_err(|e| sled_err("opening the sled index", e))?;
        Ok(SledIndex { db })
    }
}

impl Index for SledIndex {
    fn get(&self, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError> {
        self.db
            .get(key)
            .map(|v| v.map(|v| v.to_vec()))
            .map_err(|e| sled_err("reading the index", e))
    }

    fn scan_prefix(&self, prefix: &[u8]) -> Result<Vec<Pair>, StoreError> {
        self.db
            .scan_prefix(prefix)
            .map(|kv| kv.map(|(k, v)| (k.to_vec(), v.to_vec())))
            .collect::<Result<_, _>>()
            .map_err(|e| sled_err("scanning the index", e))
    }

    fn commit(&self, ops: Vec<Op>) -> Result<(), StoreError> {
        let mut batch = sled::Batch::default();
        for op in ops {
            match op {
                Op::Put(k, v) => batch.insert(k, v),
                Op::Delete(k) => batch.remove(k),
            }
        }
        self.db
            .apply_batch(batch)
            .map_err(|e| sled_err("committing to the index", e))?;
        self.db
            .flush()
            .map_err(|e| sled_err("flushing the index", e))?;
        Ok(())
    }
}
