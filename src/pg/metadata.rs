//! [`Metadata`] on the tables of `migrations/postgres/`: one transaction per commit.
//!
//! Reference counts change in SQL (`refs = refs + delta`), so commits that share chunks count
//! right without a lock of this process's: the row locks of the updates order them. A count
//! goes up only on a row that exists and is not being deleted (an upload leased it, or it is
//! referenced already); one that reaches 0 keeps its row for the grace period (`leases.rs`),
//! and the commit reports the chunk as freed; a count below 0 fails the commit (a check
//! constraint), which then changes nothing.
//!
//! Every commit to a codebook first moves its row from the version the change was computed
//! on to the next (`advance`): a commit computed on an older version changes nothing and is
//! `Error::Stale`, so commits of several servers to one codebook apply in one order, each on
//! the state the one before it left. The seqs a commit removes go to `removed_entries`, from
//! which servers behind catch up (`replica.rs`).

use std::collections::HashMap;

use tokio_postgres::Transaction;

use super::Pg;
use crate::codebook::metadata::{Change, Committed, KeyUse, Metadata, RefDeltas};
use crate::codebook::records::{
    f32s_from_le, f32s_to_le, json, CodebookRecord, EntryRecord, Version,
};
use crate::codebook::{Error, Result};
use crate::store::ChunkId;

pub struct PgMetadata {
    pub(super) pg: Pg,
    /// How long chunks no reference holds are kept, and uploads' leases last (`leases.rs`).
    pub(super) grace: std::time::Duration,
    /// This server holds the database alone (its chunks are its own files): no other server
    /// writes, so its codebooks in memory need no version checks.
    pub(super) alone: bool,
    /// Who this server is in `chunk_leases`.
    pub(super) holder: String,
    /// One commit at a time from this server. Commits of different codebooks that share
    /// chunks would otherwise lock the same count rows in different orders, and PostgreSQL
    /// would abort one of them as a deadlock.
    commit_lock: std::sync::Mutex<()>,
}

impl PgMetadata {
    pub(super) fn new(
        pg: Pg,
        grace: std::time::Duration,
        alone: bool,
        holder: String,
    ) -> PgMetadata {
        PgMetadata {
            pg,
            grace,
            alone,
            holder,
            commit_lock: Default::default(),
        }
    }

    fn one_at_a_time(&self) -> std::sync::MutexGuard<'_, ()> {
        self.commit_lock.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The chunks codebook `name` holds and how many references it holds on each.
    pub fn references(&self, name: &str) -> Result<Vec<(ChunkId, u64)>> {
        let name = name.to_string();
        let rows = self
            .pg
            .run("reading a codebook's references", move |c| async move {
                c.query(
                    "SELECT chunk, refs FROM codebook_chunks WHERE codebook = $1",
                    &[&name],
                )
                .await
            })?;
        rows.iter()
            .map(|r| Ok((chunk_id(r.get(0))?, r.get::<_, i64>(1) as u64)))
            .collect()
    }

    /// Every referenced chunk: references over all codebooks, and its bytes.
    pub fn chunk_counts(&self) -> Result<Vec<(ChunkId, u64, u64)>> {
        let rows = self.pg.run("reading the chunk counts", |c| async move {
            c.query("SELECT id, refs, bytes FROM chunks WHERE refs > 0", &[])
                .await
        })?;
        rows.iter()
            .map(|r| {
                let (refs, bytes): (i64, i64) = (r.get(1), r.get(2));
                Ok((chunk_id(r.get(0))?, refs as u64, bytes as u64))
            })
            .collect()
    }
}

/// The columns of a codebook's row that [`record_of`] reads.
pub(super) const RECORD: &str = "record::text, incarnation, version";

/// A codebook's record from the [`RECORD`] columns of its row, with its version.
pub(super) fn record_of(row: &tokio_postgres::Row) -> Result<CodebookRecord> {
    let mut record: CodebookRecord = parse("codebook record", row.get(0))?;
    record.version = Some(Version {
        incarnation: row.get(1),
        commits: row.get(2),
    });
    Ok(record)
}

pub(super) fn parse<T: serde::de::DeserializeOwned>(what: &str, text: &str) -> Result<T> {
    crate::codebook::records::parse(what, text.as_bytes())
}

pub(super) fn chunk_id(bytes: &[u8]) -> Result<ChunkId> {
    <[u8; 32]>::try_from(bytes)
        .map(ChunkId)
        .map_err(|_| Error::Internal("a chunk id in the metadata is not 32 bytes".into()))
}

/// The chunks of `deltas` whose count goes up (`up`) or down, as arrays for `unnest`: ids,
/// deltas, bytes.
pub(super) fn columns(deltas: &RefDeltas, up: bool) -> (Vec<Vec<u8>>, Vec<i64>, Vec<i64>) {
    let some = deltas.iter().filter(|(_, d)| (d.0 > 0) == up && d.0 != 0);
    let (mut ids, mut ds, mut bs) = (Vec::new(), Vec::new(), Vec::new());
    for (id, &(d, b)) in some {
        ids.push(id.0.to_vec());
        ds.push(d);
        bs.push(b as i64);
    }
    (ids, ds, bs)
}

/// What applying `deltas` for codebook `name` did: bytes newly stored anywhere, the change of
/// the codebook's stored bytes, and the chunks whose last reference went.
#[derive(Default)]
struct Counted {
    new_bytes: u64,
    stored_delta: i64,
    freed: Vec<ChunkId>,
}

type Rows = std::result::Result<Vec<tokio_postgres::Row>, tokio_postgres::Error>;

/// Runs `sql` unless `skip` (its arrays are empty): a commit makes as few round trips as its
/// change needs.
async fn query_unless(
    skip: bool,
    tx: &Transaction<'_>,
    sql: &str,
    params: &[&(dyn tokio_postgres::types::ToSql + Sync)],
) -> Rows {
    if skip {
        return Ok(Vec::new());
    }
    tx.query(sql, params).await
}

/// Adds the references that go up (their rows must exist and not be being deleted: an
/// upload leased them, or something references them) and takes away those that go down
/// (their rows must exist: a release of a chunk nothing holds is a bug, as is a count below
/// 0, which the check constraint refuses); a count that reaches 0 is kept `grace_s` seconds.
/// Returns the rows as they are now, (chunk, refs, bytes): those that went up, then down.
/// A reference that comes with its bytes sets them: a lease records a chunk's bytes before it
/// is written, and a compressed chunk takes fewer in the store (`store::codec`).
async fn add_global(tx: &Transaction<'_>, deltas: &RefDeltas, grace_s: f64) -> Rows {
    let (ids, ds, bs) = columns(deltas, true);
    let mut rows = query_unless(
        ids.is_empty(),
        tx,
        "UPDATE chunks SET refs = chunks.refs + d.delta,
             bytes = CASE WHEN d.bytes > 0 THEN d.bytes ELSE chunks.bytes END
         FROM unnest($1::bytea[], $2::bigint[], $3::bigint[]) AS d (id, delta, bytes)
         WHERE chunks.id = d.id AND chunks.deleting_since IS NULL
         RETURNING chunks.id, chunks.refs, chunks.bytes",
        &[&ids, &ds, &bs],
    )
    .await?;
    let (ids, ds, _) = columns(deltas, false);
    let down = query_unless(
        ids.is_empty(),
        tx,
        "UPDATE chunks SET refs = chunks.refs + d.delta,
             keep_until = CASE WHEN chunks.refs + d.delta = 0
                 THEN now() + make_interval(secs => $3) ELSE chunks.keep_until END
         FROM unnest($1::bytea[], $2::bigint[]) AS d (id, delta)
         WHERE chunks.id = d.id
         RETURNING chunks.id, chunks.refs, chunks.bytes",
        &[&ids, &ds, &grace_s],
    )
    .await?;
    rows.extend(down);
    Ok(rows)
}

async fn add_codebook(tx: &Transaction<'_>, name: &str, deltas: &RefDeltas) -> Rows {
    let (ids, ds, _) = columns(deltas, true);
    let mut rows = query_unless(
        ids.is_empty(),
        tx,
        "INSERT INTO codebook_chunks (codebook, chunk, refs)
         SELECT $1, * FROM unnest($2::bytea[], $3::bigint[])
         ON CONFLICT (codebook, chunk) DO UPDATE SET refs = codebook_chunks.refs + EXCLUDED.refs
         RETURNING chunk, refs",
        &[&name, &ids, &ds],
    )
    .await?;
    let (ids, ds, _) = columns(deltas, false);
    let down = query_unless(
        ids.is_empty(),
        tx,
        "UPDATE codebook_chunks SET refs = codebook_chunks.refs + d.delta
         FROM unnest($2::bytea[], $3::bigint[]) AS d (chunk, delta)
         WHERE codebook_chunks.codebook = $1 AND codebook_chunks.chunk = d.chunk
         RETURNING codebook_chunks.chunk, codebook_chunks.refs",
        &[&name, &ids, &ds],
    )
    .await?;
    rows.extend(down);
    Ok(rows)
}

/// Why a commit's counts could not be applied (nothing may then be committed).
enum Uncounted {
    /// A reference went up on a chunk with no live row: its lease ran out before the commit.
    Gone,
    /// A release named a chunk without a row: a bug.
    Unheld,
}

/// Applies `deltas` to the global counts and to `name`'s, deletes `name`'s rows that reached
/// 0 (the global ones stay for the grace period, `grace_s`).
async fn count(
    tx: &Transaction<'_>,
    name: &str,
    deltas: &RefDeltas,
    grace_s: f64,
) -> std::result::Result<std::result::Result<Counted, Uncounted>, tokio_postgres::Error> {
    let delta: HashMap<Vec<u8>, i64> = deltas
        .iter()
        .filter(|(_, d)| d.0 != 0)
        .map(|(id, d)| (id.0.to_vec(), d.0))
        .collect();
    let global = add_global(tx, deltas, grace_s).await?;
    let ups = delta.values().filter(|&&d| d > 0).count();
    if global
        .iter()
        .filter(|r| delta[&r.get::<_, Vec<u8>>(0)] > 0)
        .count()
        != ups
    {
        return Ok(Err(Uncounted::Gone));
    }
    let mine = add_codebook(tx, name, deltas).await?;
    if global.len() != delta.len() || mine.len() != delta.len() {
        return Ok(Err(Uncounted::Unheld));
    }
    let mut counted = Counted::default();
    let mut size = HashMap::new();
    let mut gone: Vec<Vec<u8>> = Vec::new();
    for row in &global {
        let (id, refs, bytes): (Vec<u8>, i64, i64) = (row.get(0), row.get(1), row.get(2));
        if refs == delta[&id] {
            counted.new_bytes += bytes as u64;
        }
        if refs == 0 {
            gone.push(id.clone());
        }
        size.insert(id, bytes);
    }
    let mut released = false;
    for row in &mine {
        let (id, refs): (Vec<u8>, i64) = (row.get(0), row.get(1));
        let (d, bytes) = (delta[&id], size[&id]);
        match (refs - d, refs) {
            (0, r) if r > 0 => counted.stored_delta += bytes,
            (o, 0) if o > 0 => counted.stored_delta -= bytes,
            _ => {}
        }
        released |= refs == 0;
    }
    let sql = "DELETE FROM codebook_chunks WHERE codebook = $1 AND refs = 0";
    query_unless(!released, tx, sql, &[&name]).await?;
    counted.freed = gone
        .iter()
        .filter_map(|id| <[u8; 32]>::try_from(&id[..]).ok().map(ChunkId))
        .collect();
    Ok(Ok(counted))
}

/// Writes `change`'s entries and keys for codebook `name`: the removed first, so a key an
/// evicted entry held may name the new one. An updated record is marked with the version
/// (`commits`) that changed it, for the catch-up of other servers' copies.
pub(super) async fn write_entries(
    tx: &Transaction<'_>,
    name: &str,
    commits: i64,
    change: &Change,
) -> std::result::Result<(), tokio_postgres::Error> {
    for e in &change.updated {
        let record = String::from_utf8(json(e)).expect("JSON is UTF-8");
        tx.execute(
            "UPDATE entries SET record = $3::text::jsonb, changed_at = $4
             WHERE codebook = $1 AND seq = $2",
            &[&name, &(e.seq as i64), &record, &commits],
        )
        .await?;
    }
    let removed: Vec<i64> = change.removed.iter().map(|r| r.0 as i64).collect();
    let sql = "DELETE FROM entries WHERE codebook = $1 AND seq = ANY($2)";
    query_unless(removed.is_empty(), tx, sql, &[&name, &removed]).await?;
    for a in &change.added {
        let seq = a.entry.seq as i64;
        let record = String::from_utf8(json(&a.entry)).expect("JSON is UTF-8");
        tx.execute(
            "INSERT INTO entries (codebook, seq, record, fingerprint) VALUES ($1, $2, $3::text::jsonb, $4)",
            &[&name, &seq, &record, &f32s_to_le(&a.fingerprint)],
        )
        .await?;
        if let (Some(key), Some(digest)) = (&a.entry.key, &a.digest) {
            tx.execute(
                "INSERT INTO idempotency_keys (codebook, key, seq, digest) VALUES ($1, $2, $3, $4)",
                &[&name, key, &seq, digest],
            )
            .await?;
        }
    }
    Ok(())
}

/// Stores `record` as its codebook's row (created if new).
pub(super) async fn put_record(
    tx: &Transaction<'_>,
    record: &CodebookRecord,
) -> std::result::Result<(), tokio_postgres::Error> {
    tx.execute(
        "INSERT INTO codebooks (name, record) VALUES ($1, $2::text::jsonb)
         ON CONFLICT (name) DO UPDATE SET record = EXCLUDED.record",
        &[&record.name, &record_text(record)],
    )
    .await?;
    Ok(())
}

fn record_text(record: &CodebookRecord) -> String {
    String::from_utf8(json(record)).expect("JSON is UTF-8")
}

/// Moves codebook `rec.name`'s row to the version after `rec.version` (a new codebook's row
/// is created, at version 0). None when the row is not at `rec.version` (another server
/// committed first, or created it first): the commit must not happen.
async fn advance(
    tx: &Transaction<'_>,
    rec: &CodebookRecord,
) -> std::result::Result<Option<Version>, tokio_postgres::Error> {
    let row = match rec.version {
        None => {
            tx.query_opt(
                "INSERT INTO codebooks (name, record) VALUES ($1, $2::text::jsonb)
                 ON CONFLICT (name) DO NOTHING RETURNING incarnation, version",
                &[&rec.name, &record_text(rec)],
            )
            .await?
        }
        Some(v) => {
            tx.query_opt(
                "UPDATE codebooks SET version = version + 1
                 WHERE name = $1 AND incarnation = $2 AND version = $3
                 RETURNING incarnation, version",
                &[&rec.name, &v.incarnation, &v.commits],
            )
            .await?
        }
    };
    Ok(row.map(|r| Version {
        incarnation: r.get(0),
        commits: r.get(1),
    }))
}

/// Versions whose removals are kept in `removed_entries` (a server further behind loads the
/// codebook whole); pruned every `PRUNE_EVERY` versions.
const KEEP_REMOVALS: i64 = 1000;
const PRUNE_EVERY: i64 = 100;

/// Logs the seqs `change` removes under `version`, and prunes the log now and then.
async fn log_removals(
    tx: &Transaction<'_>,
    name: &str,
    version: Version,
    change: &Change,
) -> std::result::Result<(), tokio_postgres::Error> {
    let removed: Vec<i64> = change.removed.iter().map(|r| r.0 as i64).collect();
    let sql = "INSERT INTO removed_entries (codebook, version, seq)
               SELECT $1, $2, unnest($3::bigint[])";
    query_unless(
        removed.is_empty(),
        tx,
        sql,
        &[&name, &version.commits, &removed],
    )
    .await?;
    if version.commits % PRUNE_EVERY == 0 && version.commits > KEEP_REMOVALS {
        let from = version.commits - KEEP_REMOVALS;
        tx.execute(
            "DELETE FROM removed_entries WHERE codebook = $1 AND version <= $2",
            &[&name, &from],
        )
        .await?;
        tx.execute(
            "UPDATE codebooks SET removals_from = $2 WHERE name = $1",
            &[&name, &from],
        )
        .await?;
    }
    Ok(())
}

impl Metadata for PgMetadata {
    fn codebooks(&self) -> Result<Vec<CodebookRecord>> {
        let rows = self.pg.run("reading the codebooks", |c| async move {
            let sql = format!("SELECT {RECORD} FROM codebooks ORDER BY name");
            c.query(&sql, &[]).await
        })?;
        rows.iter().map(record_of).collect()
    }

    fn codebook(&self, name: &str) -> Result<Option<CodebookRecord>> {
        let name = name.to_string();
        let row = self.pg.run("reading a codebook", move |c| async move {
            let sql = format!("SELECT {RECORD} FROM codebooks WHERE name = $1");
            c.query_opt(&sql, &[&name]).await
        })?;
        row.as_ref().map(record_of).transpose()
    }

    fn entries(&self, name: &str) -> Result<Vec<EntryRecord>> {
        let name = name.to_string();
        let rows = self.pg.run("reading the entries", move |c| async move {
            c.query(
                "SELECT record::text FROM entries WHERE codebook = $1 ORDER BY seq",
                &[&name],
            )
            .await
        })?;
        rows.iter()
            .map(|r| parse("entry record", r.get(0)))
            .collect()
    }

    fn fingerprints(&self, name: &str) -> Result<Vec<(u64, Vec<f32>)>> {
        let name = name.to_string();
        let rows = self
            .pg
            .run("reading the fingerprints", move |c| async move {
                c.query(
                    "SELECT seq, fingerprint FROM entries WHERE codebook = $1 ORDER BY seq",
                    &[&name],
                )
                .await
            })?;
        Ok(rows
            .iter()
            .map(|r| (r.get::<_, i64>(0) as u64, f32s_from_le(r.get(1))))
            .collect())
    }

    fn key_use(&self, name: &str, key: &str) -> Result<Option<KeyUse>> {
        let (name, key) = (name.to_string(), key.to_string());
        let row = self
            .pg
            .run("reading an idempotency key", move |c| async move {
                c.query_opt(
                    "SELECT seq, digest FROM idempotency_keys WHERE codebook = $1 AND key = $2",
                    &[&name, &key],
                )
                .await
            })?;
        Ok(row.map(|r| KeyUse {
            seq: r.get::<_, i64>(0) as u64,
            digest: r.get(1),
        }))
    }

    fn referenced(&self, id: &ChunkId) -> Result<bool> {
        let id = id.0.to_vec();
        let row = self
            .pg
            .run("reading a chunk's references", move |c| async move {
                c.query_opt("SELECT 1 FROM chunks WHERE id = $1 AND refs > 0", &[&id])
                    .await
            })?;
        Ok(row.is_some())
    }

    fn referenced_chunks(&self) -> Result<Vec<ChunkId>> {
        let rows = self
            .pg
            .run("listing the referenced chunks", |c| async move {
                c.query("SELECT id FROM chunks WHERE refs > 0", &[]).await
            })?;
        rows.iter().map(|r| chunk_id(r.get(0))).collect()
    }

    fn shared(&self) -> Option<&dyn crate::codebook::metadata::Shared> {
        Some(self)
    }

    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed> {
        let _one = self.one_at_a_time();
        let rec = record.clone();
        let grace_s = self.grace.as_secs_f64();
        let done = self
            .pg
            .run("committing a change", move |mut c| async move {
                let tx = c.transaction().await?;
                // The codebook's row first: it orders commits to one codebook, and a commit
                // computed on an older version stops here. Entries and references refer to
                // it; the record goes last, with its stored bytes. A refusal rolls back as
                // `tx` drops.
                let Some(version) = advance(&tx, &rec).await? else {
                    return Ok(Err(Refused::Stale));
                };
                write_entries(&tx, &rec.name, version.commits, &change).await?;
                log_removals(&tx, &rec.name, version, &change).await?;
                let counted = match count(&tx, &rec.name, &change.refs, grace_s).await? {
                    Ok(counted) => counted,
                    Err(u) => return Ok(Err(Refused::Uncounted(u))),
                };
                let mut rec = rec;
                rec.stored_bytes = (rec.stored_bytes as i64 + counted.stored_delta).max(0) as u64;
                rec.version = Some(version);
                tx.execute(
                    "UPDATE codebooks SET record = $2::text::jsonb WHERE name = $1",
                    &[&rec.name, &record_text(&rec)],
                )
                .await?;
                Ok(Ok(tx.commit().await.map(|()| (rec, counted))))
            })?;
        let (rec, counted) = done
            .map_err(|r| r.error(&record.name))?
            .map_err(|e| uncertain("a commit", e))?;
        *record = rec;
        Ok(Committed {
            new_bytes: counted.new_bytes,
            freed: counted.freed,
        })
    }

    fn delete_codebook(&self, name: &str) -> Result<Committed> {
        let _one = self.one_at_a_time();
        let name = name.to_string();
        let grace_s = self.grace.as_secs_f64();
        let freed = self
            .pg
            .run("deleting a codebook", move |mut c| async move {
                let tx = c.transaction().await?;
                let held = tx
                    .query(
                        "SELECT chunk, refs FROM codebook_chunks WHERE codebook = $1",
                        &[&name],
                    )
                    .await?;
                let mut deltas = RefDeltas::new();
                for row in &held {
                    let (id, refs): (Vec<u8>, i64) = (row.get(0), row.get(1));
                    if let Ok(id) = <[u8; 32]>::try_from(&id[..]) {
                        deltas.insert(ChunkId(id), (-refs, 0));
                    }
                }
                let Ok(counted) = count(&tx, &name, &deltas, grace_s).await? else {
                    return Ok(None);
                };
                tx.execute("DELETE FROM codebooks WHERE name = $1", &[&name])
                    .await?;
                Ok(Some(tx.commit().await.map(|()| counted.freed)))
            })?;
        let freed = freed
            .ok_or_else(unheld)?
            .map_err(|e| uncertain("a codebook's deletion", e))?;
        Ok(Committed {
            new_bytes: 0,
            freed,
        })
    }
}

/// The COMMIT of `what` failed: the connection may have gone after the server committed, so
/// whether it happened is unknown. (A failure before it rolls the transaction back.)
fn uncertain(what: &str, e: tokio_postgres::Error) -> Error {
    Error::CommitUncertain(format!(
        "PostgreSQL: {what} may or may not have been committed: {e}"
    ))
}

/// Why a commit was not made (and nothing changed).
enum Refused {
    Stale,
    Uncounted(Uncounted),
}

impl Refused {
    fn error(self, name: &str) -> Error {
        match self {
            Refused::Stale => Error::Stale(format!(
                "codebook `{name}` changed on another server since this one read it"
            )),
            Refused::Uncounted(Uncounted::Gone) => Error::ChunksUnavailable(
                "a chunk of this upload was deleted before its commit: the upload took longer than --chunk-grace-s, and its lease on the chunk ran out. Send it again".into(),
            ),
            Refused::Uncounted(Uncounted::Unheld) => unheld(),
        }
    }
}

/// A commit released a reference the metadata does not hold: a bug, and nothing was committed.
fn unheld() -> Error {
    Error::Internal("a commit released a chunk reference the metadata does not hold".into())
}
