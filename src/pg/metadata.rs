//! [`Metadata`] on the tables of `migrations/postgres/`: one transaction per commit.
//!
//! Reference counts change in SQL (`refs = refs + delta`), so commits that share chunks count
//! right without a lock of this process's: the row locks of the upserts order them. A count
//! that reaches 0 has its row deleted in the same commit, which reports the chunk as freed; a
//! count below 0 fails the commit (a check constraint), which then changes nothing.

use std::collections::HashMap;

use tokio_postgres::Transaction;

use super::Pg;
use crate::codebook::metadata::{Change, Committed, KeyUse, Metadata, RefDeltas};
use crate::codebook::records::{f32s_from_le, f32s_to_le, json, CodebookRecord, EntryRecord};
use crate::codebook::{Error, Result};
use crate::store::ChunkId;

pub struct PgMetadata {
    pub(super) pg: Pg,
    /// One commit at a time from this server. Commits of different codebooks that share
    /// chunks would otherwise lock the same count rows in different orders, and PostgreSQL
    /// would abort one of them as a deadlock.
    commit_lock: std::sync::Mutex<()>,
}

impl PgMetadata {
    pub(super) fn new(pg: Pg) -> PgMetadata {
        PgMetadata {
            pg,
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
            c.query("SELECT id, refs, bytes FROM chunks", &[]).await
        })?;
        rows.iter()
            .map(|r| {
                let (refs, bytes): (i64, i64) = (r.get(1), r.get(2));
                Ok((chunk_id(r.get(0))?, refs as u64, bytes as u64))
            })
            .collect()
    }
}

fn parse<T: serde::de::DeserializeOwned>(what: &str, text: &str) -> Result<T> {
    crate::codebook::records::parse(what, text.as_bytes())
}

fn chunk_id(bytes: &[u8]) -> Result<ChunkId> {
    <[u8; 32]>::try_from(bytes)
        .map(ChunkId)
        .map_err(|_| Error::Internal("a chunk id in the metadata is not 32 bytes".into()))
}

/// The chunks of `deltas` whose count goes up (`up`) or down, as arrays for `unnest`: ids,
/// deltas, bytes.
fn columns(deltas: &RefDeltas, up: bool) -> (Vec<Vec<u8>>, Vec<i64>, Vec<i64>) {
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

/// Adds the references that go up (a row is created for a chunk's first) and takes away
/// those that go down (their rows must exist: a release of a chunk nothing holds is a bug,
/// as is a count below 0, which the check constraint refuses). Returns the rows as they are
/// now: (chunk, refs) and, for the global counts, bytes.
async fn add_global(tx: &Transaction<'_>, deltas: &RefDeltas) -> Rows {
    let (ids, ds, bs) = columns(deltas, true);
    let mut rows = query_unless(
        ids.is_empty(),
        tx,
        "INSERT INTO chunks (id, refs, bytes)
         SELECT * FROM unnest($1::bytea[], $2::bigint[], $3::bigint[])
         ON CONFLICT (id) DO UPDATE SET refs = chunks.refs + EXCLUDED.refs
         RETURNING id, refs, bytes",
        &[&ids, &ds, &bs],
    )
    .await?;
    let (ids, ds, _) = columns(deltas, false);
    let down = query_unless(
        ids.is_empty(),
        tx,
        "UPDATE chunks SET refs = chunks.refs + d.delta
         FROM unnest($1::bytea[], $2::bigint[]) AS d (id, delta)
         WHERE chunks.id = d.id
         RETURNING chunks.id, chunks.refs, chunks.bytes",
        &[&ids, &ds],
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

/// Applies `deltas` to the global counts and to `name`'s, deletes the rows that reached 0.
/// None when a release named a chunk without a row (nothing may then be committed).
async fn count(
    tx: &Transaction<'_>,
    name: &str,
    deltas: &RefDeltas,
) -> std::result::Result<Option<Counted>, tokio_postgres::Error> {
    let delta: HashMap<Vec<u8>, i64> = deltas
        .iter()
        .filter(|(_, d)| d.0 != 0)
        .map(|(id, d)| (id.0.to_vec(), d.0))
        .collect();
    let global = add_global(tx, deltas).await?;
    let mine = add_codebook(tx, name, deltas).await?;
    if global.len() != delta.len() || mine.len() != delta.len() {
        return Ok(None);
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
    let sql = "DELETE FROM chunks WHERE id = ANY($1) AND refs = 0";
    query_unless(gone.is_empty(), tx, sql, &[&gone]).await?;
    counted.freed = gone
        .iter()
        .filter_map(|id| <[u8; 32]>::try_from(&id[..]).ok().map(ChunkId))
        .collect();
    Ok(Some(counted))
}

/// Writes `change`'s entries and keys for codebook `name`: the removed first, so a key an
/// evicted entry held may name the new one.
pub(super) async fn write_entries(
    tx: &Transaction<'_>,
    name: &str,
    change: &Change,
) -> std::result::Result<(), tokio_postgres::Error> {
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

/// Stores `record` as its codebook's row (created if new), counting one more version.
pub(super) async fn put_record(
    tx: &Transaction<'_>,
    record: &CodebookRecord,
) -> std::result::Result<(), tokio_postgres::Error> {
    let text = String::from_utf8(json(record)).expect("JSON is UTF-8");
    tx.execute(
        "INSERT INTO codebooks (name, record) VALUES ($1, $2::text::jsonb)
         ON CONFLICT (name) DO UPDATE SET record = EXCLUDED.record, version = codebooks.version + 1",
        &[&record.name, &text],
    )
    .await?;
    Ok(())
}

impl Metadata for PgMetadata {
    fn codebooks(&self) -> Result<Vec<CodebookRecord>> {
        let rows = self.pg.run("reading the codebooks", |c| async move {
            c.query("SELECT record::text FROM codebooks ORDER BY name", &[])
                .await
        })?;
        rows.iter()
            .map(|r| parse("codebook record", r.get(0)))
            .collect()
    }

    fn codebook(&self, name: &str) -> Result<Option<CodebookRecord>> {
        let name = name.to_string();
        let row = self.pg.run("reading a codebook", move |c| async move {
            c.query_opt(
                "SELECT record::text FROM codebooks WHERE name = $1",
                &[&name],
            )
            .await
        })?;
        row.map(|r| parse("codebook record", r.get(0))).transpose()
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
                c.query_opt("SELECT 1 FROM chunks WHERE id = $1", &[&id])
                    .await
            })?;
        Ok(row.is_some())
    }

    fn referenced_chunks(&self) -> Result<Vec<ChunkId>> {
        let rows = self
            .pg
            .run("listing the referenced chunks", |c| async move {
                c.query("SELECT id FROM chunks", &[]).await
            })?;
        rows.iter().map(|r| chunk_id(r.get(0))).collect()
    }

    fn commit(&self, record: &mut CodebookRecord, change: Change) -> Result<Committed> {
        let _one = self.one_at_a_time();
        let rec = record.clone();
        let done = self
            .pg
            .run("committing a change", move |mut c| async move {
                let tx = c.transaction().await?;
                // Entries and references refer to the codebook's row, which its creation (a
                // commit with no other change) wrote; the record goes last, with its stored bytes.
                write_entries(&tx, &rec.name, &change).await?;
                let Some(counted) = count(&tx, &rec.name, &change.refs).await? else {
                    return Ok(None); // rolled back as `tx` drops
                };
                let mut rec = rec;
                rec.stored_bytes = (rec.stored_bytes as i64 + counted.stored_delta).max(0) as u64;
                put_record(&tx, &rec).await?;
                Ok(Some(tx.commit().await.map(|()| (rec, counted))))
            })?;
        let (rec, counted) = done
            .ok_or_else(unheld)?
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
                let Some(counted) = count(&tx, &name, &deltas).await? else {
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

/// A commit released a reference the metadata does not hold: a bug, and nothing was committed.
fn unheld() -> Error {
    Error::Internal("a commit released a chunk reference the metadata does not hold".into())
}
