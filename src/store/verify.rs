//! What a read of a chunk checks: [`RecentlyVerified`] keeps when each chunk was last checked
//! and the CRC of its bytes then, and [`ChunkReader`] checks a chunk piece by piece as it is
//! consumed (BLAKE3 against its name, its CRC, or nothing within the window).

use std::collections::HashMap;

use super::{crc, ChunkBytes, ChunkId, ChunkStore, StoreError};

/// Chunks whose hash was checked, and when: a chunk read again soon — the same top-K merged at
/// every adaptation step — is not checked again, and one read later is checked cheaply.
///
/// - A chunk's first read since the server started hashes it with BLAKE3 against its name,
///   and takes its [`crc::Crc`] from the same bytes.
/// - A chunk an upload wrote into a file is not hashed again: the upload hashed its bytes in
///   memory (that hash is its name) and took their CRC as it wrote them; the first read from
///   the disk compares that CRC. That read is the upload's read-back (`ChunkSink::read_back`),
///   or the next merge where it comes first, so the merge that follows a push does not hash
///   the newest checkpoint a second time. (Chunks an upload put in an object store are hashed
///   on their first read, as they have no read-back.)
/// - A read within `window` (`--verify-window-seconds`) of the last check checks nothing.
/// - A later read compares the chunk's CRC with the one taken at its last check: it tells
///   whether the bytes changed since, at four times BLAKE3's speed (4.7 GB/s against 1.1-1.2 per
///   core on the AMD EPYC test machine). BLAKE3 cost more CPU than the merge arithmetic on a
///   merge whose inputs' checks were all older than the window. A CRC that differs is not taken
///   as corruption by itself: the bytes are read again and pass only if BLAKE3 matches their
///   name and their CRC is the one the reader consumed (a mapped page read anew from a flaky
///   disk between the two reads fails).
/// - A window of 0 hashes every read with BLAKE3 and records nothing.
///
/// A check is recorded only if no upload wrote the chunk's file anew since the read began: a
/// reader of the chunk's earlier file (since removed) does not vouch for the new one. Each
/// write takes a number from a counter once its file is in place (until then its record is
/// newer than every read), and a check records only over a record of a write older than its
/// read (or, where no record is left because records were dropped, only over none newer than
/// the read). A read that finds a chunk written anew between the lookup of its record and the
/// opening of its file checks it.
///
/// What this gives up: corruption that appears on disk within a window of a check *and* reaches
/// a reader (the page cache usually still holds the checked bytes) goes unnoticed until the next
/// check; and a CRC check catches accidental changes (any burst of up to 32 bits in a lane; a
/// random change within one lane's words escapes it with a chance of about 2^-32, one spread
/// over all four lanes, such as a bad page, about 2^-128) but not bytes forged to keep the CRCs
/// by someone who can write the chunk files while the server runs. `--verify-window-seconds 0`
/// keeps BLAKE3 on every read for that threat.
pub struct RecentlyVerified {
    window: std::time::Duration,
    records: std::sync::Mutex<Records>,
    /// Checks done, by BLAKE3 and by CRC, for `/metrics`.
    hashed: std::sync::atomic::AtomicU64,
    crc_checked: std::sync::atomic::AtomicU64,
}

#[derive(Default)]
struct Records {
    map: HashMap<ChunkId, Record>,
    /// Writes counted so far (see [`RecentlyVerified::note_written`]).
    writes: u64,
    /// The newest write of the records dropped to make room.
    writes_when_dropped: u64,
}

#[derive(Clone, Copy)]
struct Record {
    /// When the bytes on disk were last checked, or, for an upload's CRC not yet compared,
    /// when they were written.
    at: std::time::Instant,
    crc: crc::Crc,
    /// False for an upload's CRC of the bytes it hashed, before the first read from the disk.
    read: bool,
    /// The write (of `Records::writes`) this record is about; 0 for a file older than the
    /// server's start; [`RENAMING`] while the file may still be the earlier one.
    write: u64,
}

/// `Record::write` of a file being renamed into place (see
/// [`RecentlyVerified::note_writing`]): newer than every read, so none records over it.
const RENAMING: u64 = u64::MAX;

/// What a read of a chunk must check.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Due {
    /// Checked within the window.
    Nothing,
    /// Checked before the window, or written by an upload and not read since: that the bytes
    /// have this CRC.
    Crc(crc::Crc),
    /// Never checked (or the window is 0): BLAKE3 against the chunk's name.
    Hash,
}

/// Records kept: 65,536 chunks (headers and small tensors take one each, as 4 MiB chunks do).
/// Past it the records older than the window are dropped (those within it, checked or written,
/// are the hot set), and if none are, all of them; the chunks' next reads hash them again.
const RECENT_MAX: usize = 1 << 16;

impl RecentlyVerified {
    pub fn new(window: std::time::Duration) -> RecentlyVerified {
        RecentlyVerified {
            window,
            records: Default::default(),
            hashed: Default::default(),
            crc_checked: Default::default(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Records> {
        self.records.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// What this read of `id` must check.
    pub fn due(&self, id: &ChunkId) -> Due {
        self.due_since(id).0
    }

    /// What this read of `id` must check, and the writes counted when it began (for
    /// [`RecentlyVerified::record`]).
    fn due_since(&self, id: &ChunkId) -> (Due, u64) {
        if self.window.is_zero() {
            return (Due::Hash, 0);
        }
        let records = self.lock();
        let due = match records.map.get(id) {
            None => Due::Hash,
            Some(r) if !r.read || r.at.elapsed() >= self.window => Due::Crc(r.crc),
            Some(_) => Due::Nothing,
        };
        (due, records.writes)
    }

    /// Whether `id` was written anew, or may have been, since `since` writes were counted.
    fn written_since(&self, id: &ChunkId, since: u64) -> bool {
        let records = self.lock();
        match records.map.get(id) {
            Some(r) => r.write > since,
            None => records.writes_when_dropped > since,
        }
    }

    /// Whether reads are recorded at all (not with a window of 0): whether an upload's CRCs
    /// are worth taking.
    pub fn keeps_records(&self) -> bool {
        !self.window.is_zero()
    }

    /// The files of `chunks` were written by an upload that hashed their bytes and took each
    /// one's CRC, and are about to replace any earlier files of the same chunks: a read from
    /// now until [`RecentlyVerified::note_written`] may find either file, so it checks the
    /// chunk and records nothing.
    pub fn note_writing(&self, chunks: &[(ChunkId, crc::Crc)]) {
        self.note(chunks, |_| RENAMING);
    }

    /// The files of `chunks` (see [`RecentlyVerified::note_writing`]) are in place: their
    /// first reads compare the CRCs, and record their checks.
    pub fn note_written(&self, chunks: &[(ChunkId, crc::Crc)]) {
        self.note(chunks, |writes| writes);
    }

    fn note(&self, chunks: &[(ChunkId, crc::Crc)], write: impl Fn(u64) -> u64) {
        if self.window.is_zero() || chunks.is_empty() {
            return;
        }
        let mut records = self.lock();
        records.writes += 1;
        let (write, at) = (write(records.writes), std::time::Instant::now());
        for &(id, crc) in chunks {
            let record = Record {
                at,
                crc,
                read: false,
                write,
            };
            self.insert(&mut records, &id, record);
        }
    }

    /// Records a check of `id`, whose bytes have `crc`, now.
    pub fn checked(&self, id: &ChunkId, crc: crc::Crc) {
        self.record(id, crc, u64::MAX);
    }

    /// Records a check of `id` by a read that began when `since` writes were counted, unless a
    /// file of `id` was written since: that read may have been of the earlier file.
    fn record(&self, id: &ChunkId, crc: crc::Crc, since: u64) {
        if self.window.is_zero() {
            return;
        }
        let mut records = self.lock();
        let write = match records.map.get(id) {
            Some(r) if r.write > since => return,
            None if records.writes_when_dropped > since => return,
            Some(r) => r.write,
            None => 0,
        };
        let record = Record {
            at: std::time::Instant::now(),
            crc,
            read: true,
            write,
        };
        self.insert(&mut records, id, record);
    }

    fn insert(&self, records: &mut Records, id: &ChunkId, record: Record) {
        if records.map.len() >= RECENT_MAX && !records.map.contains_key(id) {
            // Files being renamed into place stay (they are few, and hot).
            let window = self.window;
            let mut dropped = 0;
            let mut keep = |r: &Record, hot: bool| {
                let kept = r.write == RENAMING || hot;
                if !kept {
                    dropped = dropped.max(r.write);
                }
                kept
            };
            records.map.retain(|_, r| keep(r, r.at.elapsed() < window));
            if records.map.len() >= RECENT_MAX {
                records.map.retain(|_, r| keep(r, false));
            }
            // A read that began before a dropped record's write must not record where it was.
            records.writes_when_dropped = records.writes_when_dropped.max(dropped);
        }
        records.map.insert(*id, record);
    }

    /// Chunks checked so far by BLAKE3 and by CRC.
    pub fn counts(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        (self.hashed.load(Relaxed), self.crc_checked.load(Relaxed))
    }

    fn count(&self, counter: &std::sync::atomic::AtomicU64) {
        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// Makes `id`'s record as old as the window, so that its next read re-checks it.
    #[cfg(test)]
    fn age(&self, id: &ChunkId) {
        let mut records = self.lock();
        let r = records.map.get_mut(id).expect("a record to age");
        r.at = std::time::Instant::now() - self.window;
    }
}

/// How a [`ChunkReader`] checks what it reads.
#[derive(Clone, Copy)]
pub enum Check<'a> {
    /// What [`RecentlyVerified::due`] says (and record the check).
    Recent(&'a RecentlyVerified),
    /// No hash: the bytes are read again, checked, before anything made from them is sent.
    None,
}

/// A check under way, fed piece by piece.
enum Checking<'a> {
    /// BLAKE3, and the CRC to record (none when the window is 0: nothing is recorded).
    Hash(Box<blake3::Hasher>, Option<crc::Crc4>, Since<'a>),
    Crc(crc::Crc4, crc::Crc, Since<'a>),
}

/// Where a check is recorded, and the writes counted when its read began.
struct Since<'a>(&'a RecentlyVerified, u64);

/// A chunk consumed in pieces of the caller's size, checked piece by piece when it must be
/// (see [`RecentlyVerified`]): a K-way merge checks and merges each piece while it is in the
/// core's cache, and the check is done before anything computed from the chunk is sent.
pub struct ChunkReader<'a> {
    id: ChunkId,
    data: ChunkBytes,
    at: usize,
    checking: Option<Checking<'a>>,
}

impl<'a> ChunkReader<'a> {
    pub fn open(
        store: &dyn ChunkStore,
        id: &ChunkId,
        check: Check<'a>,
    ) -> Result<ChunkReader<'a>, StoreError> {
        let Check::Recent(recent) = check else {
            let data = store.load(id)?;
            return Ok(ChunkReader::new(id, data, None));
        };
        let (due, since) = recent.due_since(id);
        let data = store.load(id)?;
        let hash = |crc| Checking::Hash(Default::default(), crc, Since(recent, since));
        let checking = match due {
            // Written anew between the lookup and the load: this may be the new file, which
            // no check vouches for yet. (`record` refuses this read's check.)
            Due::Nothing if recent.written_since(id, since) => Some(hash(None)),
            Due::Nothing => None,
            Due::Crc(crc) => Some(Checking::Crc(Default::default(), crc, Since(recent, since))),
            Due::Hash => Some(hash(recent.keeps_records().then(crc::Crc4::default))),
        };
        Ok(ChunkReader::new(id, data, checking))
    }

    fn new(id: &ChunkId, data: ChunkBytes, checking: Option<Checking<'a>>) -> ChunkReader<'a> {
        ChunkReader {
            id: *id,
            data,
            at: 0,
            checking,
        }
    }

    pub fn len(&self) -> usize {
        self.data.as_ref().as_ref().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The next `n` bytes of the chunk.
    pub fn piece(&mut self, n: usize) -> Result<&[u8], StoreError> {
        let data = self.data.as_ref().as_ref();
        let piece = data.get(self.at..self.at + n).ok_or_else(|| {
            StoreError::Io(format!(
                "reading chunk {}: a piece beyond its {} bytes",
                self.id,
                data.len()
            ))
        })?;
        self.at += n;
        match &mut self.checking {
            Some(Checking::Hash(h, crc, _)) => {
                h.update(piece);
                if let Some(crc) = crc {
                    crc.update(piece);
                }
            }
            Some(Checking::Crc(crc, _, _)) => crc.update(piece),
            None => {}
        }
        Ok(piece)
    }

    /// Checks that the whole chunk was consumed and, when checking, that it has its hash (or
    /// still the CRC of its last check); gives back its bytes.
    pub fn finish(self) -> Result<ChunkBytes, StoreError> {
        if self.at != self.len() {
            return Err(StoreError::Io(format!(
                "chunk {} consumed {} of {} bytes",
                self.id,
                self.at,
                self.len()
            )));
        }
        match self.checking {
            Some(Checking::Hash(h, crc, Since(recent, since))) => {
                recent.count(&recent.hashed);
                if ChunkId(*h.finalize().as_bytes()) != self.id {
                    return Err(StoreError::CorruptChunk(self.id));
                }
                if let Some(crc) = crc {
                    recent.record(&self.id, crc.finish(), since);
                }
            }
            Some(Checking::Crc(crc, want, Since(recent, since))) => {
                recent.count(&recent.crc_checked);
                let got = crc.finish();
                if got != want {
                    // Read again: BLAKE3 decides, for bytes that are the ones consumed.
                    recent.count(&recent.hashed);
                    let again = self.data.as_ref().as_ref();
                    if crc::Crc4::of(again) != got || ChunkId::of(again) != self.id {
                        return Err(StoreError::CorruptChunk(self.id));
                    }
                }
                recent.record(&self.id, got, since);
            }
            None => {}
        }
        Ok(self.data)
    }

    /// The whole chunk as [`Bytes`], checked, without copying it (a mapping is sent as is).
    pub fn whole(mut self) -> Result<bytes::Bytes, StoreError> {
        struct Owned(ChunkBytes);
        impl AsRef<[u8]> for Owned {
            fn as_ref(&self) -> &[u8] {
                self.0.as_ref().as_ref()
            }
        }
        self.piece(self.len())?;
        Ok(bytes::Bytes::from_owner(Owned(self.finish()?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::tests::{corrupt, store_with, ViaLoad};
    use std::time::Duration;

    /// Read in pieces: the bytes come back; a corrupted chunk fails `finish` (before anything
    /// made from it would be sent) unless it was checked within the window.
    #[test]
    fn chunk_reader_checks_the_hash_unless_checked_recently() {
        let data: Vec<u8> = (0..10_000u32).map(|i| (i % 253) as u8).collect();
        let (dir, store, id) = store_with(&data);
        let always = RecentlyVerified::new(Duration::ZERO);
        let recent = RecentlyVerified::new(Duration::from_secs(3600));
        for check in [Check::Recent(&always), Check::Recent(&recent), Check::None] {
            let mut r = ChunkReader::open(&store, &id, check).unwrap();
            let mut got = r.piece(4000).unwrap().to_vec();
            got.extend_from_slice(r.piece(6000).unwrap());
            assert!(r.piece(1).is_err(), "no piece beyond the end");
            r.finish().unwrap();
            assert_eq!(got, data);
        }
        assert_eq!(
            (recent.due(&id), always.due(&id)),
            (Due::Nothing, Due::Hash)
        );
        corrupt(&store.root, &id);
        let whole = |check| ChunkReader::open(&store, &id, check).unwrap().whole();
        assert!(matches!(
            whole(Check::Recent(&always)),
            Err(StoreError::CorruptChunk(_))
        ));
        // Checked within the window: not hashed again (the documented trade-off).
        assert!(whole(Check::Recent(&recent)).is_ok());
        let fresh = RecentlyVerified::new(Duration::from_secs(3600));
        assert!(matches!(
            whole(Check::Recent(&fresh)),
            Err(StoreError::CorruptChunk(_))
        ));
        assert_eq!(fresh.due(&id), Due::Hash, "a failed check is not recorded");
        // Consuming less than the whole chunk is an error, not a silent pass.
        let mut r = ChunkReader::open(&store, &id, Check::None).unwrap();
        r.piece(10).unwrap();
        assert!(r.finish().is_err());
        drop(dir);
    }

    #[test]
    fn recently_verified_expires_and_stays_bounded() {
        let recent = RecentlyVerified::new(Duration::from_secs(3600));
        let a = ChunkId::of(b"a");
        assert_eq!(recent.due(&a), Due::Hash);
        recent.checked(&a, 7);
        assert_eq!(recent.due(&a), Due::Nothing);
        recent.age(&a);
        assert_eq!(
            recent.due(&a),
            Due::Crc(7),
            "past the window: the CRC of the check"
        );
        recent.note_writing(&[(a, 9)]);
        recent.note_written(&[(a, 9)]);
        assert_eq!(
            recent.due(&a),
            Due::Crc(9),
            "a file written anew: its upload's CRC"
        );
        recent.lock().map.remove(&a);
        // Full: the records past the window go first, checked or written (an upload's CRC
        // that no read compared), and the hot ones stay.
        let ids: Vec<ChunkId> = (0..RECENT_MAX as u32)
            .map(|i| ChunkId::of(&i.to_le_bytes()))
            .collect();
        for id in &ids {
            recent.checked(id, 0);
        }
        recent.note_written(&[(ids[1], 5), (ids[2], 6)]);
        for id in &ids[2..] {
            recent.age(id);
        }
        recent.checked(&a, 7);
        assert_eq!(recent.lock().map.len(), 3);
        assert_eq!(
            (recent.due(&ids[0]), recent.due(&ids[1]), recent.due(&a)),
            (Due::Nothing, Due::Crc(5), Due::Nothing)
        );
        // Full of records within the window: all go but a file being renamed into place.
        recent.lock().map.clear();
        for id in &ids {
            recent.checked(id, 0);
        }
        recent.note_writing(&[(ids[0], 3)]);
        recent.checked(&a, 7);
        assert_eq!(recent.lock().map.len(), 2);
        assert_eq!(
            (recent.due(&ids[0]), recent.due(&ids[1]), recent.due(&a)),
            (Due::Crc(3), Due::Hash, Due::Nothing)
        );
    }

    /// A chunk an upload wrote is first read by the CRC of the bytes the upload hashed: intact
    /// bytes pass without BLAKE3 and start the window; bytes the disk changed fail.
    #[test]
    fn an_uploads_chunks_are_first_checked_by_the_crc_it_took() {
        let data: Vec<u8> = (0..50_001u32)
            .map(|i| (i.wrapping_mul(40_503) >> 7) as u8)
            .collect();
        let crc = crc::Crc4::of(&data);
        let (dir, store, id) = store_with(&data);
        let recent = RecentlyVerified::new(Duration::from_secs(3600));
        recent.note_written(&[(id, crc)]);
        assert_eq!(recent.due(&id), Due::Crc(crc));
        let read = || ChunkReader::open(&store, &id, Check::Recent(&recent))?.whole();
        assert_eq!(&read().unwrap()[..], &data[..]);
        assert_eq!(recent.counts(), (0, 1), "a CRC, no hash");
        assert_eq!(recent.due(&id), Due::Nothing, "and the window starts");

        corrupt(&store.root, &id);
        recent.note_written(&[(id, crc)]);
        assert!(matches!(read(), Err(StoreError::CorruptChunk(c)) if c == id));
        assert_eq!(recent.counts(), (1, 2), "the CRC differed, then BLAKE3 did");
        // Window 0: nothing recorded, BLAKE3 on every read.
        let always = RecentlyVerified::new(Duration::ZERO);
        always.note_written(&[(id, crc)]);
        assert_eq!(always.due(&id), Due::Hash);
        drop(dir);
    }

    /// A read that began before the chunk's file was written anew (it may have read the
    /// earlier file) records nothing: the new file's first read still checks it. One that
    /// finds the chunk written anew between the lookup of its record and the load hashes it.
    #[test]
    fn a_read_from_before_a_write_does_not_vouch_for_the_new_file() {
        let data: Vec<u8> = (0..30_000u32).map(|i| (i % 251) as u8).collect();
        let crc = crc::Crc4::of(&data);
        // A different value, so that the record of the write is told from the reader's.
        let noted = crc ^ 1;
        let (dir, store, id) = store_with(&data);
        let recent = RecentlyVerified::new(Duration::from_secs(3600));
        let read_across = |write: &dyn Fn()| {
            let r = ChunkReader::open(&store, &id, Check::Recent(&recent)).unwrap();
            write();
            r.whole().unwrap();
        };
        let write = |crc| {
            recent.note_writing(&[(id, crc)]);
            recent.note_written(&[(id, crc)]);
        };
        // No record (a BLAKE3 read), then the upload's CRC.
        read_across(&|| write(noted));
        assert_eq!(recent.due(&id), Due::Crc(noted));
        // A record past the window (a CRC read), then a write anew.
        recent.checked(&id, crc);
        recent.age(&id);
        read_across(&|| write(noted));
        assert_eq!(recent.due(&id), Due::Crc(noted));
        // Between the two notes the file may still be the earlier one: a read (whose CRC
        // matches, the bytes being the same) records nothing, and one after the second does.
        recent.note_writing(&[(id, crc)]);
        read_across(&|| {});
        assert_eq!(recent.due(&id), Due::Crc(crc));
        recent.note_written(&[(id, crc)]);
        read_across(&|| {});
        assert_eq!(recent.due(&id), Due::Nothing);
        assert_eq!(recent.counts(), (1, 3));

        // Checked within the window, then written anew between the lookup and the load.
        let recent = std::sync::Arc::new(RecentlyVerified::new(Duration::from_secs(3600)));
        recent.checked(&id, crc);
        let writer = recent.clone();
        let hooked = ViaLoad::hooked(store, move || writer.note_writing(&[(id, noted)]));
        let r = ChunkReader::open(&hooked, &id, Check::Recent(&recent)).unwrap();
        assert_eq!(&r.whole().unwrap()[..], &data[..]);
        assert_eq!(
            recent.counts(),
            (1, 0),
            "hashed: the load may have found the new file"
        );
        assert_eq!(
            recent.due(&id),
            Due::Crc(noted),
            "and recorded nothing over the write"
        );
        drop(dir);
    }

    /// Past the window a read compares the CRC of the last check, without hashing: unchanged
    /// bytes pass by CRC alone, changed ones fail. A recorded CRC that does not match correct
    /// bytes (a stale record) sends the read to BLAKE3, which passes it and records the right CRC.
    #[test]
    fn rechecks_past_the_window_compare_the_crc_of_the_check() {
        let data: Vec<u8> = (0..100_003u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        let (dir, store, id) = store_with(&data);
        let recent = RecentlyVerified::new(Duration::from_secs(3600));
        let read = |recent: &RecentlyVerified| {
            let mut r = ChunkReader::open(&store, &id, Check::Recent(recent))?;
            r.piece(70_000)?;
            r.piece(30_003)?;
            r.finish().map(|b| b.as_ref().as_ref().to_vec())
        };
        assert_eq!(read(&recent).unwrap(), data);
        assert_eq!(recent.counts(), (1, 0), "the first read hashes");
        let mut crc = crc::Crc4::default();
        crc.update(&data);
        assert_eq!(
            recent.lock().map[&id].crc,
            crc.finish(),
            "the CRC of the hashed bytes"
        );
        assert_eq!(read(&recent).unwrap(), data);
        assert_eq!(recent.counts(), (1, 0), "within the window: nothing");

        recent.age(&id);
        assert_eq!(read(&recent).unwrap(), data);
        assert_eq!(recent.counts(), (1, 1), "past the window: a CRC, no hash");
        assert_eq!(read(&recent).unwrap(), data);
        assert_eq!(recent.counts(), (1, 1), "the CRC check renewed the window");

        recent.checked(&id, crc.finish() ^ 1);
        recent.age(&id);
        assert_eq!(read(&recent).unwrap(), data, "BLAKE3 vouches for the bytes");
        assert_eq!(recent.counts(), (2, 2));
        assert_eq!(
            recent.lock().map[&id].crc,
            crc.finish(),
            "the record is mended"
        );

        corrupt(&store.root, &id);
        recent.age(&id);
        assert!(matches!(read(&recent), Err(StoreError::CorruptChunk(c)) if c == id));
        assert_eq!(recent.counts(), (3, 3), "the CRC differed, then BLAKE3 did");
        assert!(
            matches!(read(&recent), Err(StoreError::CorruptChunk(_))),
            "and stays failed"
        );

        // A window of 0: BLAKE3 every time, nothing recorded.
        let always = RecentlyVerified::new(Duration::ZERO);
        assert!(read(&always).is_err() && read(&always).is_err());
        assert_eq!(always.counts(), (2, 0));
        assert!(always.lock().map.is_empty());
        drop(dir);
    }
}
