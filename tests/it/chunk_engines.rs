//! One contract, every chunk engine: the file engine and the object-store engine (on a real
//! S3 server, `s3s-fs`, with and without its local cache) store, read, list and remove the
//! same chunks with the same answers; the object-store engine reports a damaged object as
//! corrupt, an unreachable server as unavailable, and serves what its cache holds meanwhile.

use codemerge::store::{
    Bucket, Check, ChunkId, ChunkReader, ChunkStore, FsChunkStore, ObjectChunkStore,
    RecentlyVerified, Staging, StoreError,
};

use crate::common::s3::{S3Server, BUCKET};

fn bucket(prefix: &str) -> Bucket {
    Bucket::parse(&format!("s3://{BUCKET}/{prefix}")).unwrap()
}

fn object_store(
    s3: &S3Server,
    prefix: &str,
    cache: &std::path::Path,
    bytes: u64,
) -> ObjectChunkStore {
    let settings = s3.settings();
    let settings: Vec<(&str, &str)> = settings
        .iter()
        .map(|(k, v)| (k.as_str(), v.as_str()))
        .collect();
    ObjectChunkStore::s3(&bucket(prefix), &settings, cache, bytes).unwrap()
}

/// Chunks of the shapes the server writes: 4 KiB-aligned (direct I/O on files), odd-sized,
/// empty, and one of 4 MiB.
fn chunks() -> Vec<Vec<u8>> {
    let pattern = |n: usize, k: u32| {
        (0..n as u32)
            .map(|i| (i.wrapping_mul(k) >> 3) as u8)
            .collect()
    };
    vec![
        pattern(8192, 7),
        pattern(1001, 13),
        Vec::new(),
        pattern(4 << 20, 31),
    ]
}

fn contract(store: &dyn ChunkStore) {
    let data = chunks();
    let ids: Vec<ChunkId> = data.iter().map(|d| ChunkId::of(d)).collect();
    let staged = data
        .iter()
        .zip(&ids)
        .map(|(d, id)| store.stage(id, d).unwrap())
        .collect();
    store.publish(staged).unwrap();
    // Staging a stored chunk again changes nothing, and says the chunk was found.
    let again = store.stage(&ids[1], &data[1]).unwrap();
    assert_eq!(again.how, Staging::Found);
    assert_eq!(store.publish(vec![again]).unwrap(), Vec::<ChunkId>::new());
    first_form_stays(store);

    for (d, id) in data.iter().zip(&ids) {
        assert_eq!(&store.get(id).unwrap(), d);
        assert_eq!(store.load(id).unwrap().as_ref().as_ref(), &d[..]);
        assert_eq!(store.len(id).unwrap(), d.len() as u64);
        assert!(store.contains(id).unwrap());
    }
    let ranges = [(0u64, 3usize), (4096, 100), (8000, 192), (5, 0)];
    let want: Vec<u8> = ranges
        .iter()
        .flat_map(|&(o, n)| data[0][o as usize..o as usize + n].to_vec())
        .collect();
    assert_eq!(store.read_ranges(&ids[0], &ranges).unwrap(), want);
    assert!(matches!(
        store.read_ranges(&ids[1], &[(1000, 2)]),
        Err(StoreError::CorruptChunk(_))
    ));

    let mut listed = store.list().unwrap();
    listed.sort();
    let mut want_ids = ids.clone();
    want_ids.sort();
    assert_eq!(listed, want_ids);

    store.remove(&ids[0]).unwrap();
    store.remove(&ids[0]).unwrap(); // removing what is gone is not an error
    assert!(!store.contains(&ids[0]).unwrap());
    assert!(matches!(
        store.get(&ids[0]),
        Err(StoreError::MissingChunk(_))
    ));
    assert!(matches!(
        store.load(&ids[0]),
        Err(StoreError::MissingChunk(_))
    ));
    assert!(matches!(
        store.len(&ids[0]),
        Err(StoreError::MissingChunk(_))
    ));
    assert_eq!(store.list().unwrap().len(), 3);
    // A prefetch is only a hint: the load after it gives the same bytes.
    store.prefetch(&ids[3]);
    assert_eq!(store.load(&ids[3]).unwrap().as_ref().as_ref(), &data[3][..]);
}

/// Two writers of one new chunk, each with its own stored form (a stand-in for a frame, and
/// the raw bytes), both staged before either is published: the first published stays, and the
/// second hears that the store had the chunk (at `stage`, or from `publish`). Only
/// `stage_over` replaces it.
fn first_form_stays(store: &dyn ChunkStore) {
    assert!(store.keeps_first().unwrap());
    let raw = b"the chunk's bytes".to_vec();
    let id = ChunkId::of(&raw);
    let mut frame = codemerge::store::codec::MAGIC.to_vec();
    frame.extend_from_slice(b"another form of them");
    let first = store.stage(&id, &frame).unwrap();
    let second = store.stage(&id, &raw).unwrap();
    let second_found = second.how == Staging::Found;
    assert_eq!(store.publish(vec![first]).unwrap(), Vec::<ChunkId>::new());
    let named = store.publish(vec![second]).unwrap();
    assert!(
        second_found != (named == vec![id]),
        "the second writer hears it once: at stage ({second_found}) or publish ({named:?})"
    );
    assert_eq!(store.load(&id).unwrap().as_ref().as_ref(), &frame[..]);
    let over = store.stage_over(&id, &raw).unwrap();
    assert_eq!(store.publish(vec![over]).unwrap(), Vec::<ChunkId>::new());
    assert_eq!(store.load(&id).unwrap().as_ref().as_ref(), &raw[..]);
    store.remove(&id).unwrap();
}

#[test]
fn every_engine_keeps_the_chunk_contract() {
    let dir = tempfile::tempdir().unwrap();
    contract(&FsChunkStore::open(&dir.path().join("files")).unwrap());
    let s3 = S3Server::start();
    contract(&object_store(
        &s3,
        "cached",
        &dir.path().join("c1"),
        64 << 20,
    ));
    contract(&object_store(&s3, "uncached", &dir.path().join("c2"), 0));
    // A cache smaller than the chunks it is offered still leaves the store correct.
    contract(&object_store(&s3, "small", &dir.path().join("c3"), 10_000));
    // Each prefix holds its own chunks, as the stores left them.
    for p in ["cached", "uncached", "small"] {
        assert_eq!(s3.objects(p).len(), 3, "{p}");
    }
}

/// A damaged object fails its hash on read, and a cache never takes it in.
#[test]
fn a_damaged_object_is_corrupt_not_served() {
    let dir = tempfile::tempdir().unwrap();
    let s3 = S3Server::start();
    let data = chunks().swap_remove(0);
    let id = ChunkId::of(&data);
    let writer = object_store(&s3, "p", &dir.path().join("w"), 0);
    writer
        .publish(vec![writer.stage(&id, &data).unwrap()])
        .unwrap();
    let objects = s3.objects("p");
    assert_eq!(objects.len(), 1);
    let mut bytes = std::fs::read(&objects[0]).unwrap();
    assert_eq!(bytes, data, "s3s-fs keeps an object as a plain file");
    bytes[100] ^= 1;
    std::fs::write(&objects[0], &bytes).unwrap();

    let reader = object_store(&s3, "p", &dir.path().join("r"), 64 << 20);
    // Even for a reader whose window says the chunk was checked a moment ago (so it would not
    // hash it again), the damaged bytes are refused where they arrive.
    let recent = RecentlyVerified::new(std::time::Duration::from_secs(3600));
    recent.checked(&id, 0);
    let always = RecentlyVerified::new(std::time::Duration::ZERO);
    for _ in 0..2 {
        assert!(matches!(reader.get(&id), Err(StoreError::CorruptChunk(_))));
        for check in [Check::Recent(&always), Check::Recent(&recent), Check::None] {
            let r = ChunkReader::open(&reader, &id, check).and_then(|r| r.whole());
            assert!(matches!(r, Err(StoreError::CorruptChunk(_))));
        }
    }
}

/// With the server down, reads of cached chunks go on and everything else is `Unavailable`;
/// when it is back, the same store works again.
#[test]
fn an_unreachable_server_is_unavailable_and_the_cache_still_serves() {
    let dir = tempfile::tempdir().unwrap();
    let mut s3 = S3Server::start();
    let data = chunks();
    let (a, b) = (ChunkId::of(&data[0]), ChunkId::of(&data[1]));
    let cached = object_store(&s3, "p", &dir.path().join("c"), 64 << 20);
    let uncached = object_store(&s3, "p", &dir.path().join("u"), 0);
    cached
        .publish(vec![cached.stage(&a, &data[0]).unwrap()])
        .unwrap();
    s3.stop();
    assert_eq!(cached.load(&a).unwrap().as_ref().as_ref(), &data[0][..]);
    assert_eq!(cached.get(&a).unwrap(), data[0]);
    let unavailable = |r: Result<(), StoreError>| matches!(r, Err(StoreError::Unavailable(_)));
    assert!(unavailable(uncached.load(&a).map(drop)));
    assert!(unavailable(uncached.stage(&b, &data[1]).map(drop)));
    assert!(unavailable(uncached.list().map(drop)));
    assert!(unavailable(uncached.remove(&a)));
    s3.resume();
    assert_eq!(uncached.get(&a).unwrap(), data[0]);
    uncached
        .publish(vec![uncached.stage(&b, &data[1]).unwrap()])
        .unwrap();
    assert_eq!(cached.get(&b).unwrap(), data[1]);
}
