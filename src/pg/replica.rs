//! The versions of codebooks, for servers that keep them in memory as caches of the database
//! (`codebook::metadata::Shared`): the version check a read makes, a codebook loaded whole at
//! one version, and the catch-up of a copy that is behind, each read in one snapshot of the
//! database (a repeatable-read transaction), so a copy never mixes two versions.
//!
//! A catch-up applies what changed since the copy's version: the entries above the seqs it
//! knows (seqs only grow), the seqs the commits since removed (`removed_entries`), and the
//! entries below them whose record a commit since replaced (a pin: `entries.changed_at`). A
//! copy of an older incarnation, or older than the log keeps, is loaded whole instead.

use tokio_postgres::{Client, IsolationLevel, Row, Transaction};

use super::metadata::{parse, record_of, PgMetadata, RECORD};
use crate::codebook::metadata::{CatchUp, Loaded, Shared};
use crate::codebook::records::{f32s_from_le, EntryRecord, Version};
use crate::codebook::Result;
use crate::store::{ChunkId, StoreError};

/// A read-only transaction that sees one snapshot of the database.
async fn snapshot(c: &mut Client) -> std::result::Result<Transaction<'_>, tokio_postgres::Error> {
    c.build_transaction()
        .isolation_level(IsolationLevel::RepeatableRead)
        .read_only(true)
        .start()
        .await
}

fn version_of(row: &Row, at: usize) -> Version {
    Version {
        incarnation: row.get(at),
        commits: row.get(at + 1),
    }
}

fn entries_of(rows: &[Row]) -> Result<Vec<EntryRecord>> {
    rows.iter()
        .map(|r| parse("entry record", r.get(0)))
        .collect()
}

/// What [`PgMetadata::catch_up`] read in its transaction.
enum Read {
    Gone,
    Reload,
    Apply(Row, Vec<Row>, Vec<Row>, Vec<Row>),
}

impl Shared for PgMetadata {
    fn others(&self) -> bool {
        !self.alone
    }

    fn grace(&self) -> std::time::Duration {
        self.grace
    }

    fn version(&self, name: &str) -> Result<Option<Version>> {
        let name = name.to_string();
        let rows = self
            .pg
            .run("reading a codebook's version", move |mut c| async move {
                c.query_prepared(
                    "SELECT incarnation, version FROM codebooks WHERE name = $1",
                    &[&name],
                )
                .await
            })?;
        Ok(rows.first().map(|r| version_of(r, 0)))
    }

    fn versions(&self) -> Result<Vec<(String, Version)>> {
        let rows = self
            .pg
            .run("reading the codebooks' versions", |c| async move {
                c.query("SELECT name, incarnation, version FROM codebooks", &[])
                    .await
            })?;
        Ok(rows.iter().map(|r| (r.get(0), version_of(r, 1))).collect())
    }

    fn load(&self, name: &str) -> Result<Option<Loaded>> {
        let name = name.to_string();
        let read = self.pg.run("loading a codebook", move |mut c| async move {
            let tx = snapshot(&mut c).await?;
            let sql = format!("SELECT {RECORD} FROM codebooks WHERE name = $1");
            let Some(record) = tx.query_opt(&sql, &[&name]).await? else {
                return Ok(None);
            };
            let entries = tx
                .query(
                    "SELECT record::text FROM entries WHERE codebook = $1 ORDER BY seq",
                    &[&name],
                )
                .await?;
            Ok(Some((record, entries)))
        })?;
        let Some((record, entries)) = read else {
            return Ok(None);
        };
        let record = record_of(&record)?;
        Ok(Some(Loaded {
            version: record.version.expect("read with its version"),
            record,
            entries: entries_of(&entries)?,
        }))
    }

    fn catch_up(&self, name: &str, from: Version, next_seq: u64) -> Result<CatchUp> {
        let name = name.to_string();
        let read = self
            .pg
            .run("catching up with a codebook", move |mut c| async move {
                let tx = snapshot(&mut c).await?;
                let sql = format!("SELECT {RECORD}, removals_from FROM codebooks WHERE name = $1");
                let Some(row) = tx.query_opt(&sql, &[&name]).await? else {
                    return Ok(Read::Gone);
                };
                let logged_from: i64 = row.get(3);
                if version_of(&row, 1).incarnation != from.incarnation || from.commits < logged_from
                {
                    return Ok(Read::Reload);
                }
                let removed = tx
                    .query(
                        "SELECT seq FROM removed_entries WHERE codebook = $1 AND version > $2",
                        &[&name, &from.commits],
                    )
                    .await?;
                let added = tx
                    .query(
                        "SELECT record::text, fingerprint FROM entries
                     WHERE codebook = $1 AND seq >= $2 ORDER BY seq",
                        &[&name, &(next_seq as i64)],
                    )
                    .await?;
                let updated = tx
                    .query(
                        "SELECT record::text FROM entries
                     WHERE codebook = $1 AND seq < $2 AND changed_at > $3 ORDER BY seq",
                        &[&name, &(next_seq as i64), &from.commits],
                    )
                    .await?;
                Ok(Read::Apply(row, added, removed, updated))
            })?;
        let (row, added, removed, updated) = match read {
            Read::Gone => return Ok(CatchUp::Gone),
            Read::Reload => return Ok(CatchUp::Reload),
            Read::Apply(row, added, removed, updated) => (row, added, removed, updated),
        };
        let record = record_of(&row)?;
        let added = added
            .iter()
            .map(|r| Ok((parse("entry record", r.get(0))?, f32s_from_le(r.get(1)))))
            .collect::<Result<Vec<_>>>()?;
        Ok(CatchUp::Apply {
            version: record.version.expect("read with its version"),
            record: Box::new(record),
            added,
            removed: removed.iter().map(|r| r.get::<_, i64>(0) as u64).collect(),
            updated: entries_of(&updated)?,
        })
    }

    fn lease(&self, id: &ChunkId, bytes: u64) -> Result<()> {
        self.lease_chunk(id, bytes)
    }

    fn end_leases(&self, chunks: &[ChunkId]) -> Result<()> {
        self.end_chunk_leases(chunks)
    }

    fn sweep(
        &self,
        keep: &dyn Fn(&ChunkId) -> bool,
        remove: &dyn Fn(&ChunkId) -> std::result::Result<(), StoreError>,
    ) -> Result<usize> {
        self.sweep_chunks(keep, remove)
    }
}
