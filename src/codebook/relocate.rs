//! `codemerge move`: an embedded data directory's chunks into an S3 bucket, for a user who
//! outgrows one disk and keeps everything. Run with the server stopped (the index is opened
//! exclusively, so a running server makes it fail at once).
//!
//! Every chunk the index references is read from its file (hash-checked), written to the
//! bucket, read back from the bucket and compared byte for byte; only when all of them are
//! there does the index's record of where its chunks are (`meta/chunks`) change, in one
//! commit. An interrupted move changes nothing a server would read: run it again (chunks
//! already in the bucket are not written twice). The chunk files stay where they were, unread
//! from then on, for the operator to remove once satisfied.
//!
//! The prefix must be empty, unless it is where an interrupted move of this index was going:
//! two indexes over one prefix would delete each other's chunks.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::metadata::{KvMetadata, Metadata};
use super::{Error, Result};
use crate::store::{
    self, Bucket, ChunkId, ChunkStore, Framed, FsChunkStore, Index, ObjectChunkStore, StoreError,
};

/// What a move did.
pub struct Moved {
    pub chunks: usize,
    pub bytes: u64,
}

/// Chunks copied at once: each copy waits on the network twice (write, read back).
const THREADS: usize = 8;

/// Moves the chunks of the data directory `data_dir`, whose index (opened with
/// `store::open_index`) is `index`, into `bucket`.
pub fn move_chunks(index: &Arc<dyn Index>, data_dir: &Path, bucket: &Bucket) -> Result<Moved> {
    // An index with data and no record has its chunks in files; a new one has none to move.
    store::migrate::check_chunk_location(index.as_ref(), "files", &|| Ok(true))?;
    let files: Arc<dyn ChunkStore> = Arc::new(FsChunkStore::open(&data_dir.join("chunks"))?);
    let checked = Framed::new(files.clone());
    let remote = ObjectChunkStore::s3(bucket, &[], &data_dir.join("chunk-cache"), 0)?;
    let metadata = KvMetadata::new(index.clone());
    let mut ids = metadata.referenced_chunks()?;
    ids.sort();
    let url = bucket.url();
    let index = index.as_ref();
    let resumed = store::migrate::moving_to(index)?.is_some_and(|to| to == url);
    let present = remote.list()?.len();
    if present > 0 && !resumed {
        return Err(Error::InvalidConfig(format!(
            "{url} already holds {present} chunks; move into an empty prefix"
        )));
    }
    store::migrate::begin_move(index, &url)?;
    let bytes = AtomicU64::new(0);
    let per = ids.len().div_ceil(THREADS).max(1);
    std::thread::scope(|scope| {
        let copies: Vec<_> = ids
            .chunks(per)
            .map(|part| {
                let (from, to, bytes) = (files.as_ref(), &remote, &bytes);
                let checked = &checked;
                scope.spawn(move || {
                    part.iter()
                        .try_for_each(|id| copy(from, checked, to, id, bytes))
                })
            })
            .collect();
        copies.into_iter().try_for_each(|h| {
            h.join()
                .unwrap_or_else(|_| Err(Error::Internal("a copying thread panicked".into())))
        })
    })?;
    store::migrate::finish_move(index, &url)?;
    Ok(Moved {
        chunks: ids.len(),
        bytes: bytes.into_inner(),
    })
}

/// Copies chunk `id` as it is stored (a frame stays a frame), once `checked` has decoded it to
/// the bytes its name says, and checks the copy: read back from the bucket, the same bytes.
fn copy(
    from: &dyn ChunkStore,
    checked: &Framed,
    to: &ObjectChunkStore,
    id: &ChunkId,
    bytes: &AtomicU64,
) -> Result<()> {
    checked.get(id)?;
    let data = from.load(id)?.as_ref().as_ref().to_vec();
    to.publish(vec![to.stage(id, &data)?])?;
    if to.load(id)?.as_ref().as_ref() != data.as_slice() {
        return Err(StoreError::CorruptChunk(*id).into());
    }
    bytes.fetch_add(data.len() as u64, Ordering::Relaxed);
    Ok(())
}
