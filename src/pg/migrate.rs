//! The schema's versions: `migrations/postgres/NNNN-*.sql`, applied in order at start with a
//! row each in `schema_migrations`, all pending ones in one transaction (PostgreSQL's DDL is
//! transactional), so an interrupted upgrade leaves the previous version whole. Servers
//! starting at once take turns on an advisory lock; a database of a newer version than this
//! build knows is refused.

use super::Pg;
use crate::codebook::{Error, Result};
use crate::store::StoreError;

/// (version, file, SQL), in order.
const MIGRATIONS: &[(i32, &str, &str)] = &[
    (
        1,
        "0001-initial.sql",
        include_str!("../../migrations/postgres/0001-initial.sql"),
    ),
    (
        2,
        "0002-replicas.sql",
        include_str!("../../migrations/postgres/0002-replicas.sql"),
    ),
    (
        3,
        "0003-pins.sql",
        include_str!("../../migrations/postgres/0003-pins.sql"),
    ),
];

/// The advisory lock key of "migrating" (ASCII "cmmi").
const MIGRATE_LOCK: i64 = 0x636d_6d69;

pub(super) fn apply(pg: &Pg) -> Result<()> {
    let newest = MIGRATIONS.last().map_or(0, |m| m.0);
    let found = pg.run("applying the schema migrations", move |mut c| async move {
        let tx = c.transaction().await?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATE_LOCK])
            .await?;
        tx.batch_execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations (
                 version    integer PRIMARY KEY,
                 name       text NOT NULL,
                 applied_at timestamptz NOT NULL DEFAULT now())",
        )
        .await?;
        let found: Option<i32> = tx
            .query_one("SELECT max(version) FROM schema_migrations", &[])
            .await?
            .get(0);
        let found = found.unwrap_or(0);
        for &(version, name, sql) in MIGRATIONS.iter().filter(|m| m.0 > found) {
            tx.batch_execute(sql).await?;
            tx.execute(
                "INSERT INTO schema_migrations (version, name) VALUES ($1, $2)",
                &[&version, &name],
            )
            .await?;
        }
        tx.commit().await?;
        Ok(found)
    })?;
    if found > newest {
        return Err(Error::InvalidConfig(format!(
            "the metadata's schema is version {found}, this build knows up to {newest}: upgrade codemerge"
        )));
    }
    Ok(())
}

/// As `store::migrate::check_chunk_location`, in the `meta` table: records `given` in a new
/// database, refuses one whose chunks are elsewhere, and a new one on a chunk store that is
/// not `empty`.
pub(super) fn check_chunk_location(
    pg: &Pg,
    given: &str,
    empty: &dyn Fn() -> std::result::Result<bool, StoreError>,
) -> Result<()> {
    let recorded = pg.run("checking where the chunks are", |c| async move {
        let row = c
            .query_opt("SELECT value FROM meta WHERE key = 'chunks'", &[])
            .await?;
        Ok(row.map(|r| r.get::<_, String>(0)))
    })?;
    if recorded.is_none() && !empty()? {
        return Err(StoreError::Foreign(given.to_string()).into());
    }
    let want = given.to_string();
    let found = pg.run("recording where the chunks are", move |c| async move {
        c.execute(
            "INSERT INTO meta (key, value) VALUES ('chunks', $1) ON CONFLICT (key) DO NOTHING",
            &[&want],
        )
        .await?;
        let row = c
            .query_one("SELECT value FROM meta WHERE key = 'chunks'", &[])
            .await?;
        Ok(row.get::<_, String>(0))
    })?;
    if found != given {
        return Err(crate::store::migrate::wrong_location(found, given).into());
    }
    Ok(())
}
