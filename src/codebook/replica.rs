//! Codebooks as caches of a metadata that other servers share (`metadata::Shared`).
//!
//! Each codebook in memory is a copy of one version. Before a request uses it, one cheap
//! query compares that version with the database's ([`Service::codebook`]); a copy that is
//! behind catches up under its writer's lock by applying what changed (entries added and
//! removed since, the new record), never by a rebuild: the leverage engine takes the new rows
//! in as it does a local upload's. So a request answered by this server sees every write
//! another server acknowledged before the request arrived (read-your-writes across servers).
//! A codebook this server has not seen is loaded; one that is gone is dropped. While the
//! database cannot be reached, a server cannot know its copy is current, so it answers 503
//! (`metadata_unavailable`) to reads as to writes.
//!
//! The version checks of one codebook are shared ([`Checks`]): a request waits for the
//! answer of a check that started after it arrived, and the requests that arrive while one
//! runs share the next, so a busy codebook costs the database one query per round trip, not
//! one per request.
//!
//! Writers catch up first, then compute their change; the commit is refused if another
//! server committed meanwhile (`Error::Stale`), and [`Service::retry_stale`] runs the change
//! again on the caught-up state. Seqs, capacity and evictions are therefore decided on the
//! newest state, one commit after another.
//!
//! Chunks that no reference holds are deleted by the sweep ([`Service::sweep_shared`]), run
//! by a thread of every server after the grace period (see `crate::pg`'s leases); chunks
//! this server has pinned are left for a later sweep.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use super::metadata::{CatchUp, Shared, Version};
use super::{Codebook, Error, Result, Service, Writer};

/// Rounds a change computed on a stale copy is run again before the client gets a 503.
const STALE_ROUNDS: usize = 20;

impl Service {
    /// The shared engine, if other servers may be writing to it.
    fn others(&self) -> Option<&dyn Shared> {
        self.metadata.shared().filter(|s| s.others())
    }

    /// Codebook `name` as of the metadata's newest version: `known` (this server's copy) when
    /// it is current or after it caught up, loaded when this server had none.
    pub(super) fn current(
        &self,
        name: &str,
        known: Option<Arc<Codebook>>,
    ) -> Result<Arc<Codebook>> {
        let Some(shared) = self.others() else {
            return known.ok_or_else(|| Error::CodebookNotFound(name.to_string()));
        };
        let version = match &known {
            Some(cb) => cb.checks.check(|| shared.version(name))?,
            None => shared.version(name)?,
        };
        match (known, version) {
            (None, None) => Err(Error::CodebookNotFound(name.to_string())),
            (Some(cb), None) => {
                self.drop_codebook(&cb);
                Err(Error::CodebookNotFound(name.to_string()))
            }
            (Some(cb), Some(v)) if cb.read().record.version == Some(v) => Ok(cb),
            (Some(cb), Some(v)) => match self.writer_seen(&cb, Some(v)).map(drop) {
                Ok(()) => Ok(cb),
                // Deleted, and created again since: a new incarnation.
                Err(Error::CodebookNotFound(_)) => {
                    self.forget(&cb);
                    self.load_codebook(name)
                }
                Err(e) => Err(e),
            },
            (None, Some(_)) => self.load_codebook(name),
        }
    }

    /// Codebook `name` for an upload: as [`Service::codebook`] finds it, or this server's copy
    /// while the metadata cannot be reached. The upload then reads its whole body and fails
    /// at its commit (which catches up under the writer's lock first); failing before would
    /// cut the client off mid-body, and it would hear a broken pipe instead of the 503.
    pub(crate) fn codebook_to_upload(&self, name: &str) -> Result<Arc<Codebook>> {
        match self.codebook(name) {
            Err(Error::MetadataUnavailable(m)) => {
                let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
                map.get(name).cloned().ok_or(Error::MetadataUnavailable(m))
            }
            found => found,
        }
    }

    /// Brings the writer's copy to the newest version, if another server moved it on: the
    /// version `seen` by a check the caller just made, or one made here. A codebook gone from
    /// the metadata is cleared (its map entry goes at the next lookup: the map's lock is never
    /// taken under a writer's).
    pub(super) fn catch_up_if_behind(
        &self,
        w: &mut Writer<'_>,
        seen: Option<Version>,
    ) -> Result<()> {
        let Some(shared) = self.others() else {
            return Ok(());
        };
        let name = w.record.name.clone();
        let Some(from) = w.record.version else {
            return self.reread(w);
        };
        let newest = match seen {
            Some(v) => Some(v),
            None => w.cb.checks.check(|| shared.version(&name))?,
        };
        if newest == Some(from) {
            return Ok(());
        }
        match shared.catch_up(&name, from, w.record.next_seq)? {
            CatchUp::Gone => {
                w.clear();
                Err(Error::CodebookNotFound(name))
            }
            CatchUp::Reload => self.reread(w),
            CatchUp::Apply {
                record,
                added,
                removed,
                updated,
                ..
            } => w.apply(self.chunks(), *record, added, &removed, updated),
        }
    }

    /// Loads codebook `name` (created by another server) into the map. If another request
    /// put a copy there meanwhile, that copy is used, caught up first: it may have been read
    /// before this request arrived.
    fn load_codebook(&self, name: &str) -> Result<Arc<Codebook>> {
        let state = self
            .load_state(name)?
            .ok_or_else(|| Error::CodebookNotFound(name.to_string()))?;
        let (cb, theirs) = {
            let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
            match map.entry(name.to_string()) {
                std::collections::btree_map::Entry::Occupied(e) => (e.get().clone(), true),
                std::collections::btree_map::Entry::Vacant(e) => {
                    (e.insert(Codebook::new(state)).clone(), false)
                }
            }
        };
        if theirs {
            drop(self.writer(&cb)?);
        }
        Ok(cb)
    }

    /// Drops this server's copy of a codebook another server deleted.
    fn drop_codebook(&self, cb: &Arc<Codebook>) {
        if let Ok(mut w) = cb.write() {
            w.clear();
        }
        self.forget(cb);
    }

    /// Takes `cb` out of the map, unless another copy replaced it there.
    fn forget(&self, cb: &Arc<Codebook>) {
        let mut map = self.codebooks.write().unwrap_or_else(|p| p.into_inner());
        if map.get(&cb.name).is_some_and(|c| Arc::ptr_eq(c, cb)) {
            map.remove(&cb.name);
        }
    }

    /// Brings the map to the metadata's list of codebooks (for a listing): loads the new,
    /// drops the gone, catches up the rest.
    pub(super) fn sync_codebooks(&self) -> Result<()> {
        let Some(shared) = self.others() else {
            return Ok(());
        };
        let versions = shared.versions()?;
        let known: Vec<Arc<Codebook>> = {
            let map = self.codebooks.read().unwrap_or_else(|p| p.into_inner());
            map.values().cloned().collect()
        };
        for cb in &known {
            if !versions.iter().any(|(name, _)| *name == cb.name) {
                self.drop_codebook(cb);
            }
        }
        for (name, version) in versions {
            let cb = self
                .codebooks
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .get(&name)
                .cloned();
            let fresh = match cb {
                Some(cb) if cb.read().record.version == Some(version) => continue,
                Some(cb) => self.writer_seen(&cb, Some(version)).map(drop),
                None => self.load_codebook(&name).map(drop),
            };
            match fresh {
                // Deleted since the list was read.
                Ok(()) | Err(Error::CodebookNotFound(_)) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// Runs `change` until it is not refused as stale (each round catches up first, as
    /// every writer does), at most [`STALE_ROUNDS`] times.
    pub(crate) fn retry_stale<T>(&self, mut change: impl FnMut() -> Result<T>) -> Result<T> {
        let mut round = 0;
        loop {
            match change() {
                Err(Error::Stale(_)) if round + 1 < STALE_ROUNDS => round += 1,
                done => return done,
            }
        }
    }

    /// Deletes the chunks whose grace ran out (a shared engine's sweep), except those this
    /// server has pinned.
    pub(crate) fn sweep_shared(&self) -> Result<usize> {
        let Some(shared) = self.metadata.shared() else {
            return Ok(0);
        };
        let _one = self.sweeping.lock().unwrap_or_else(|p| p.into_inner());
        let pinned: std::collections::HashSet<_> = {
            let pins = self.pins.lock().unwrap_or_else(|p| p.into_inner());
            pins.keys().copied().collect()
        };
        let chunks = self.chunks();
        shared.sweep(&|id| pinned.contains(id), &|id| chunks.remove(id))
    }

    /// Starts the thread that sweeps a shared engine's chunks every quarter of the grace
    /// period (between 0.25 s and a minute), for as long as the service lives.
    pub(super) fn start_sweeper(self: &Arc<Self>) {
        let Some(shared) = self.metadata.shared() else {
            return;
        };
        let every = (shared.grace() / 4).clamp(Duration::from_millis(250), Duration::from_secs(60));
        let svc = Arc::downgrade(self);
        let spawned = std::thread::Builder::new()
            .name("chunk-sweep".into())
            .spawn(move || loop {
                std::thread::sleep(every);
                let Some(svc) = svc.upgrade() else { return };
                if let Err(e) = svc.sweep_shared() {
                    tracing::warn!(error = %e, "the chunk sweep failed; it runs again soon");
                }
            });
        if let Err(e) = spawned {
            tracing::error!(error = %e, "could not start the chunk sweep; unreferenced chunks stay until a restart");
        }
    }
}

/// The version checks of one codebook, shared by the requests that need one at the same time.
/// A request uses the answer of a check that started after it arrived (so the answer covers
/// every write acknowledged before it did); one check runs at a time, and those who arrive
/// while it runs share the next.
#[derive(Default)]
pub(crate) struct Checks {
    state: Mutex<CheckState>,
    finished: Condvar,
}

#[derive(Default)]
struct CheckState {
    /// Checks started so far; they are numbered in that order, and finish in it.
    started: u64,
    /// The number of the last check that finished, and its answer.
    finished: u64,
    answer: Option<std::result::Result<Option<Version>, Error>>,
    running: bool,
}

impl Checks {
    /// The codebook's version by a check that started after this call did: `query`'s answer,
    /// run here or by another caller.
    pub(crate) fn check(
        &self,
        query: impl FnOnce() -> Result<Option<Version>>,
    ) -> Result<Option<Version>> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let need = s.started + 1;
        let mut query = Some(query);
        loop {
            if s.finished >= need {
                return match &s.answer {
                    Some(Ok(v)) => Ok(*v),
                    Some(Err(e)) => Err(again(e)),
                    None => Err(Error::Internal(
                        "a version check finished without an answer".into(),
                    )),
                };
            }
            if !s.running {
                let Some(query) = query.take() else {
                    return Err(Error::Internal("a version check ran twice".into()));
                };
                s.running = true;
                s.started += 1;
                let mine = s.started;
                drop(s);
                let running = Running { checks: self };
                let answer = query();
                std::mem::forget(running);
                s = self.state.lock().unwrap_or_else(|p| p.into_inner());
                (s.running, s.finished, s.answer) = (false, mine, Some(answer));
                self.finished.notify_all();
                continue;
            }
            s = self.finished.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// Lets the waiters go if a check's query panics (they then start one of their own).
struct Running<'a> {
    checks: &'a Checks,
}

impl Drop for Running<'_> {
    fn drop(&mut self) {
        let mut s = self.checks.state.lock().unwrap_or_else(|p| p.into_inner());
        s.running = false;
        self.checks.finished.notify_all();
    }
}

/// A check's error again, for each request that shares it.
fn again(e: &Error) -> Error {
    match e {
        Error::MetadataUnavailable(m) => Error::MetadataUnavailable(m.clone()),
        other => Error::Internal(other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU64, Ordering::SeqCst};
    use std::sync::mpsc;

    use super::*;

    fn v(commits: i64) -> Option<Version> {
        Some(Version {
            incarnation: 1,
            commits,
        })
    }

    /// A request that arrives while a check runs does not take that check's answer (it may
    /// predate a write acknowledged before the request): it gets the next one's.
    #[test]
    fn a_check_that_started_before_a_request_does_not_answer_it() {
        let checks = Arc::new(Checks::default());
        let (started, go) = (mpsc::channel(), mpsc::channel::<()>());
        let first = {
            let (checks, started) = (checks.clone(), started.0);
            let go = go.1;
            std::thread::spawn(move || {
                checks.check(|| {
                    started.send(()).unwrap();
                    go.recv().unwrap();
                    Ok(v(1))
                })
            })
        };
        started.1.recv().unwrap();
        let second = {
            let checks = checks.clone();
            std::thread::spawn(move || checks.check(|| Ok(v(2))))
        };
        // Let the second request wait on the running check, then end it.
        std::thread::sleep(std::time::Duration::from_millis(50));
        go.0.send(()).unwrap();
        assert_eq!(first.join().unwrap().unwrap(), v(1));
        assert_eq!(second.join().unwrap().unwrap(), v(2));
    }

    /// Requests that arrive together share checks: far fewer queries than requests, and each
    /// request an answer at least as new as the last write before it arrived.
    #[test]
    fn requests_at_once_share_checks_and_see_every_earlier_write() {
        let checks = Arc::new(Checks::default());
        let (writes, queries) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let threads: Vec<_> = (0..16)
            .map(|_| {
                let (checks, writes, queries) = (checks.clone(), writes.clone(), queries.clone());
                std::thread::spawn(move || {
                    for _ in 0..50 {
                        let before = writes.fetch_add(1, SeqCst) + 1;
                        let got = checks
                            .check(|| {
                                queries.fetch_add(1, SeqCst);
                                std::thread::sleep(std::time::Duration::from_millis(1));
                                Ok(v(writes.load(SeqCst) as i64))
                            })
                            .unwrap();
                        assert!(got.unwrap().commits as u64 >= before);
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let q = queries.load(SeqCst);
        assert!(q < 16 * 50 / 2, "{q} queries for 800 requests");
        // An error is every sharer's.
        let e = checks.check(|| Err(Error::MetadataUnavailable("down".into())));
        assert!(matches!(e, Err(Error::MetadataUnavailable(m)) if m == "down"));
    }
}
