//! Pinned entries (`PATCH /v1/codebooks/{name}/entries/{seq}`): eviction passes them over (by
//! age and by leverage, the latter checked against scores computed here in float64), a
//! codebook whose entries are all pinned refuses an upload that needs an eviction and stores
//! nothing, pins survive `kill -9`, hold on every replica, and requests that cannot apply are
//! 4xx and change nothing.

use serde_json::{json, Value};

use crate::common::*;

/// PATCHes entry `seq`'s pin: (status, body).
async fn pin(c: &reqwest::Client, s: &Server, name: &str, seq: u64, body: &str) -> (u16, Value) {
    let url = s.url(&format!("/v1/codebooks/{name}/entries/{seq}"));
    let r = c.patch(url).header("content-type", "application/json");
    let r = r.body(body.to_string()).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn set_pin(c: &reqwest::Client, s: &Server, name: &str, seq: u64, pinned: bool) {
    let (st, body) = pin(c, s, name, seq, &json!({ "pinned": pinned }).to_string()).await;
    assert_eq!(st, 200, "{body}");
    assert_eq!(body["pinned"], json!(pinned), "{body}");
    assert_eq!(body["seq"], json!(seq));
}

/// Uploads a tiny checkpoint with fingerprint `z`: (status, body).
async fn push(c: &reqwest::Client, s: &Server, name: &str, z: &[f32], i: i64) -> (u16, Value) {
    let file = safetensors_file(&[f32_tensor("w", &[i as f32, 1.0])]);
    upload(c, s, name, entry_form(z, file)).await
}

/// The listing as (seq, pinned).
async fn listing(c: &reqwest::Client, s: &Server, name: &str) -> Vec<(u64, bool)> {
    let (st, list) = get_json(c, s, &format!("/v1/codebooks/{name}/entries")).await;
    assert_eq!(st, 200);
    let entries = list["entries"].as_array().unwrap();
    let pair = |e: &Value| (e["seq"].as_u64().unwrap(), e["pinned"].as_bool().unwrap());
    entries.iter().map(pair).collect()
}

/// Ridge leverage with `rows` normalisation in float64 for 2-d fingerprints:
/// s_i = n z_i^T (Z^T Z + n λ I)^{-1} z_i, the inverse written out.
fn scores_2d(z: &[[f64; 2]], lambda: f64) -> Vec<f64> {
    let n = z.len() as f64;
    let (mut a, mut b, mut d) = (n * lambda, 0.0, n * lambda);
    for r in z {
        a += r[0] * r[0];
        b += r[0] * r[1];
        d += r[1] * r[1];
    }
    let det = a * d - b * b;
    let quad = |r: &[f64; 2]| (d * r[0] * r[0] - 2.0 * b * r[0] * r[1] + a * r[1] * r[1]) / det;
    z.iter().map(|r| n * quad(r)).collect()
}

#[tokio::test]
async fn eviction_by_age_passes_pinned_entries_over_and_pins_survive_a_kill() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let cfg = json!({"fingerprint_dim": 2, "capacity": 3, "eviction": "oldest"});
    create(&c, &s, "age", cfg).await;
    for i in 1..=3 {
        assert_eq!(push(&c, &s, "age", &[i as f32, 1.0], i).await.0, 201);
    }
    set_pin(&c, &s, "age", 1, true).await;
    // Pinning again changes nothing and answers the entry.
    set_pin(&c, &s, "age", 1, true).await;
    let (st, body) = push(&c, &s, "age", &[4.0, 1.0], 4).await;
    assert_eq!((st, &body["evicted"]), (201, &json!([2])), "{body}");
    assert_eq!(body["pinned"], json!(false));
    set_pin(&c, &s, "age", 3, true).await;
    set_pin(&c, &s, "age", 4, true).await;

    // Every entry pinned: an upload that needs an eviction stores nothing.
    let (st, body) = push(&c, &s, "age", &[5.0, 1.0], 5).await;
    assert_eq!(st, 409, "{body}");
    assert_eq!(body["error"]["code"], "capacity_pinned");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("unpin one"), "{message}");
    assert_eq!(
        listing(&c, &s, "age").await,
        [(1, true), (3, true), (4, true)]
    );

    s.kill9();
    let s = Server::start(dir.path());
    assert_eq!(
        listing(&c, &s, "age").await,
        [(1, true), (3, true), (4, true)]
    );
    set_pin(&c, &s, "age", 3, false).await;
    let (st, body) = push(&c, &s, "age", &[5.0, 1.0], 5).await;
    assert_eq!((st, &body["evicted"]), (201, &json!([3])), "{body}");
    // The refused upload took no seq.
    assert_eq!(body["seq"], json!(5));
    // A pinned entry can still be deleted.
    assert_eq!(delete(&c, &s, "/v1/codebooks/age/entries/1").await, 204);
    assert_eq!(listing(&c, &s, "age").await, [(4, true), (5, false)]);
}

#[tokio::test]
async fn eviction_by_leverage_takes_the_lowest_unpinned_entry() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    let lambda = 0.5;
    let cfg = json!({"fingerprint_dim": 2, "lambda": lambda, "capacity": 3});
    create(&c, &s, "lev", cfg).await;
    let z = [[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [0.9, 0.05]];
    for (i, r) in z.iter().take(3).enumerate() {
        let st = push(&c, &s, "lev", &[r[0] as f32, r[1] as f32], i as i64)
            .await
            .0;
        assert_eq!(st, 201);
    }
    // The eviction choice is made with the new entry counted, among the others.
    let scores = scores_2d(&z, lambda);
    let mut order: Vec<u64> = vec![1, 2, 3];
    order.sort_by(|a, b| scores[*a as usize - 1].total_cmp(&scores[*b as usize - 1]));
    let (lowest, next) = (order[0], order[1]);
    let gap = scores[next as usize - 1] - scores[lowest as usize - 1];
    assert!(gap > 1e-3, "the case must not hang on rounding: {scores:?}");
    set_pin(&c, &s, "lev", lowest, true).await;
    let (st, body) = push(&c, &s, "lev", &[0.9, 0.05], 4).await;
    assert_eq!(st, 201, "{body}");
    assert_eq!(body["evicted"], json!([next]), "scores {scores:?}");
    let held: Vec<u64> = listing(&c, &s, "lev").await.iter().map(|e| e.0).collect();
    assert!(held.contains(&lowest), "{held:?}");
}

#[tokio::test]
async fn pin_requests_that_cannot_apply_are_4xx_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path());
    let c = client();
    create(&c, &s, "p", json!({"fingerprint_dim": 2})).await;
    assert_eq!(push(&c, &s, "p", &[1.0, 0.0], 1).await.0, 201);
    let cases: [(&str, u64, &str, u16, &str); 7] = [
        ("p", 1, "", 422, "invalid_parameter"),
        ("p", 1, "{}", 422, "invalid_parameter"),
        ("p", 1, r#"{"pinned": "yes"}"#, 422, "invalid_parameter"),
        (
            "p",
            1,
            r#"{"pinned": true, "why": 1}"#,
            422,
            "invalid_parameter",
        ),
        ("p", 1, "pinned", 422, "invalid_parameter"),
        ("p", 9, r#"{"pinned": true}"#, 404, "entry_not_found"),
        ("nope", 1, r#"{"pinned": true}"#, 404, "codebook_not_found"),
    ];
    for (name, seq, body, status, code) in cases {
        let (st, answer) = pin(&c, &s, name, seq, body).await;
        assert_eq!(
            (st, answer["error"]["code"].as_str()),
            (status, Some(code)),
            "{body}: {answer}"
        );
        assert!(!answer["error"]["message"].as_str().unwrap().is_empty());
    }
    assert_eq!(listing(&c, &s, "p").await, [(1, false)]);
    let (_, entry) = get_json(&c, &s, "/v1/codebooks/p/entries/1").await;
    assert_eq!(entry["pinned"], json!(false));
}

/// A pin made on one replica is in the next read of every other one, and their evictions
/// pass it over.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_pin_made_on_one_replica_holds_on_every_replica() {
    let (c, fleet) = (client(), Engine::pg_s3());
    let rs = fleet.replicas(2, &[]);
    let (a, b) = (&rs[0].server, &rs[1].server);
    let cfg = json!({"fingerprint_dim": 2, "capacity": 3, "eviction": "oldest"});
    create(&c, a, "f", cfg).await;
    for i in 1..=3 {
        assert_eq!(push(&c, a, "f", &[i as f32, 1.0], i).await.0, 201);
    }
    assert_eq!(
        listing(&c, b, "f").await,
        [(1, false), (2, false), (3, false)]
    );
    set_pin(&c, b, "f", 1, true).await;
    let (_, entry) = get_json(&c, a, "/v1/codebooks/f/entries/1").await;
    assert_eq!(
        entry["pinned"],
        json!(true),
        "a's copy caught up with b's pin"
    );
    let (st, body) = push(&c, a, "f", &[4.0, 1.0], 4).await;
    assert_eq!((st, &body["evicted"]), (201, &json!([2])), "{body}");
    set_pin(&c, a, "f", 3, true).await;
    set_pin(&c, a, "f", 4, true).await;
    let (st, body) = push(&c, b, "f", &[5.0, 1.0], 5).await;
    assert_eq!(st, 409, "b sees a's pins: {body}");
    let want = [(1, true), (3, true), (4, true)];
    assert_eq!(listing(&c, a, "f").await, want);
    assert_eq!(listing(&c, b, "f").await, want);
}
