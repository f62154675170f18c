//! Output chunk buffers of one merge, reused once the HTTP layer has sent them.

use std::sync::{Arc, Mutex, Weak};

use bytes::Bytes;

/// Output chunk buffers of one merge, reused once the HTTP layer has sent them: a fresh 4 MiB
/// buffer costs a page fault and the zeroing of every page (see docs/PERFORMANCE.md), about as
/// much as merging into it. Holds at most [`Buffers::KEEP`] free buffers; dropped with the
/// merge.
#[derive(Default)]
pub(super) struct Buffers {
    free: Mutex<Vec<Vec<u8>>>,
}

impl Buffers {
    /// About the buffers in flight with two workers: each one's `run::AHEAD` queue and the one it
    /// fills, the one being sent, and what the HTTP layer holds (at most 64 MiB kept free).
    const KEEP: usize = 16;

    /// A buffer of `len` bytes with unspecified contents (the caller writes all of them).
    pub(super) fn take(&self, len: usize) -> Vec<u8> {
        let reused = self.free.lock().unwrap_or_else(|e| e.into_inner()).pop();
        let mut buf = reused.unwrap_or_default();
        if buf.len() != len {
            buf.clear();
            buf.resize(len, 0);
        }
        buf
    }

    /// `buf` as Bytes that come back here when the last reference is dropped.
    pub(super) fn wrap(self: &Arc<Self>, buf: Vec<u8>) -> Bytes {
        struct Lent(Vec<u8>, Weak<Buffers>);
        impl AsRef<[u8]> for Lent {
            fn as_ref(&self) -> &[u8] {
                &self.0
            }
        }
        impl Drop for Lent {
            fn drop(&mut self) {
                if let Some(pool) = self.1.upgrade() {
                    let mut free = pool.free.lock().unwrap_or_else(|e| e.into_inner());
                    if free.len() < Buffers::KEEP {
                        free.push(std::mem::take(&mut self.0));
                    }
                }
            }
        }
        Bytes::from_owner(Lent(buf, Arc::downgrade(self)))
    }
}
