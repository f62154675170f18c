//! `codemerge move --metadata postgres://...`: an embedded data directory's index into an
//! empty PostgreSQL database. Run with the server stopped (the index is opened exclusively).
//!
//! Every codebook's record, entries, fingerprints, idempotency keys and reference counts are
//! read from the index and written in one transaction, then read back from the database and
//! compared with what the index holds, record for record and count for count. Only then is the
//! index marked as moved (`meta/metadata-moved`), after which a server refuses to serve it: the
//! database is the metadata from then on. An interrupted move leaves the index as it was and
//! the database empty, so it can be run again. The chunks stay where the index says they are
//! (`meta/chunks`); move them first (`--chunks`) to serve from a bucket.

use std::sync::Arc;

use super::metadata::{put_record, write_entries};
use super::PgMetadata;
use crate::codebook::metadata::{Added, Change, KvMetadata, Metadata};
use crate::codebook::records::{CodebookRecord, RefCount};
use crate::codebook::{Error, Result};
use crate::store::{self, ChunkId, Index};

/// What a move of the metadata carried.
pub struct MovedMetadata {
    pub codebooks: usize,
    pub entries: usize,
}

/// One codebook as the move carries it: its record, its entries with their fingerprints and
/// key digests, and the references it holds.
struct Book {
    record: CodebookRecord,
    change: Change,
    refs: Vec<(ChunkId, u64)>,
}

fn book(kv: &KvMetadata, record: CodebookRecord) -> Result<Book> {
    let name = record.name.clone();
    let fingerprints = kv.fingerprints(&name)?;
    let entries = kv.entries(&name)?;
    if fingerprints.len() != entries.len() {
        return Err(Error::Internal(format!(
            "codebook `{name}`: {} entries but {} fingerprints",
            entries.len(),
            fingerprints.len()
        )));
    }
    let mut change = Change::default();
    for (entry, (seq, fingerprint)) in entries.into_iter().zip(fingerprints) {
        if seq != entry.seq {
            return Err(Error::Internal(format!(
                "codebook `{name}`: entry {} has no fingerprint",
                entry.seq
            )));
        }
        let digest = match &entry.key {
            Some(key) => kv.key_use(&name, key)?.map(|k| k.digest),
            None => None,
        };
        change.added.push(Added {
            entry,
            fingerprint,
            digest,
        });
    }
    let refs = kv.references(&name)?;
    Ok(Book {
        record,
        change,
        refs,
    })
}

/// Moves `index` (opened with `store::open_index`) into the database at `url`.
pub fn move_in(index: &Arc<dyn Index>, url: &str) -> Result<MovedMetadata> {
    if store::migrate::moving_to(index.as_ref())?.is_some() {
        return Err(Error::InvalidConfig(
            "a move of the chunks did not finish: run it again (--chunks) first".into(),
        ));
    }
    let kv = KvMetadata::new(index.clone());
    let chunks_at = store::migrate::chunk_location(index.as_ref())?;
    let books = kv
        .codebooks()?
        .into_iter()
        .map(|r| book(&kv, r))
        .collect::<Result<Vec<_>>>()?;
    let counts = kv.chunk_counts()?;
    let pg = super::open_empty(url, &chunks_at)?;
    let moved = MovedMetadata {
        codebooks: books.len(),
        entries: books.iter().map(|b| b.change.added.len()).sum(),
    };
    import(&pg, books, counts.clone())?;
    verify(&kv, &pg, &counts)?;
    store::migrate::mark_metadata_moved(index.as_ref(), url)?;
    Ok(moved)
}

/// Writes `books` and the chunk counts into the database, which must hold no codebook.
fn import(pg: &PgMetadata, books: Vec<Book>, counts: Vec<(ChunkId, RefCount)>) -> Result<()> {
    let found = pg.pg.run("importing the metadata", move |mut c| async move {
        let tx = c.transaction().await?;
        let n: i64 = tx.query_one("SELECT count(*) FROM codebooks", &[]).await?.get(0);
        if n > 0 {
            return Ok(n);
        }
        let ids: Vec<Vec<u8>> = counts.iter().map(|(id, _)| id.0.to_vec()).collect();
        let refs: Vec<i64> = counts.iter().map(|(_, rc)| rc.count as i64).collect();
        let bytes: Vec<i64> = counts.iter().map(|(_, rc)| rc.bytes as i64).collect();
        tx.execute(
            "INSERT INTO chunks (id, refs, bytes) SELECT * FROM unnest($1::bytea[], $2::bigint[], $3::bigint[])",
            &[&ids, &refs, &bytes],
        )
        .await?;
        for b in &books {
            put_record(&tx, &b.record).await?;
            // A new codebook's row is at version 0, and nothing it holds has changed since.
            write_entries(&tx, &b.record.name, 0, &b.change).await?;
            let ids: Vec<Vec<u8>> = b.refs.iter().map(|(id, _)| id.0.to_vec()).collect();
            let refs: Vec<i64> = b.refs.iter().map(|(_, n)| *n as i64).collect();
            tx.execute(
                "INSERT INTO codebook_chunks (codebook, chunk, refs) SELECT $1, * FROM unnest($2::bytea[], $3::bigint[])",
                &[&b.record.name, &ids, &refs],
            )
            .await?;
        }
        tx.commit().await?;
        Ok(0)
    })?;
    if found > 0 {
        return Err(Error::InvalidConfig(format!(
            "the database already holds {found} codebooks; move into an empty one"
        )));
    }
    Ok(())
}

/// Reads everything back from the database and compares it with the index.
fn verify(kv: &KvMetadata, pg: &PgMetadata, counts: &[(ChunkId, RefCount)]) -> Result<()> {
    let differs =
        |what: &str| Error::Internal(format!("the moved metadata differs from the index: {what}"));
    let json = |r: &CodebookRecord| serde_json::to_value(r).ok();
    let (mine, theirs) = (kv.codebooks()?, pg.codebooks()?);
    if mine.iter().map(json).collect::<Vec<_>>() != theirs.iter().map(json).collect::<Vec<_>>() {
        return Err(differs("codebook records"));
    }
    for r in &mine {
        let name = &r.name;
        let entries = |m: &dyn Metadata| -> Result<Vec<Option<serde_json::Value>>> {
            Ok(m.entries(name)?
                .iter()
                .map(|e| serde_json::to_value(e).ok())
                .collect())
        };
        if entries(kv)? != entries(pg)? {
            return Err(differs(&format!("the entries of `{name}`")));
        }
        let bits = |v: Vec<(u64, Vec<f32>)>| -> Vec<(u64, Vec<u32>)> {
            v.into_iter()
                .map(|(s, f)| (s, f.iter().map(|x| x.to_bits()).collect()))
                .collect()
        };
        if bits(kv.fingerprints(name)?) != bits(pg.fingerprints(name)?) {
            return Err(differs(&format!("the fingerprints of `{name}`")));
        }
        for key in kv.entries(name)?.iter().filter_map(|e| e.key.as_ref()) {
            let use_of =
                |m: &dyn Metadata| m.key_use(name, key).map(|k| k.map(|k| (k.seq, k.digest)));
            if use_of(kv)? != use_of(pg)? {
                return Err(differs(&format!("idempotency key `{key}` of `{name}`")));
            }
        }
        let mut a = kv.references(name)?;
        let mut b = pg.references(name)?;
        a.sort();
        b.sort();
        if a != b {
            return Err(differs(&format!("the references of `{name}`")));
        }
    }
    let mut want: Vec<(ChunkId, u64, u64)> = counts
        .iter()
        .map(|(id, rc)| (*id, rc.count, rc.bytes))
        .collect();
    let mut got = pg.chunk_counts()?;
    want.sort();
    got.sort();
    if want != got {
        return Err(differs("the chunk reference counts"));
    }
    Ok(())
}
