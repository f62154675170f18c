//! A server with its metadata in PostgreSQL (`--metadata`, a real cluster per test) and its
//! chunks on S3: it answers what the embedded server answers, byte for byte, with the same
//! stored bytes; the tables hold exactly what it stores (the chunks table is the set of stored
//! objects, every count is the number of holders); PostgreSQL stopped is 503
//! `metadata_unavailable`, and service resumes by itself; the
//! schema is created from an empty database and upgraded from version 1, a newer one is
//! refused, and so is a second server on a database whose chunks are its files.

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::common::life::{checkpoint, life, twins};
use crate::common::pg::{sql, sql_batch, PgServer};
use crate::common::*;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The codebook's stats but its last upload time (the twins' uploads are seconds apart).
async fn stats(c: &reqwest::Client, s: &Server) -> Value {
    let mut stats = get_json(c, s, "/v1/codebooks/car").await.1["stats"].clone();
    let at = stats.as_object_mut().unwrap().remove("last_upload_at");
    assert!(at.is_some_and(|t| t.is_string()), "an upload time");
    stats
}

#[tokio::test]
async fn a_server_on_postgres_and_s3_answers_what_the_embedded_one_does() {
    let c = client();
    let fleet = Engine::pg_s3();
    let t = twins(&c, &fleet).await;
    let (embedded, pg_dir, on_pg) = (&t.embedded, &t.other_dir, t.other);
    assert_eq!(stats(&c, &on_pg).await, stats(&c, embedded).await);
    assert!(
        !pg_dir.path().join("index").exists(),
        "no index beside the database"
    );

    let Engine::PgS3(pg, _) = &fleet else {
        unreachable!()
    };
    // The chunks table is the set of stored objects; each count is the number of holders.
    let rows = sql(pg, "SELECT id, refs FROM chunks ORDER BY id").await;
    let ids: Vec<String> = rows.iter().map(|r| hex(r.get(0))).collect();
    let stored: Vec<String> = fleet
        .chunk_files(pg_dir.path())
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(ids, stored);
    let mine = sql(
        pg,
        "SELECT chunk, refs FROM codebook_chunks WHERE codebook = 'car'",
    )
    .await;
    let global: BTreeMap<String, i64> = rows.iter().map(|r| (hex(r.get(0)), r.get(1))).collect();
    assert_eq!(mine.len(), global.len(), "one codebook holds every chunk");
    for r in &mine {
        assert_eq!(global[&hex(r.get(0))], r.get::<_, i64>(1));
    }
    // The base and three entries (one of four deleted) share the frozen tensor's chunk.
    let frozen: Vec<u8> = (0..3000)
        .flat_map(|j| (j as f32 * 0.25).to_le_bytes())
        .collect();
    assert_eq!(global[&blake3::hash(&frozen).to_hex().to_string()], 4);
    let entries = sql(pg, "SELECT seq FROM entries ORDER BY seq").await;
    let seqs: Vec<i64> = entries.iter().map(|r| r.get(0)).collect();
    assert_eq!(seqs, [1, 3, 4]);

    // A restart on an empty data directory serves the same from the database and the bucket.
    let data_dir = on_pg.data_dir.clone();
    on_pg.kill9();
    std::fs::remove_dir_all(&data_dir).unwrap();
    let again = fleet.start(&data_dir);
    let merged = merge_bytes(&c, &again, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    let merged_files = merge_bytes(&c, embedded, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    assert!(merged == merged_files);
    let (_, lev) = get_json(&c, &again, "/v1/codebooks/car/leverage").await;
    let (_, lev_files) = get_json(&c, embedded, "/v1/codebooks/car/leverage").await;
    assert_eq!(lev["scores"], lev_files["scores"]);

    let r = c
        .delete(again.url("/v1/codebooks/car"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    for table in [
        "codebooks",
        "entries",
        "idempotency_keys",
        "chunks",
        "codebook_chunks",
    ] {
        let n: i64 = sql(pg, &format!("SELECT count(*) FROM {table}")).await[0].get(0);
        assert_eq!(n, 0, "{table} is empty after the delete");
    }
    assert!(fleet.chunk_files(&data_dir).is_empty());
}

#[tokio::test]
async fn with_postgres_down_requests_are_503_and_it_recovers() {
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let mut fleet = Engine::pg_s3();
    let s = fleet.start(dir.path());
    create(&c, &s, "car", json!({"fingerprint_dim": 3, "lambda": 0.5})).await;
    for (i, fp) in FP.iter().enumerate().take(3) {
        assert_eq!(
            upload(&c, &s, "car", entry_form(fp, checkpoint(i))).await.0,
            201
        );
    }
    let Engine::PgS3(pg, _) = &mut fleet else {
        unreachable!()
    };
    pg.stop();

    let r = c
        .post(s.url("/v1/codebooks/car/entries"))
        .multipart(entry_form(&FP[3], checkpoint(3)))
        .send()
        .await
        .unwrap();
    assert_eq!(
        (
            r.status().as_u16(),
            r.headers()["retry-after"].to_str().unwrap()
        ),
        (503, "1")
    );
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "metadata_unavailable", "{body}");
    let r = c
        .put(s.url("/v1/codebooks/truck"))
        .json(&json!({"fingerprint_dim": 3}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    let r = c
        .delete(s.url("/v1/codebooks/car/entries/1"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    // Other servers may share the database, so without it a read cannot know its copy is
    // current: reads are 503 too, never an answer that may miss a write.
    for path in [
        "/v1/codebooks/car/leverage",
        "/v1/codebooks/car/entries",
        "/v1/codebooks",
    ] {
        let (st, body) = get_json(&c, &s, path).await;
        assert_eq!(
            (st, body["error"]["code"].as_str()),
            (503, Some("metadata_unavailable")),
            "{path}"
        );
    }

    pg.resume();
    let (st, body) = upload(&c, &s, "car", entry_form(&FP[3], checkpoint(3))).await;
    assert_eq!((st, body["seq"].clone()), (201, json!(4)), "{body}");
    let r = c
        .delete(s.url("/v1/codebooks/car/entries/1"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (_, list) = get_json(&c, &s, "/v1/codebooks/car/entries").await;
    let seqs = seqs_of(&list["entries"]);
    assert_eq!(seqs, [2, 3, 4], "nothing the outage refused was stored");
    let rows = sql(pg, "SELECT seq FROM entries ORDER BY seq").await;
    assert_eq!(
        rows.iter().map(|r| r.get::<_, i64>(0)).collect::<Vec<_>>(),
        [2, 3, 4]
    );
}

/// `serve` on `pg` with `args`: it must refuse to start; returns what it printed.
fn refused(pg: &PgServer, dir: &std::path::Path, args: &[&str], env: &[(&str, String)]) -> String {
    let url = pg.url();
    let with: Vec<&str> = ["--metadata", url.as_str()]
        .into_iter()
        .chain(args.iter().copied())
        .collect();
    refused_to_serve(dir, &with, env)
}

#[tokio::test]
async fn the_schema_is_made_once_and_a_database_opens_for_one_server_on_its_own_chunks() {
    let c = client();
    let pg = PgServer::start();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_with(dir.path(), &["--metadata", &pg.url()]);
    create(&c, &s, "car", json!({"fingerprint_dim": 3})).await;
    let versions = sql(
        &pg,
        "SELECT version, name FROM schema_migrations ORDER BY version",
    )
    .await;
    let versions: Vec<(i32, &str)> = versions.iter().map(|r| (r.get(0), r.get(1))).collect();
    assert_eq!(
        versions,
        [
            (1, "0001-initial.sql"),
            (2, "0002-replicas.sql"),
            (3, "0003-pins.sql")
        ]
    );

    let other = tempfile::tempdir().unwrap();
    let msg = refused(&pg, other.path(), &[], &[]);
    assert!(
        msg.contains("another codemerge server uses the metadata"),
        "{msg}"
    );
    s.stop();

    // Its chunks are files: a start on a bucket is refused.
    let s3 = crate::common::s3::S3Server::start();
    let msg = refused(
        &pg,
        dir.path(),
        &["--chunks", "s3://codemerge-test/x"],
        &s3.env(),
    );
    assert!(msg.contains("start without --chunks"), "{msg}");
    // A restart applies nothing twice and finds what was there.
    let s = Server::start_with(dir.path(), &["--metadata", &pg.url()]);
    assert_eq!(get_json(&c, &s, "/v1/codebooks/car").await.0, 200);
    assert_eq!(
        sql(&pg, "SELECT version FROM schema_migrations")
            .await
            .len(),
        3
    );
    s.stop();

    // A schema from a newer release is refused, not guessed at.
    sql(
        &pg,
        "INSERT INTO schema_migrations (version, name) VALUES (99, 'future.sql')",
    )
    .await;
    let msg = refused(&pg, dir.path(), &[], &[]);
    assert!(msg.contains("version 99"), "{msg}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_codemerge"))
        .args(["serve", "--metadata", "mysql://x", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && msg.contains("not a PostgreSQL URL"),
        "{msg}"
    );
}

#[tokio::test]
async fn move_takes_an_embedded_data_directory_into_postgres_and_s3() {
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    life(&c, &s).await;
    let keyed = || entry_form(&FP[4], checkpoint(9)).text("key", "job-7-step-9");
    let (st, first) = upload(&c, &s, "car", keyed()).await;
    assert_eq!(st, 201);
    let ask = json!({"k": 3, "method": "ties"});
    let merged = merge_bytes(&c, &s, "car", ask.clone()).await.1;
    let (_, lev) = get_json(&c, &s, "/v1/codebooks/car/leverage").await;
    let (_, listed) = get_json(&c, &s, "/v1/codebooks/car/entries").await;
    let before = stats(&c, &s).await;
    s.stop();

    let (pg, s3) = (PgServer::start(), crate::common::s3::S3Server::start());
    let (to_pg, to_s3) = (
        pg.url(),
        format!("s3://{}/moved", crate::common::s3::BUCKET),
    );
    let (ok, text) = run_move(
        dir.path(),
        &["--chunks", &to_s3, "--metadata", &to_pg],
        &s3.env(),
    );
    assert!(ok, "{text}");
    assert!(text.contains("moved 1 codebooks (4 entries)"), "{text}");
    // The index is a record of the move now: served alone, or moved again, it refuses.
    let msg = refused_to_serve(dir.path(), &["--chunks", &to_s3], &s3.env());
    assert!(
        msg.contains(&format!("metadata was moved to {to_pg}")),
        "{msg}"
    );
    let (ok, text) = run_move(dir.path(), &["--metadata", &to_pg], &[]);
    assert!(!ok && text.contains("was moved"), "{text}");

    // A server on an empty data directory answers what the embedded one did.
    let fresh = tempfile::tempdir().unwrap();
    let on_pg = Server::start_env(
        fresh.path(),
        &["--metadata", &to_pg, "--chunks", &to_s3],
        &s3.env(),
    );
    assert_eq!(stats(&c, &on_pg).await, before);
    assert_eq!(
        get_json(&c, &on_pg, "/v1/codebooks/car/entries").await.1,
        listed
    );
    assert_eq!(
        get_json(&c, &on_pg, "/v1/codebooks/car/leverage").await.1["scores"],
        lev["scores"]
    );
    assert!(merge_bytes(&c, &on_pg, "car", ask).await.1 == merged);
    for seq in [1, 3, 4] {
        let got = get_bytes(
            &c,
            &on_pg,
            &format!("/v1/codebooks/car/entries/{seq}/checkpoint"),
        )
        .await;
        assert!(got == checkpoint(seq as usize - 1), "entry {seq}");
    }
    // The idempotency key came along; seqs go on where they were.
    let (st, again) = upload(&c, &on_pg, "car", keyed()).await;
    assert_eq!((st, again["seq"].clone()), (200, first["seq"].clone()));
    let (st, next) = upload(&c, &on_pg, "car", entry_form(&FP[0], checkpoint(8))).await;
    assert_eq!((st, next["seq"].clone()), (201, json!(6)));
    on_pg.stop();

    // Another directory into the same database: refused, the database unchanged.
    let other = tempfile::tempdir().unwrap();
    let o = Server::start(other.path());
    create(&c, &o, "bus", json!({"fingerprint_dim": 3})).await;
    o.stop();
    let (ok, text) = run_move(other.path(), &["--metadata", &to_pg], &[]);
    assert!(!ok && text.contains("already holds 1 codebooks"), "{text}");
    let n: i64 = sql(&pg, "SELECT count(*) FROM codebooks").await[0].get(0);
    assert_eq!(n, 1);
}

/// What migrations 0003 and 0002 added, taken away again: the database as version 1 left it
/// (rows of chunks at 0 references did not exist then).
const BACK_TO_VERSION_1: &str = "
    ALTER TABLE entries DROP COLUMN changed_at;
    DELETE FROM schema_migrations WHERE version = 3;
    DROP TABLE chunk_leases;
    DROP TABLE removed_entries;
    DELETE FROM chunks WHERE refs = 0;
    ALTER TABLE chunks DROP COLUMN keep_until, DROP COLUMN deleting_since;
    ALTER TABLE codebooks DROP COLUMN incarnation, DROP COLUMN removals_from;
    DELETE FROM schema_migrations WHERE version = 2;";

/// A database of version 1 with codebooks in it is upgraded at start: the server answers what
/// it answered before, and changes it as it would a new one (evictions, deletes, creates).
#[tokio::test]
async fn a_database_of_version_1_is_upgraded_and_serves_what_it_held() {
    let c = client();
    let fleet = Engine::pg_s3();
    let dir = tempfile::tempdir().unwrap();
    let s = fleet.start(dir.path());
    let answers = life(&c, &s).await;
    let before = (
        get_json(&c, &s, "/v1/codebooks/car/entries").await.1,
        get_json(&c, &s, "/v1/codebooks/car/leverage").await.1,
    );
    s.stop();
    let Engine::PgS3(pg, _) = &fleet else {
        unreachable!()
    };
    sql_batch(pg, BACK_TO_VERSION_1).await;
    let versions = sql(pg, "SELECT version FROM schema_migrations").await;
    assert_eq!(versions.len(), 1, "the database is at version 1");

    let s = fleet.start(dir.path());
    let versions = sql(pg, "SELECT version FROM schema_migrations ORDER BY version").await;
    let versions: Vec<i32> = versions.iter().map(|r| r.get(0)).collect();
    assert_eq!(versions, [1, 2, 3]);
    let after = (
        get_json(&c, &s, "/v1/codebooks/car/entries").await.1,
        get_json(&c, &s, "/v1/codebooks/car/leverage").await.1,
    );
    assert_eq!(after, before);
    for seq in [1, 3, 4] {
        let got = get_bytes(
            &c,
            &s,
            &format!("/v1/codebooks/car/entries/{seq}/checkpoint"),
        )
        .await;
        assert!(
            got == answers[1 + seq as usize],
            "entry {seq} byte for byte"
        );
    }
    // Changes go on from the versions the upgrade gave the rows.
    let (st, body) = upload(&c, &s, "car", entry_form(&FP[4], checkpoint(4))).await;
    assert_eq!((st, body["seq"].clone()), (201, json!(5)), "{body}");
    let r = c
        .delete(s.url("/v1/codebooks/car/entries/1"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (_, list) = get_json(&c, &s, "/v1/codebooks/car/entries").await;
    assert_eq!(seqs_of(&list["entries"]), [3, 4, 5]);
    let logged = sql(pg, "SELECT seq FROM removed_entries").await;
    assert_eq!(
        logged
            .iter()
            .map(|r| r.get::<_, i64>(0))
            .collect::<Vec<_>>(),
        [1]
    );
    create(&c, &s, "truck", json!({"fingerprint_dim": 3})).await;
    s.stop();
}
