//! A server with its chunks in an S3 bucket (`--chunks s3://...`, a real `s3s-fs` server),
//! over HTTP: it answers what a server on files answers, byte for byte, and stores the same
//! chunks; with the object store down, writes are 503 `chunks_unavailable` with `Retry-After`
//! and store nothing, reads of cached chunks and merges go on, and service resumes by itself
//! when the store is back; a data directory refuses to open on chunks other than its own.

use crate::common::life::{checkpoint, life, twins};
use crate::common::s3::{S3Server, BUCKET};
use crate::common::*;
use serde_json::{json, Value};

fn names(files: &[std::path::PathBuf]) -> Vec<String> {
    files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect()
}

#[tokio::test]
async fn a_server_on_s3_answers_and_stores_what_a_server_on_files_does() {
    let c = client();
    let s3 = Engine::s3();
    let t = twins(&c, &s3).await;
    let (files, files_dir, on_files) = (Engine::Files, &t.embedded_dir, &t.embedded);
    let (s3_dir, on_s3) = (&t.other_dir, t.other);
    let stored = names(&files.chunk_files(files_dir.path()));
    assert!(stored.len() > 8, "{stored:?}");
    assert_eq!(
        names(&s3.chunk_files(s3_dir.path())),
        stored,
        "the same chunks"
    );
    assert!(files_dir.path().join("chunks").exists());
    assert!(
        !s3_dir.path().join("chunks").exists(),
        "no chunk files beside the bucket"
    );

    // A restart on an empty data directory's cache reads everything back from the bucket.
    let data_dir = on_s3.data_dir.clone();
    on_s3.kill9();
    let again = s3.start(&data_dir);
    let got = get_bytes(&c, &again, "/v1/codebooks/car/entries/4/checkpoint").await;
    assert!(got == checkpoint(3));
    let merged = merge_bytes(&c, &again, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    let merged_files = merge_bytes(&c, on_files, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    assert!(merged == merged_files);

    for s in [on_files, &again] {
        let r = c.delete(s.url("/v1/codebooks/car")).send().await.unwrap();
        assert_eq!(r.status(), 204);
    }
    assert!(files.chunk_files(files_dir.path()).is_empty());
    assert!(
        s3.chunk_files(s3_dir.path()).is_empty(),
        "deleting the codebook empties the bucket"
    );
}

async fn entry_count(c: &reqwest::Client, s: &Server) -> usize {
    let (st, list) = get_json(c, s, "/v1/codebooks/car/entries").await;
    assert_eq!(st, 200);
    list["entries"].as_array().unwrap().len()
}

#[tokio::test]
async fn with_the_object_store_down_writes_are_503_reads_of_cached_chunks_go_on_and_it_recovers() {
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let mut s3 = S3Server::start();
    let url = format!("s3://{BUCKET}/p");
    let s = Server::start_env(dir.path(), &["--chunks", &url], &s3.env());
    create(&c, &s, "car", json!({"fingerprint_dim": 3, "lambda": 0.5})).await;
    for (i, fp) in FP.iter().enumerate().take(3) {
        assert_eq!(
            upload(&c, &s, "car", entry_form(fp, checkpoint(i))).await.0,
            201
        );
    }
    let merged = merge_bytes(&c, &s, "car", json!({"k": 2})).await.1;
    let objects = s3.objects("p");

    s3.stop();
    let r = c
        .post(s.url("/v1/codebooks/car/entries"))
        .multipart(entry_form(&FP[3], checkpoint(3)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "chunks_unavailable", "{body}");
    assert_eq!(entry_count(&c, &s).await, 3, "nothing stored");
    // The entries' chunks are in the local cache (written through): downloads, and merges
    // that the merge cache holds or that need only cached chunks, are still served.
    let got = get_bytes(&c, &s, "/v1/codebooks/car/entries/3/checkpoint").await;
    assert!(got == checkpoint(2));
    assert!(merge_bytes(&c, &s, "car", json!({"k": 2})).await.1 == merged);
    assert_eq!(
        merge_bytes(&c, &s, "car", json!({"k": 3})).await.0["content-type"],
        "application/octet-stream"
    );
    let (st, _) = get_json(&c, &s, "/v1/codebooks/car/leverage").await;
    assert_eq!(st, 200, "scores need no chunks");

    s3.resume();
    assert_eq!(s3.objects("p"), objects, "the failed upload left no object");
    let (st, body) = upload(&c, &s, "car", entry_form(&FP[3], checkpoint(3))).await;
    assert_eq!((st, body["seq"].clone()), (201, json!(4)), "{body}");
    assert_eq!(entry_count(&c, &s).await, 4);
}

#[tokio::test]
async fn a_data_directory_opens_only_on_the_chunks_it_was_made_with() {
    let c = client();
    let s3 = S3Server::start();
    let (files_dir, s3_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    for (dir, args) in [
        (&files_dir, vec![]),
        (&s3_dir, vec!["--chunks", "s3://codemerge-test/a"]),
    ] {
        let s = Server::start_env(dir.path(), &args, &s3.env());
        create(&c, &s, "car", json!({"fingerprint_dim": 3})).await;
        s.stop();
    }
    let msg = refused_to_serve(
        files_dir.path(),
        &["--chunks", "s3://codemerge-test/a"],
        &s3.env(),
    );
    assert!(msg.contains("start without --chunks"), "{msg}");
    for other in ["s3://codemerge-test/b", "s3://other/a"] {
        let msg = refused_to_serve(s3_dir.path(), &["--chunks", other], &s3.env());
        assert!(
            msg.contains("start with --chunks s3://codemerge-test/a"),
            "{msg}"
        );
    }
    let msg = refused_to_serve(s3_dir.path(), &[], &[]);
    assert!(
        msg.contains("start with --chunks s3://codemerge-test/a"),
        "{msg}"
    );
    let msg = refused_to_serve(files_dir.path(), &["--chunks", "gs://bucket/x"], &[]);
    assert!(msg.contains("s3://BUCKET/PREFIX"), "{msg}");
    // The refusals changed nothing: both still open on their own chunks.
    for (dir, args) in [
        (&files_dir, vec![]),
        (&s3_dir, vec!["--chunks", "s3://codemerge-test/a/"]),
    ] {
        let s = Server::start_env(dir.path(), &args, &s3.env());
        assert_eq!(get_json(&c, &s, "/v1/codebooks/car").await.0, 200);
    }
}

/// `codemerge move --chunks to` with the AWS environment of `s3`.
fn move_chunks(dir: &std::path::Path, to: &str, s3: &S3Server) -> (bool, String) {
    run_move(dir, &["--chunks", to], &s3.env())
}

#[tokio::test]
async fn move_takes_a_data_directory_onto_s3_byte_for_byte() {
    let c = client();
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let want = life(&c, &s).await;
    let merged = merge_bytes(&c, &s, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    let local = chunk_files(dir.path());
    let files = names(&local);
    s.stop();
    let s3 = S3Server::start();

    // Into a prefix that holds someone else's chunks: refused, nothing changes.
    let other = tempfile::tempdir().unwrap();
    let o = Server::start_env(
        other.path(),
        &["--chunks", "s3://codemerge-test/taken"],
        &s3.env(),
    );
    life(&c, &o).await;
    o.stop();
    let (ok, text) = move_chunks(dir.path(), "s3://codemerge-test/taken", &s3);
    assert!(!ok && text.contains("move into an empty prefix"), "{text}");
    assert_eq!(
        get_json(&c, &Server::start(dir.path()), "/v1/codebooks/car")
            .await
            .0,
        200
    );

    // A damaged chunk file stops the move half-way: the directory still opens on its files,
    // and once the file is whole again the move resumes into the prefix it had begun to fill.
    let whole = std::fs::read(&local[0]).unwrap();
    let mut damaged = whole.clone();
    damaged[0] ^= 1;
    std::fs::write(&local[0], &damaged).unwrap();
    let (ok, text) = move_chunks(dir.path(), "s3://codemerge-test/moved", &s3);
    assert!(!ok && text.contains("corrupted"), "{text}");
    assert!(
        !s3.objects("moved/chunks").is_empty(),
        "the other chunks were copied"
    );
    assert_eq!(
        get_json(&c, &Server::start(dir.path()), "/v1/codebooks/car")
            .await
            .0,
        200
    );
    std::fs::write(&local[0], &whole).unwrap();
    let (ok, text) = move_chunks(dir.path(), "s3://codemerge-test/moved", &s3);
    assert!(ok, "{text}");
    assert!(
        text.contains(&format!("moved {} chunks", files.len())),
        "{text}"
    );
    let objects = s3.objects("moved/chunks");
    assert_eq!(names(&objects), files, "every chunk, under its name");
    for (object, file) in objects.iter().zip(&local) {
        assert!(std::fs::read(object).unwrap() == std::fs::read(file).unwrap());
    }
    // The data directory now opens only on the bucket (a second move is refused and says so),
    // where it answers what it answered on files.
    let (ok, text) = move_chunks(dir.path(), "s3://codemerge-test/moved", &s3);
    assert!(
        !ok && text.contains("start with --chunks s3://codemerge-test/moved"),
        "{text}"
    );
    let text = refused_to_serve(dir.path(), &[], &[]);
    assert!(
        text.contains("start with --chunks s3://codemerge-test/moved"),
        "{text}"
    );
    std::fs::remove_dir_all(dir.path().join("chunks")).unwrap();
    let on_s3 = Server::start_env(
        dir.path(),
        &["--chunks", "s3://codemerge-test/moved"],
        &s3.env(),
    );
    for (seq, got) in (1..=4).zip(&want[2..6]) {
        if seq == 2 {
            continue; // deleted by `life`
        }
        let path = format!("/v1/codebooks/car/entries/{seq}/checkpoint");
        assert!(&get_bytes(&c, &on_s3, &path).await == got, "entry {seq}");
    }
    assert!(get_bytes(&c, &on_s3, "/v1/codebooks/car/base").await == want[6]);
    let after = merge_bytes(&c, &on_s3, "car", json!({"k": 3, "method": "ties"}))
        .await
        .1;
    assert!(after == merged, "the same merge");
    let (st, body) = upload(&c, &on_s3, "car", entry_form(&FP[4], checkpoint(4))).await;
    assert_eq!((st, body["seq"].clone()), (201, json!(5)), "{body}");
}

/// New metadata (an index or a database) references nothing, so its sweep at start would
/// delete every chunk of a prefix that other metadata owns: it refuses to start there, and
/// the owner's chunks stay.
#[tokio::test]
async fn new_metadata_refuses_a_prefix_that_holds_chunks() {
    let c = client();
    let s3 = S3Server::start();
    let owner = tempfile::tempdir().unwrap();
    let url = format!("s3://{BUCKET}/owned");
    let s = Server::start_env(owner.path(), &["--chunks", &url], &s3.env());
    create(&c, &s, "car", json!({"fingerprint_dim": 3})).await;
    assert_eq!(
        upload(&c, &s, "car", entry_form(&FP[0], checkpoint(0)))
            .await
            .0,
        201
    );
    s.stop();
    let objects = s3.objects("owned");
    assert!(!objects.is_empty());

    let stranger = tempfile::tempdir().unwrap();
    let msg = refused_to_serve(stranger.path(), &["--chunks", &url], &s3.env());
    assert!(msg.contains("belong to other metadata"), "{msg}");
    let pg = crate::common::pg::PgServer::start();
    let msg = refused_to_serve(
        stranger.path(),
        &["--chunks", &url, "--metadata", &pg.url()],
        &s3.env(),
    );
    assert!(msg.contains("belong to other metadata"), "{msg}");
    // The same for a new index on a data directory whose chunk files outlived its index.
    let files = tempfile::tempdir().unwrap();
    let s = Server::start(files.path());
    create(&c, &s, "car", json!({"fingerprint_dim": 3})).await;
    assert_eq!(
        upload(&c, &s, "car", entry_form(&FP[0], checkpoint(0)))
            .await
            .0,
        201
    );
    s.stop();
    std::fs::remove_dir_all(files.path().join("index")).unwrap();
    let msg = refused_to_serve(files.path(), &[], &[]);
    assert!(msg.contains("belong to other metadata"), "{msg}");
    assert!(!chunk_files(files.path()).is_empty());

    assert_eq!(s3.objects("owned"), objects, "nothing was swept");
    let s = Server::start_env(owner.path(), &["--chunks", &url], &s3.env());
    let got = get_bytes(&c, &s, "/v1/codebooks/car/entries/1/checkpoint").await;
    assert!(got == checkpoint(0));
}
