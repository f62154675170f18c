//! The metadata in PostgreSQL (`--metadata postgres://USER@HOST:PORT/DB`): the records of
//! `codebook::records` as tables (`migrations/postgres/`), every change one transaction
//! (`metadata.rs`), reference counts updated in SQL so that concurrent commits never lose one.
//!
//! - Connections: `tokio-postgres` on a small runtime of its own (`store::runtime`), a pool
//!   that keeps idle connections and opens new ones on demand; a closed connection is dropped
//!   and the next request connects again, so service resumes by itself when the server is
//!   back. An unreachable server, or one shutting down or refusing connections, is
//!   `Error::MetadataUnavailable` (503 `metadata_unavailable`); any other database error is a
//!   bug here (500).
//! - At open: the migrations are applied (`migrate.rs`) and the chunk location is checked as
//!   for an index (`meta` row `chunks`).
//! - Several servers (replicas) may share one database when the chunks are in a bucket: each
//!   keeps its codebooks in memory as caches of a version and catches up before it answers
//!   (`replica.rs`), commits to one codebook apply in one order (`metadata.rs`), and chunks
//!   outlive their last reference by a grace period, with leases for uploads (`leases.rs`).
//!   With chunks in a server's own files the database is that server's alone: it takes a
//!   session advisory lock, so a second server on the database refuses to start.
//!
//! This module may use `codebook` (its records and the `Metadata` trait it implements) and
//! `store` (the runtime); nothing below it knows it exists.

mod import;
mod leases;
mod metadata;
mod migrate;
mod replica;

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio_postgres::{Client, NoTls};

use crate::codebook::{Error, Result};
use crate::store::runtime::Runtime;

pub use import::{move_in, MovedMetadata};
pub use metadata::PgMetadata;

/// The advisory lock key of "a codebook server uses this database" (ASCII "cmrg").
const SERVER_LOCK: i64 = 0x636d_7267;

/// The pool's state, shared with the connections it lends.
struct Inner {
    config: tokio_postgres::Config,
    idle: Mutex<Vec<(Client, Prepared)>>,
}

/// Statements a connection has prepared, by their SQL.
type Prepared = std::collections::HashMap<&'static str, tokio_postgres::Statement>;

/// A connection lent by the pool; back to it when dropped, unless it closed.
pub(crate) struct Conn {
    client: Option<Client>,
    prepared: Prepared,
    inner: Arc<Inner>,
}

impl Conn {
    /// Runs `sql` as a statement this connection prepares once: for the queries of every
    /// request (a version check), which then cost one round trip, not two, and no planning.
    pub(crate) async fn query_prepared(
        &mut self,
        sql: &'static str,
        params: &[&(dyn tokio_postgres::types::ToSql + Sync)],
    ) -> std::result::Result<Vec<tokio_postgres::Row>, tokio_postgres::Error> {
        let statement = match self.prepared.get(sql) {
            Some(s) => s.clone(),
            None => {
                let s = self.prepare(sql).await?;
                self.prepared.insert(sql, s.clone());
                s
            }
        };
        self.query(&statement, params).await
    }
}

impl std::ops::Deref for Conn {
    type Target = Client;
    fn deref(&self) -> &Client {
        self.client.as_ref().expect("lent until drop")
    }
}

impl std::ops::DerefMut for Conn {
    fn deref_mut(&mut self) -> &mut Client {
        self.client.as_mut().expect("lent until drop")
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        if let Some(c) = self.client.take().filter(|c| !c.is_closed()) {
            let prepared = std::mem::take(&mut self.prepared);
            self.inner
                .idle
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push((c, prepared));
        }
    }
}

impl Inner {
    async fn conn(self: Arc<Self>) -> std::result::Result<Conn, tokio_postgres::Error> {
        let idle = {
            let mut idle = self.idle.lock().unwrap_or_else(|p| p.into_inner());
            idle.retain(|(c, _)| !c.is_closed());
            idle.pop()
        };
        let (client, prepared) = match idle {
            Some(found) => found,
            None => {
                let (client, connection) = self.config.connect(NoTls).await?;
                tokio::spawn(async move {
                    let _ = connection.await;
                });
                (client, Prepared::new())
            }
        };
        Ok(Conn {
            client: Some(client),
            prepared,
            inner: self,
        })
    }
}

/// A pool of connections to one database, with the runtime they run on.
pub struct Pg {
    inner: Arc<Inner>,
    /// Where it points, for messages (the URL without a password).
    url: String,
    rt: Runtime,
    /// The connection holding [`SERVER_LOCK`], kept for the server's life.
    lock: Mutex<Option<Conn>>,
}

impl Pg {
    /// A pool for `url` (`postgres://USER[:PASSWORD]@HOST:PORT/DB`; `PGPASSWORD` is read when
    /// the URL has no password).
    pub fn new(url: &str) -> Result<Pg> {
        let mut config: tokio_postgres::Config = url.parse().map_err(|e| {
            Error::InvalidConfig(format!(
                "--metadata {url:?} is not a PostgreSQL URL (postgres://USER@HOST:PORT/DB): {e}"
            ))
        })?;
        if config.get_password().is_none() {
            if let Ok(p) = std::env::var("PGPASSWORD") {
                config.password(p);
            }
        }
        // A statement that hangs (a half-open connection, a lock held elsewhere) fails instead
        // of holding a codebook's writer for good; keepalives find dead connections.
        config
            .connect_timeout(Duration::from_secs(2))
            .keepalives_idle(Duration::from_secs(10))
            .options("-c statement_timeout=30000")
            .application_name("codemerge");
        let rt = Runtime::new("postgres", 2)
            .map_err(|e| Error::Internal(format!("starting the PostgreSQL runtime: {e}")))?;
        Ok(Pg {
            inner: Arc::new(Inner {
                config,
                idle: Mutex::new(Vec::new()),
            }),
            url: redact(url),
            rt,
            lock: Mutex::new(None),
        })
    }

    /// Runs `f` with a connection of the pool and waits for it; `what` names the step in errors.
    pub(crate) fn run<T, F, Fut>(&self, what: &str, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(Conn) -> Fut + Send + 'static,
        Fut: Future<Output = std::result::Result<T, tokio_postgres::Error>> + Send + 'static,
    {
        let inner = self.inner.clone();
        let done = self.rt.run(async move { f(inner.conn().await?).await });
        done.map_err(|e| self.error(what, e))
    }

    /// An unreachable or unavailable server is `MetadataUnavailable`: a connection that could
    /// not be made or was lost (an I/O error, a closed connection), SQLSTATE classes 08, 53 and
    /// 57 (connection exception, insufficient resources, operator intervention such as a
    /// shutdown or a statement timeout) and 40 (a serialization failure or deadlock: retry).
    /// Anything else (a constraint, a type the code got wrong) is a bug of this code's.
    fn error(&self, what: &str, e: tokio_postgres::Error) -> Error {
        let text = match e.as_db_error() {
            Some(d) => format!("{what}: {}", d.message()),
            None => format!("{what}: {e}"),
        };
        let lost = e.is_closed()
            || std::error::Error::source(&e).is_some_and(|s| s.is::<std::io::Error>())
            || e.to_string().contains("timeout");
        let unavailable = match e.as_db_error() {
            Some(d) => ["08", "53", "57", "40"].contains(&&d.code().code()[..2]),
            None => lost,
        };
        let text = format!("PostgreSQL at {}: {text}", self.url);
        if unavailable {
            Error::MetadataUnavailable(text)
        } else {
            Error::Internal(text)
        }
    }

    /// Takes the server lock, or says who holds it.
    fn lock_server(&self) -> Result<()> {
        let inner = self.inner.clone();
        let (conn, got) = self
            .rt
            .run(async move {
                let conn = inner.conn().await?;
                let row = conn
                    .query_one("SELECT pg_try_advisory_lock($1)", &[&SERVER_LOCK])
                    .await?;
                Ok::<_, tokio_postgres::Error>((conn, row.get::<_, bool>(0)))
            })
            .map_err(|e| self.error("taking the server lock", e))?;
        if !got {
            return Err(Error::InvalidConfig(format!(
                "another codemerge server uses the metadata at {}, and this one's chunks are its own files; servers that share a database keep their chunks in a bucket (--chunks s3://BUCKET/PREFIX)",
                self.url
            )));
        }
        // Kept out of the pool: the lock lives as long as this session.
        *self.lock.lock().unwrap_or_else(|p| p.into_inner()) = Some(conn);
        Ok(())
    }
}

/// `url` without its password.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let userinfo = &url[s + 3..at];
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{}{}@{}", &url[..s + 3], user, &url[at + 1..])
        }
        _ => url.to_string(),
    }
}

/// Opens the metadata at `url`: connects, applies pending migrations, checks that the chunks
/// are `chunks` (`files` or a bucket's URL; a new database only on an `empty` chunk store) and,
/// for chunks in files, takes the server lock. `grace`: how long chunks outlive their last
/// reference (see `leases.rs`).
pub fn open(
    url: &str,
    chunks: &str,
    empty: &dyn Fn() -> std::result::Result<bool, crate::store::StoreError>,
    grace: Duration,
    data_dir: &std::path::Path,
) -> Result<PgMetadata> {
    let pg = Pg::new(url)?;
    migrate::apply(&pg)?;
    migrate::check_chunk_location(&pg, chunks, empty)?;
    let alone = chunks == "files";
    if alone {
        pg.lock_server()?;
    }
    let metadata = PgMetadata::new(pg, grace, alone, holder_id(data_dir)?);
    metadata.drop_own_leases()?;
    Ok(metadata)
}

/// This server's id among those sharing the database: random, made once and kept in its
/// data directory (`server-id`), so a restart on the directory is the same server.
fn holder_id(data_dir: &std::path::Path) -> Result<String> {
    let path = data_dir.join("server-id");
    let io = |e: std::io::Error| Error::Internal(format!("{}: {e}", path.display()));
    match std::fs::read_to_string(&path) {
        Ok(id) if !id.trim().is_empty() => return Ok(id.trim().to_string()),
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(e)),
    }
    // Lost, it is made anew: the old one's leases then run out by their time.
    let id = format!("{:016x}", rand::random::<u64>());
    std::fs::create_dir_all(data_dir)
        .and_then(|()| std::fs::write(&path, &id))
        .map_err(io)?;
    Ok(id)
}

/// [`open`] for a move into the database, which must hold no codebook yet.
fn open_empty(url: &str, chunks: &str) -> Result<PgMetadata> {
    let pg = Pg::new(url)?;
    migrate::apply(&pg)?;
    let n = pg.run("counting the codebooks", |c| async move {
        let row = c.query_one("SELECT count(*) FROM codebooks", &[]).await?;
        Ok(row.get::<_, i64>(0))
    })?;
    if n > 0 {
        return Err(Error::InvalidConfig(format!(
            "the database already holds {n} codebooks; move into an empty one"
        )));
    }
    // The chunks it will reference are there already: they were moved with this index.
    migrate::check_chunk_location(&pg, chunks, &|| Ok(true))?;
    pg.lock_server()?;
    Ok(PgMetadata::new(pg, Duration::ZERO, true, "move".into()))
}

#[cfg(test)]
mod tests {
    #[test]
    fn passwords_stay_out_of_messages() {
        assert_eq!(
            super::redact("postgres://cm:s3cret@db:5432/fleet"),
            "postgres://cm@db:5432/fleet"
        );
        assert_eq!(
            super::redact("postgres://cm@db:5432/fleet"),
            "postgres://cm@db:5432/fleet"
        );
    }
}
