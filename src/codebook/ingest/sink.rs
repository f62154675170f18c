//! [`ChunkSink`]: the end of the safetensors stream reader. Cuts every tensor into chunks of at
//! most [`CHUNK_BYTES`], checks float tensors for NaN/inf, and writes each chunk on a thread of
//! its own while the next one arrives (one chunk in flight at most). The chunks stay staged
//! and pinned until [`ChunkSink::publish`] makes them durable (an upload does so before it
//! takes the codebook's lock) and [`ChunkSink::commit`] references them; a sink dropped before
//! the commit discards what is staged and lets go of what is published, which the last pin
//! deletes (or the sweep at open, after a crash).
//!
//! **Compression** (`--compress zstd`; off by default). A float tensor's chunk is stored as a frame
//! of `store::codec` when that is smaller than its bytes: a delta of the chunk at the same place
//! of the same tensor in the checkpoint given by [`ChunkSink::against`] (an entry upload's is
//! the codebook's newest entry, else its base), or byte planes alone when there is none, when
//! that one is the same chunk, or when it is already [`MAX_DEPTH`] deltas deep (so that no read
//! decodes more than that many frames). Encoding runs on the chunk's writer thread, so it
//! overlaps the receipt of the next chunk. What a frame needs (its reference and theirs) is
//! pinned and leased as the upload's own chunks are and goes into the manifest's `deps`, which
//! the entry holds: deleting or evicting the entry a reference came from never breaks another.
//!
//! **One chunk, several writers.** Two uploads may write the same new chunk at once, each as a
//! delta of its own reference. Only the first stored form is kept (`ChunkStore::keeps_first`:
//! a file is renamed into place only where none is, a PUT only creates), and each upload learns
//! which form the store kept: at `stage` when it finds the chunk stored (`Staging::Found`: an
//! object store, or a file published before), at `publish` when another upload's file came
//! first (`adopt`). It then leases, pins and checks present what *that* form needs, and the
//! manifest lists those; so a manifest is built after its chunks are published. A stored form
//! whose references are already gone is replaced by the raw bytes (`stage_over`), the one
//! replacement there is, and raw needs nothing, so what any upload found needed is never more
//! than what it holds. On a store that replaces objects anyway (an S3 server ignoring
//! `If-None-Match: *`, found by a probe) frames get no reference: byte planes alone need
//! nothing, whichever form stays.
//!
//! Across replicas sharing PostgreSQL and a bucket the same holds: the bucket decides the first
//! form for every server, a form found is read from the bucket (a server caches its own bytes
//! of a chunk only when they are what is stored), and leases are rows every server's sweep
//! honours. A server's local cache may still hold a frame that another server has since
//! replaced raw, its references being gone: a read that finds a reference missing reads the
//! chunk again from the bucket (`store::Framed`).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

use crate::codebook::chunks::{Freed, Pins};
use crate::codebook::metadata::{add_refs, Change, RefDeltas};
use crate::codebook::records::{CodebookRecord, Manifest, Schema, StoredTensor};
use crate::codebook::{Error, Result, Service, CHUNK_BYTES};
use crate::math::dtype::{first_non_finite, FloatDtype};
use crate::safetensors::{Header, SafetensorsError, TensorInfo, TensorSink};
use crate::store::codec::{self, MAX_DEPTH};
use crate::store::crc::{Crc, Crc4};
use crate::store::{
    Check, ChunkId, ChunkReader, ChunkStore, Staged, Staging, StoreError, WRITE_ALIGN,
};

/// The chunks of each tensor of stored checkpoints, by name, in order of preference: what an
/// upload's chunks may be stored as deltas of.
pub type References = Vec<HashMap<String, Vec<ChunkId>>>;

/// A frame is kept only if it saves at least this fraction of the chunk's bytes: below it,
/// decoding on every read costs more than the bytes are worth.
const MIN_SAVING: f64 = 0.03;

/// The chunk being filled, kept at a [`WRITE_ALIGN`]ed address so that the chunk store can
/// write it as it is (direct I/O) rather than copy it first.
#[derive(Default)]
struct ChunkBuf {
    /// Padding up to the aligned address, then the chunk's bytes; allocated once, at first use,
    /// with room for a whole chunk so it never moves.
    mem: Vec<u8>,
    start: usize,
}

impl ChunkBuf {
    fn bytes(&self) -> &[u8] {
        &self.mem[self.start..]
    }

    fn len(&self) -> usize {
        self.mem.len() - self.start
    }

    fn extend(&mut self, data: &[u8]) {
        if self.mem.capacity() == 0 {
            self.mem = Vec::with_capacity(CHUNK_BYTES + WRITE_ALIGN);
            let addr = self.mem.as_ptr() as usize;
            self.start = addr.next_multiple_of(WRITE_ALIGN) - addr;
            self.mem.resize(self.start, 0);
        }
        debug_assert!(self.len() + data.len() <= CHUNK_BYTES);
        self.mem.extend_from_slice(data);
    }

    fn clear(&mut self) {
        self.mem.truncate(self.start);
    }
}

/// A chunk being staged by a thread of its own, handing its buffer back when done, with the
/// chunks it needs to be read (see [`write_chunk`]).
type Writing = std::thread::JoinHandle<(std::result::Result<Written, StoreError>, ChunkBuf)>;

/// A chunk staged by [`write_chunk`].
struct Written {
    staged: Staged,
    /// What its stored form needs to be read.
    deps: Vec<ChunkId>,
    /// The bytes it takes in the store.
    stored: u64,
    /// The CRC of the bytes, taken where a file was written and reads are recorded (see
    /// `store::RecentlyVerified::note_written`).
    crc: Option<Crc>,
}

/// How a chunk may be encoded: its element width and the reference chosen for it, if any
/// (pinned, with what it needs, by the sink).
struct Encoding {
    width: usize,
    reference: Option<(ChunkId, Vec<ChunkId>)>,
}

/// Stages chunk `id` (`data`): as a frame when `encoding` makes one smaller by [`MIN_SAVING`],
/// else as it is. An existing chunk is not written again, and what its stored form needs comes
/// back with it, whatever this server's `--compress`. With `take_crc`, a chunk written into a
/// file comes back with the CRC of `data`.
fn write_chunk(
    store: &dyn ChunkStore,
    id: &ChunkId,
    data: &[u8],
    encoding: Option<Encoding>,
    take_crc: bool,
) -> std::result::Result<Written, StoreError> {
    let frame = match encoding {
        Some(enc) if !store.contains(id)? => encode(store, data, &enc)?,
        _ => None,
    };
    let staged = match &frame {
        Some(f) => store.stage_frame(id, f)?,
        None => store.stage(id, data)?,
    };
    if staged.how == Staging::Found {
        // Stored before, or by another upload since `contains` was asked: its form, not this
        // one, is what is read.
        return found(store, id, data, staged, take_crc);
    }
    let crc = crc_of(take_crc, &staged, data);
    Ok(match frame {
        Some(f) => Written {
            staged,
            deps: codec::parse(&f).map(|i| i.deps).unwrap_or_default(),
            stored: f.len() as u64,
            crc,
        },
        None => Written {
            staged,
            deps: Vec::new(),
            stored: data.len() as u64,
            crc,
        },
    })
}

/// Chunk `id` (`data`) as the store has it, with what its stored form needs; one whose
/// references are gone (a frame an upload left that never committed, its references swept
/// since) is written again as it is.
fn found(
    store: &dyn ChunkStore,
    id: &ChunkId,
    data: &[u8],
    staged: Staged,
    take_crc: bool,
) -> std::result::Result<Written, StoreError> {
    let deps = store.deps(id)?;
    for d in &deps {
        if !store.contains(d)? {
            let staged = store.stage_over(id, data)?;
            return Ok(Written {
                crc: crc_of(take_crc, &staged, data),
                staged,
                deps: Vec::new(),
                stored: data.len() as u64,
            });
        }
    }
    Ok(Written {
        staged,
        deps,
        stored: store.stored_len(id)?,
        crc: None,
    })
}

/// The CRC of `data`, with `take_crc` and where `staged` wrote a file: what the chunk's first
/// read from the disk compares (an object store's chunks have no read-back, and their first
/// read hashes them).
fn crc_of(take_crc: bool, staged: &Staged, data: &[u8]) -> Option<Crc> {
    (take_crc && staged.tmp.is_some()).then(|| Crc4::of(data))
}

/// The frame `enc` makes of `data` when it saves [`MIN_SAVING`], or None.
fn encode(
    store: &dyn ChunkStore,
    data: &[u8],
    enc: &Encoding,
) -> std::result::Result<Option<Vec<u8>>, StoreError> {
    let loaded = match &enc.reference {
        Some((rid, _)) => Some(store.load(rid)?),
        None => None,
    };
    let reference = match (&enc.reference, &loaded) {
        (Some((rid, deps)), Some(bytes)) if bytes.as_ref().as_ref().len() == data.len() => {
            Some(codec::Reference {
                id: *rid,
                bytes: bytes.as_ref().as_ref(),
                deps,
            })
        }
        _ => None,
    };
    let mut frame = codec::encode(data, enc.width, reference.as_ref());
    let worth = |f: &[u8]| (f.len() as f64) <= data.len() as f64 * (1.0 - MIN_SAVING);
    if reference.is_some() && !worth(&frame) {
        // Moved too far from the reference: byte planes alone may still pay.
        frame = codec::encode(data, enc.width, None);
    }
    Ok(worth(&frame).then_some(frame))
}

/// Cuts tensors into chunks and writes them as they arrive.
pub struct ChunkSink {
    svc: Arc<Service>,
    schema: Option<Arc<Schema>>,
    pins: Pins,
    buf: ChunkBuf,
    /// Element offset of `buf` within the current tensor (for NaN messages).
    buf_start: u64,
    tensors: Vec<StoredTensor>,
    raw_header: Option<ChunkId>,
    raw_header_bytes: u64,
    /// The distinct chunks written or reused, with their sizes.
    chunk_sizes: BTreeMap<ChunkId, u64>,
    /// Written but not yet durable: published together before the commit.
    staged: Vec<Staged>,
    /// The chunks this upload wrote (not those the store had), once published.
    written: Vec<ChunkId>,
    /// The CRCs of the chunks written and not yet published (see `Written::crc`).
    crcs: HashMap<ChunkId, Crc>,
    /// The last chunk cut from a tensor, on its way to the store: the disk writes it while the next one is
    /// received, checked and hashed.
    writing: Option<Writing>,
    /// The buffer of the last chunk written, for the next one but one.
    spare: ChunkBuf,
    /// The checkpoint whose chunks this upload's may be deltas of (see the module's doc).
    against: Option<Arc<References>>,
    /// What the stored form of each chunk written or found needs, where it needs something
    /// (see [`Manifest::deps`]): the form the store kept, which may be another upload's.
    deps: BTreeMap<ChunkId, Vec<ChunkId>>,
    /// The typed error behind the last `SafetensorsError::Sink` this sink returned: the stream
    /// reader only carries a message, and a full disk (507) must not turn into a 422.
    failed: Option<Error>,
    /// The chunk store or the metadata could not be reached: nothing more is written, the rest
    /// of the body is read (so the client gets the answer, not a broken pipe) and the error is
    /// the upload's at [`ChunkSink::publish`].
    unavailable: Option<Error>,
}

impl ChunkSink {
    pub fn new(svc: Arc<Service>, schema: Option<Arc<Schema>>) -> ChunkSink {
        let pins = svc.pins();
        ChunkSink {
            svc,
            schema,
            pins,
            buf: ChunkBuf::default(),
            buf_start: 0,
            tensors: Vec::new(),
            raw_header: None,
            raw_header_bytes: 0,
            chunk_sizes: BTreeMap::new(),
            staged: Vec::new(),
            written: Vec::new(),
            crcs: HashMap::new(),
            writing: None,
            spare: ChunkBuf::default(),
            against: None,
            deps: BTreeMap::new(),
            failed: None,
            unavailable: None,
        }
    }

    /// Stores the float chunks to come as deltas of `refs`'s where that is smaller (and in byte
    /// planes alone where there is none), when the server compresses.
    pub fn against(&mut self, refs: Option<Arc<References>>) {
        self.against = refs;
    }

    /// Keeps `e` for [`super::CheckpointIngest`] and hands the stream reader its message.
    fn sink_err(&mut self, e: Error) -> SafetensorsError {
        let msg = e.to_string();
        self.failed = Some(e);
        SafetensorsError::Sink(msg)
    }

    /// The typed error behind the last `SafetensorsError::Sink` this sink returned, if any.
    pub(super) fn take_failure(&mut self) -> Option<Error> {
        self.failed.take()
    }

    pub(super) fn svc(&self) -> &Arc<Service> {
        &self.svc
    }

    /// The schema the next checkpoint's tensors are checked against as its header arrives.
    pub(super) fn expect_schema(&mut self, schema: Arc<Schema>) {
        self.schema = Some(schema);
    }

    /// The manifest of the checkpoint received, once the stream reader has finished. Its
    /// chunks are published first: which form of each the store keeps, and so what the
    /// manifest must hold, is known only then (see `adopt`).
    pub(super) fn take_manifest(&mut self) -> Result<Manifest> {
        self.wait_for_write()?;
        if self.unavailable.is_none() {
            self.publish_staged()?;
        }
        let header = self
            .raw_header
            .take()
            .ok_or_else(|| Error::InvalidSafetensors("the checkpoint has no header".into()))?;
        let tensors = std::mem::take(&mut self.tensors);
        let chunks = tensors.iter().flat_map(|t| &t.chunks).chain([&header]);
        let deps: BTreeSet<ChunkId> = chunks
            .filter_map(|c| self.deps.get(c))
            .flatten()
            .copied()
            .collect();
        Ok(Manifest {
            header,
            header_bytes: self.raw_header_bytes,
            tensors,
            files: None,
            deps: deps.into_iter().collect(),
        })
    }

    /// The references the stored forms of `chunks` need, for chunks a manifest lists outside
    /// its tensors (side files, a header built by the server). Publishes what is staged first:
    /// which form of a chunk the store keeps is known only then (see `adopt`).
    pub(super) fn deps_of(&mut self, chunks: &[ChunkId]) -> Result<Vec<ChunkId>> {
        self.wait_for_write()?;
        if self.unavailable.is_none() {
            self.publish_staged()?;
        }
        let deps = chunks.iter().filter_map(|c| self.deps.get(c)).flatten();
        Ok(deps.copied().collect())
    }

    /// Writes `data` as a chunk (pinned until this upload ends) and returns its id. It becomes
    /// durable and visible at [`ChunkSink::publish`].
    pub fn put_chunk(&mut self, data: &[u8]) -> Result<ChunkId> {
        let id = ChunkId::of(data);
        self.wait_for_write()?;
        if self.claim(id, data.len())? {
            let take_crc = self.svc.recent.keeps_records();
            match write_chunk(self.svc.chunks(), &id, data, None, take_crc) {
                Ok(w) => self.written(w, data)?,
                Err(e) => self.hold_back(e.into())?,
            }
        }
        Ok(id)
    }

    /// Keeps the error of an engine that cannot be reached for the end of the upload (see
    /// `unavailable`); any other error is the upload's now.
    fn hold_back(&mut self, e: Error) -> Result<()> {
        match e {
            Error::MetadataUnavailable(_) | Error::ChunksUnavailable(_) => {
                self.unavailable.get_or_insert(e);
                Ok(())
            }
            e => Err(e),
        }
    }

    /// Pins chunk `id` of `len` bytes for this upload; true when it still has to be written
    /// (neither this upload nor the store has it). Call with no write in flight, so that the
    /// free-space check counts every byte written so far.
    fn claim(&mut self, id: ChunkId, len: usize) -> Result<bool> {
        if self.chunk_sizes.contains_key(&id) {
            return Ok(false);
        }
        if self.unavailable.is_some() {
            return Ok(false);
        }
        // Before the store is asked whether it has the chunk: what it answers holds until the
        // commit.
        if let Err(e) = self.svc.lease(&id, len as u64) {
            self.hold_back(e)?;
            return Ok(false);
        }
        // Listed now, so that its lease ends with this upload whatever happens next.
        self.chunk_sizes.insert(id, len as u64);
        if let Err(e) = self.svc.ensure_room_for(&id, len as u64) {
            self.hold_back(e)?;
            return Ok(false);
        }
        self.pins.add(id);
        Ok(true)
    }

    /// Pins chunks this upload references without writing them (a parent's), until its
    /// commit holds a reference.
    pub(super) fn hold(&mut self, ids: &[ChunkId]) {
        self.pins.extend(ids);
    }

    /// Adds a reference to each of `ids`, with its bytes as this upload wrote (or found) it;
    /// a chunk inherited from a parent is already referenced, and the metadata knows its size.
    pub(super) fn reference(&self, deltas: &mut RefDeltas, ids: &[ChunkId]) {
        let sized = ids
            .iter()
            .map(|id| (*id, self.chunk_sizes.get(id).copied().unwrap_or(0)));
        add_refs(deltas, sized, 1);
    }

    /// Waits for the chunk in flight, if any, and keeps its buffer as the spare.
    fn wait_for_write(&mut self) -> Result<()> {
        let Some(writing) = self.writing.take() else {
            return Ok(());
        };
        let (staged, mut buf) = writing
            .join()
            .map_err(|_| Error::Internal("a chunk writer thread panicked".into()))?;
        let done = match staged {
            Ok(w) => self.written(w, buf.bytes()),
            Err(e) => self.hold_back(e.into()),
        };
        buf.clear();
        self.spare = buf;
        done
    }

    /// Takes chunk `w` (`data`) as this upload's, holding what its stored form needs. A frame
    /// found stored whose references went meanwhile (left by an upload that never committed)
    /// is written again as it is.
    fn written(&mut self, mut w: Written, data: &[u8]) -> Result<()> {
        if self.hold_needed(&w.deps)?.is_some() {
            let staged = self.svc.chunks().stage_over(&w.staged.id, data)?;
            w = Written {
                crc: crc_of(self.svc.recent.keeps_records(), &staged, data),
                staged,
                deps: Vec::new(),
                stored: data.len() as u64,
            };
        }
        if let Some(crc) = w.crc {
            self.crcs.insert(w.staged.id, crc);
        }
        self.chunk_sizes.insert(w.staged.id, w.stored);
        if !w.deps.is_empty() {
            self.deps.insert(w.staged.id, w.deps);
        }
        self.staged.push(w.staged);
        Ok(())
    }

    /// Takes the stored form of chunk `id`, which another upload published between this one's
    /// stage and publish, in place of this upload's: holds what that form needs and lists it
    /// instead (what this upload's own frame needed stays held until the upload ends, but the
    /// manifest lists only what the stored form needs). A form whose references are gone
    /// already (its writer failed before its commit, and they were swept) cannot be kept, and
    /// this upload's bytes of the chunk are no longer at hand to write it again: the upload
    /// fails, and sent again it finds the chunk stored and writes it raw.
    fn adopt(&mut self, id: ChunkId) -> Result<()> {
        let chunks = self.svc.chunks();
        let (deps, stored) = (chunks.deps(&id)?, chunks.stored_len(&id)?);
        if let Some(gone) = self.hold_needed(&deps)? {
            return Err(Error::ChunksUnavailable(format!(
                "another upload stored chunk {id} of this one at the same moment and went away \
                 before its commit, taking chunk {gone} that its stored form needs; send the \
                 upload again"
            )));
        }
        self.chunk_sizes.insert(id, stored);
        match deps.is_empty() {
            true => self.deps.remove(&id),
            false => self.deps.insert(id, deps),
        };
        Ok(())
    }

    /// Holds `deps`, which a chunk of this upload may need to be read, until the commit
    /// references them: pinned and leased, then checked present (a reference released
    /// meanwhile by another upload that failed would leave its frame unreadable). Only what a
    /// stored chunk does need goes into the manifest (`written`), so the same content makes
    /// the same manifest. Returns one that is missing, if any.
    fn hold_needed(&mut self, deps: &[ChunkId]) -> Result<Option<ChunkId>> {
        let fresh: Vec<ChunkId> = deps
            .iter()
            .filter(|d| !self.chunk_sizes.contains_key(d))
            .copied()
            .collect();
        for d in fresh {
            let bytes = match self.svc.chunks().stored_len(&d) {
                Ok(bytes) => bytes,
                Err(StoreError::MissingChunk(_)) => return Ok(Some(d)),
                Err(e) => return Err(e.into()),
            };
            self.svc.lease(&d, bytes)?;
            self.pins.add(d);
            if !self.svc.chunks().contains(&d)? {
                // Not this upload's to hold: were it listed, a chunk of the upload with these
                // bytes would be taken as written.
                self.svc.end_leases(&[d]);
                return Ok(Some(d));
            }
            self.chunk_sizes.insert(d, bytes);
        }
        Ok(None)
    }

    /// How chunk `j` of tensor `index` may be encoded, its reference (if any) held.
    fn encoding(&mut self, index: usize, j: usize, id: &ChunkId) -> Result<Option<Encoding>> {
        let t = &self.tensors[index].info;
        let width = match FloatDtype::from_safetensors_name(&t.dtype) {
            Some(dt) if self.svc.limits.compress => dt.size(),
            _ => return Ok(None),
        };
        // Deltas only where the first stored form of a chunk stays (see `ChunkStore`); a store
        // that cannot say now gets byte planes, which need nothing.
        let deltas = self.svc.chunks().keeps_first().unwrap_or(false);
        let candidates: Vec<ChunkId> = self
            .against
            .iter()
            .filter(|_| deltas)
            .flat_map(|refs| refs.iter())
            .filter_map(|refs| refs.get(&t.name)?.get(j).copied())
            .filter(|r| r != id)
            .collect();
        for rid in candidates {
            // Pinned before it is read, and checked present after: then it stays for this
            // upload.
            self.pins.add(rid);
            let chunks = self.svc.chunks();
            if !chunks.contains(&rid)? {
                continue;
            }
            // A pin does not stop a shared metadata's sweep that already chose the chunk: it
            // may go before the lease below, and is passed over then.
            let deps = match chunks.deps(&rid) {
                Ok(deps) => deps,
                Err(StoreError::MissingChunk(_)) => continue,
                Err(e) => return Err(e.into()),
            };
            if deps.len() >= MAX_DEPTH {
                continue;
            }
            let mut all = vec![rid];
            all.extend_from_slice(&deps);
            // A reference released meanwhile (its entry evicted) may have lost what it needs.
            if self.hold_needed(&all)?.is_some() {
                continue;
            }
            // Each link needs the ones after it, should a chunk of this upload be one of them.
            for (k, link) in all.iter().enumerate().filter(|(k, _)| k + 1 < all.len()) {
                self.deps
                    .entry(*link)
                    .or_insert_with(|| all[k + 1..].to_vec());
            }
            return Ok(Some(Encoding {
                width,
                reference: Some((rid, deps)),
            }));
        }
        Ok(Some(Encoding {
            width,
            reference: None,
        }))
    }

    /// Makes every chunk written so far durable and visible: called right before the commit
    /// that references them.
    pub fn publish(&mut self) -> Result<()> {
        self.wait_for_write()?;
        if let Some(e) = self.unavailable.take() {
            return Err(e);
        }
        self.publish_staged()
    }

    /// Publishes what is staged, and takes the stored form of each chunk another upload
    /// published first (`adopt`).
    fn publish_staged(&mut self) -> Result<()> {
        let staged = std::mem::take(&mut self.staged);
        let written = staged.iter().filter(|s| s.tmp.is_some()).map(|s| s.id);
        let mut written: Vec<ChunkId> = written.collect();
        // A check recorded for an earlier file of the same chunk (since removed) does not
        // vouch for this one. Its first read, the read-back below, compares the CRC of the
        // bytes this upload hashed. (A chunk another upload's file turns out to hold, see
        // `adopt`, gets the same pending record: one CRC more.) Where records are kept every
        // file written has its CRC; one without would get 0, which its bytes fail but for a
        // chance of 2^-128, and so BLAKE3 on its first read.
        let crcs: Vec<(ChunkId, Crc)> = written
            .iter()
            .map(|id| (*id, self.crcs.remove(id).unwrap_or_default()))
            .collect();
        self.svc.recent.note_writing(&crcs);
        let published = self.svc.chunks().publish(staged);
        self.svc.recent.note_written(&crcs);
        let found = published?;
        for id in &found {
            self.adopt(*id)?;
        }
        written.retain(|id| !found.contains(id));
        self.written.extend(written);
        Ok(())
    }

    /// Publishes every chunk written so far and commits `change` with `record` (see
    /// `Service::commit`): the end of every upload. Returns the bytes stored for the first
    /// time and the chunks it freed.
    pub(super) fn commit(
        &mut self,
        record: &mut CodebookRecord,
        change: Change,
    ) -> Result<(u64, Freed<'_>)> {
        self.publish()?;
        self.svc.ensure_room(0)?;
        self.svc.commit(record, change)
    }

    /// After the commit: reads the chunks this upload wrote back from the store, on a thread
    /// of its own, comparing the CRC this upload took of each (see `store::RecentlyVerified`).
    /// Direct-I/O writes leave them out of the page cache, and the next merge usually includes
    /// the newest checkpoint: this brings them in and records the check, off the upload's
    /// path. A mismatch means the disk gave back other bytes than were written: it is logged
    /// here, and every read fails the same way until the entry is deleted.
    pub fn read_back(mut self) {
        let ids = std::mem::take(&mut self.written);
        if ids.is_empty() {
            return;
        }
        let svc = self.svc.clone();
        // Best effort: without a thread the chunks are checked by their first merge instead.
        let _ = std::thread::Builder::new().spawn(move || {
            for id in ids {
                let read = ChunkReader::open(svc.chunks(), &id, Check::Recent(&svc.recent));
                match read.and_then(|r| r.whole()) {
                    // Deleted or evicted meanwhile: nothing to warm.
                    Ok(_) | Err(StoreError::MissingChunk(_)) => {}
                    Err(e) => {
                        tracing::error!(chunk = %id, error = %e, "a chunk read back after its upload failed")
                    }
                }
            }
        });
    }

    fn flush(&mut self, index: usize) -> Result<()> {
        if self.buf.len() == 0 {
            return Ok(());
        }
        let t = &self.tensors[index].info;
        if let Some(dt) = FloatDtype::from_safetensors_name(&t.dtype) {
            if let Some(i) = first_non_finite(dt, self.buf.bytes()) {
                return Err(Error::NonFinite(format!(
                    "tensor `{}` has a NaN or infinite value at element {}; checkpoints must be finite",
                    t.name,
                    self.buf_start + i as u64
                )));
            }
            self.buf_start += (self.buf.len() / dt.size()) as u64;
        }
        let id = ChunkId::of(self.buf.bytes());
        let j = self.tensors[index].chunks.len();
        self.tensors[index].chunks.push(id);
        self.wait_for_write()?;
        if !self.claim(id, self.buf.len())? {
            self.buf.clear();
            return Ok(());
        }
        let encoding = self.encoding(index, j, &id)?;
        let buf = std::mem::replace(&mut self.buf, std::mem::take(&mut self.spare));
        let svc = self.svc.clone();
        let take_crc = svc.recent.keeps_records();
        let writing = std::thread::Builder::new()
            .name("chunk-writer".into())
            .spawn(move || {
                (
                    write_chunk(svc.chunks(), &id, buf.bytes(), encoding, take_crc),
                    buf,
                )
            })
            .map_err(|e| Error::Internal(format!("starting a chunk writer thread: {e}")))?;
        self.writing = Some(writing);
        Ok(())
    }
}

impl Drop for ChunkSink {
    fn drop(&mut self) {
        // Whatever was staged and not published belongs to an upload that did not commit.
        let _ = self.wait_for_write();
        let staged = std::mem::take(&mut self.staged);
        self.svc.chunks().discard(staged);
        // Committed, references hold them now; if not, they are garbage.
        let leased: Vec<ChunkId> = self.chunk_sizes.keys().copied().collect();
        self.svc.end_leases(&leased);
    }
}

impl TensorSink for ChunkSink {
    fn header(
        &mut self,
        header: &Header,
        raw_header: &[u8],
    ) -> std::result::Result<(), SafetensorsError> {
        if let Some(schema) = &self.schema {
            for t in &header.tensors {
                if let Err(m) = schema.check_tensor(t) {
                    return Err(self.sink_err(Error::SchemaMismatch(m)));
                }
            }
        }
        let id = self.put_chunk(raw_header).map_err(|e| self.sink_err(e))?;
        self.raw_header = Some(id);
        self.raw_header_bytes = raw_header.len() as u64;
        self.tensors = header
            .tensors
            .iter()
            .map(|t| StoredTensor {
                info: t.clone(),
                chunks: Vec::new(),
            })
            .collect();
        Ok(())
    }

    fn tensor_data(
        &mut self,
        index: usize,
        _tensor: &TensorInfo,
        mut bytes: &[u8],
    ) -> std::result::Result<(), SafetensorsError> {
        while !bytes.is_empty() {
            let room = CHUNK_BYTES - self.buf.len();
            let take = room.min(bytes.len());
            self.buf.extend(&bytes[..take]);
            bytes = &bytes[take..];
            if self.buf.len() == CHUNK_BYTES {
                self.flush(index).map_err(|e| self.sink_err(e))?;
            }
        }
        Ok(())
    }

    fn tensor_end(
        &mut self,
        index: usize,
        _tensor: &TensorInfo,
    ) -> std::result::Result<(), SafetensorsError> {
        self.flush(index).map_err(|e| self.sink_err(e))?;
        self.buf_start = 0;
        Ok(())
    }
}
