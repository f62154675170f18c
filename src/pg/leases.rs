//! Chunk lifetime with several servers: no server deletes a chunk that another one reads or
//! is about to reference, without any server knowing what the others hold.
//!
//! A chunk's row in `chunks` decides whether its object may exist. At 0 references the row
//! is kept until `keep_until`, the release plus the grace period (`--chunk-grace-s`), so a
//! merge or download that another server started from an older copy of the codebook keeps
//! reading; and while an upload's lease holds it (`chunk_leases`), which the upload takes
//! *before* it writes the chunk or finds it stored, so that what it found cannot be deleted
//! before its commit. A commit references only rows that exist and are not being deleted
//! (`metadata.rs`). Leases are by server (the id kept in its data directory) and last an hour
//! at least; a server that starts drops its previous process's, whose uploads died with it.
//!
//! The sweep (any server, every so often) marks the rows whose time ran out `deleting_since`
//! in one statement, deletes their objects, then their rows. A lease or a commit never takes a
//! marked row: a lease waits for the sweep to finish with it and then creates the row anew
//! (and the upload writes the object again); a commit fails (503, send again). A marked row
//! is only ever deleted, so any sweep may take one over (two deleting one object is
//! harmless): one that died between the steps leaves marked rows for the next.
//!
//! What is left out: an object whose row is gone is garbage that no sweep finds (an upload
//! whose lease ran out and was swept while its PUT was still in flight); it costs space, never
//! a wrong answer.

use std::time::Duration;

use super::metadata::{chunk_id, PgMetadata};
use crate::codebook::{Error, Result};
use crate::store::{ChunkId, StoreError};

/// How long a lease waits for a sweep that is deleting one of its chunks.
const LEASE_WAIT: Duration = Duration::from_secs(10);

/// Rows a sweep takes at a time: a lease that meets one of them waits for at most this many
/// object deletions.
const SWEEP_BATCH: i64 = 100;

/// A transaction whose commit does not wait for the disk (`synchronous_commit = off`): for
/// leases, whose loss in a crash of the database is safe (the row and lease are both gone, and
/// the upload's commit then finds no row and fails: the client sends it again). Spares an
/// upload a flush per chunk.
async fn unflushed(
    c: &mut tokio_postgres::Client,
) -> std::result::Result<tokio_postgres::Transaction<'_>, tokio_postgres::Error> {
    let tx = c.transaction().await?;
    tx.batch_execute("SET LOCAL synchronous_commit TO off")
        .await?;
    Ok(tx)
}

impl PgMetadata {
    /// Leases chunk `id` of `bytes` for one upload of this server's, in one statement: its
    /// row (new, or a no-op update that locks an existing one, so that a sweep marking it
    /// waits for this lease or this lease for the sweep), then the lease.
    pub(super) fn lease_chunk(&self, id: &ChunkId, bytes: u64) -> Result<()> {
        let deadline = std::time::Instant::now() + LEASE_WAIT;
        loop {
            let (id, bytes) = (id.0.to_vec(), bytes as i64);
            let (holder, lease_s) = (self.holder.clone(), self.lease().as_secs_f64());
            let row = self.pg.run("leasing a chunk", move |mut c| async move {
                let tx = unflushed(&mut c).await?;
                let row = tx
                    .query_one(
                        "WITH live AS (
                         INSERT INTO chunks (id, refs, bytes, keep_until) VALUES ($1, 0, $2, now())
                         ON CONFLICT (id) DO UPDATE SET refs = chunks.refs
                             WHERE chunks.deleting_since IS NULL
                         RETURNING id
                     ), leased AS (
                         INSERT INTO chunk_leases (chunk, holder, uploads, until)
                         SELECT id, $3, 1, now() + make_interval(secs => $4) FROM live
                         ON CONFLICT (chunk, holder) DO UPDATE
                             SET uploads = chunk_leases.uploads + 1, until = EXCLUDED.until
                         RETURNING chunk
                     )
                     SELECT count(*) FROM leased",
                        &[&id, &bytes, &holder, &lease_s],
                    )
                    .await?;
                tx.commit().await?;
                Ok(row)
            })?;
            if row.get::<_, i64>(0) == 1 {
                return Ok(());
            }
            if std::time::Instant::now() > deadline {
                return Err(Error::ChunksUnavailable(
                    "a chunk of this upload is being deleted by a sweep that does not finish; retry in a moment".into(),
                ));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Ends one upload's lease of this server's on each of `chunks`.
    pub(super) fn end_chunk_leases(&self, chunks: &[ChunkId]) -> Result<()> {
        let ids: Vec<Vec<u8>> = chunks.iter().map(|id| id.0.to_vec()).collect();
        let holder = self.holder.clone();
        self.pg.run("ending leases", move |mut c| async move {
            let tx = unflushed(&mut c).await?;
            tx.execute(
                "UPDATE chunk_leases SET uploads = uploads - 1 WHERE holder = $2 AND chunk = ANY($1)",
                &[&ids, &holder],
            )
            .await?;
            tx.commit().await
        })?;
        Ok(())
    }

    /// How long an upload's lease lasts: the grace period, and at least an hour (an upload
    /// slower than that loses its chunks, and its commit fails).
    fn lease(&self) -> Duration {
        self.grace.max(Duration::from_secs(3600))
    }

    /// Drops the leases this server's previous process held: it was stopped or killed, and
    /// its uploads with it.
    pub(super) fn drop_own_leases(&self) -> Result<()> {
        let holder = self.holder.clone();
        self.pg
            .run("dropping a previous run's leases", move |c| async move {
                c.execute("DELETE FROM chunk_leases WHERE holder = $1", &[&holder])
                    .await
            })?;
        Ok(())
    }

    /// Sweeps in batches until no row is due.
    pub(super) fn sweep_chunks(
        &self,
        keep: &dyn Fn(&ChunkId) -> bool,
        remove: &dyn Fn(&ChunkId) -> std::result::Result<(), StoreError>,
    ) -> Result<usize> {
        let mut total = 0;
        loop {
            let (marked, gone) = self.sweep_batch(keep, remove)?;
            total += gone;
            if marked < SWEEP_BATCH as usize {
                return Ok(total);
            }
        }
    }

    /// One batch: mark, delete the objects, delete the rows (and unmark those kept or whose
    /// object could not be deleted). Returns (rows marked, chunks deleted).
    fn sweep_batch(
        &self,
        keep: &dyn Fn(&ChunkId) -> bool,
        remove: &dyn Fn(&ChunkId) -> std::result::Result<(), StoreError>,
    ) -> Result<(usize, usize)> {
        let rows = self.pg.run("marking chunks to sweep", |mut c| async move {
            let tx = c.transaction().await?;
            tx.execute(
                "DELETE FROM chunk_leases WHERE until < now() OR uploads = 0",
                &[],
            )
            .await?;
            // Lock the candidates first; then, in a statement of its own (which sees every
            // lease committed before it), mark those no lease holds. A lease that comes
            // later waits on the row lock and then finds the row marked.
            let due = tx
                .query(
                    "SELECT id FROM chunks
                     WHERE refs = 0 AND (keep_until < now() OR deleting_since IS NOT NULL)
                     ORDER BY keep_until LIMIT $1 FOR UPDATE SKIP LOCKED",
                    &[&SWEEP_BATCH],
                )
                .await?;
            let due: Vec<Vec<u8>> = due.iter().map(|r| r.get(0)).collect();
            let marked = tx
                .query(
                    "UPDATE chunks SET deleting_since = now()
                     WHERE id = ANY($1) AND refs = 0 AND (deleting_since IS NOT NULL
                       OR NOT EXISTS (SELECT 1 FROM chunk_leases l WHERE l.chunk = chunks.id AND l.uploads > 0))
                     RETURNING id",
                    &[&due],
                )
                .await?;
            tx.commit().await?;
            Ok((due.len(), marked))
        })?;
        let (candidates, rows) = rows;
        let (mut gone, mut back) = (Vec::new(), Vec::new());
        let mut failed = false;
        for row in &rows {
            let id = chunk_id(row.get(0))?;
            // After one failed delete (the store unreachable) the rest wait for the next
            // sweep instead of each retrying for seconds.
            let removed =
                !failed && !keep(&id) && remove(&id).inspect_err(|_| failed = true).is_ok();
            if removed { &mut gone } else { &mut back }.push(id.0.to_vec());
        }
        let n = gone.len();
        self.pg
            .run("deleting swept chunks' rows", move |c| async move {
                c.execute(
                    "DELETE FROM chunks WHERE id = ANY($1) AND deleting_since IS NOT NULL",
                    &[&gone],
                )
                .await?;
                c.execute(
                    "UPDATE chunks SET deleting_since = NULL WHERE id = ANY($1)",
                    &[&back],
                )
                .await
            })?;
        Ok((candidates, n))
    }
}
