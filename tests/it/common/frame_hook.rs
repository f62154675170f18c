//! A chunk store that runs a hook around each frame write of the store it wraps and passes
//! everything else through: how the compression tests step in between a frame's encoding and
//! its write (a disk that fills up, two writers of one chunk held at a gate). The hook's own
//! state is reached through the wrapper (`Deref`).

use std::ops::Deref;
use std::sync::Arc;

use codemerge::store::{ChunkBytes, ChunkId, ChunkStore, Staged, StoreError};

pub trait FrameHook: Send + Sync + 'static {
    /// Runs before frame `id` is staged.
    fn before(&self, id: &ChunkId);
    /// Runs after frame `id` was staged, or failed to be.
    fn after(&self, _id: &ChunkId) {}
}

pub struct Hooked<H> {
    pub inner: Arc<dyn ChunkStore>,
    pub hook: H,
}

impl<H> Deref for Hooked<H> {
    type Target = H;
    fn deref(&self) -> &H {
        &self.hook
    }
}

impl<H: FrameHook> ChunkStore for Hooked<H> {
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        self.inner.stage(id, data)
    }
    fn stage_frame(&self, id: &ChunkId, frame: &[u8]) -> Result<Staged, StoreError> {
        self.hook.before(id);
        let staged = self.inner.stage_frame(id, frame);
        self.hook.after(id);
        staged
    }
    fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        self.inner.stage_over(id, data)
    }
    fn publish(&self, staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError> {
        self.inner.publish(staged)
    }
    fn keeps_first(&self) -> Result<bool, StoreError> {
        self.inner.keeps_first()
    }
    fn discard(&self, staged: Vec<Staged>) {
        self.inner.discard(staged)
    }
    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError> {
        self.inner.get(id)
    }
    fn load(&self, id: &ChunkId) -> Result<ChunkBytes, StoreError> {
        self.inner.load(id)
    }
    fn read_ranges(&self, id: &ChunkId, ranges: &[(u64, usize)]) -> Result<Vec<u8>, StoreError> {
        self.inner.read_ranges(id, ranges)
    }
    fn len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        self.inner.len(id)
    }
    fn stored_len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        self.inner.stored_len(id)
    }
    fn deps(&self, id: &ChunkId) -> Result<Vec<ChunkId>, StoreError> {
        self.inner.deps(id)
    }
    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError> {
        self.inner.contains(id)
    }
    fn remove(&self, id: &ChunkId) -> Result<(), StoreError> {
        self.inner.remove(id)
    }
    fn list(&self) -> Result<Vec<ChunkId>, StoreError> {
        self.inner.list()
    }
    fn available_bytes(&self) -> Result<Option<u64>, StoreError> {
        self.inner.available_bytes()
    }
    fn clean_temporaries(&self) -> Result<usize, StoreError> {
        self.inner.clean_temporaries()
    }
}
