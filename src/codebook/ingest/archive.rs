//! `PUT .../archive`: a codebook created from an archive (the layout is in
//! `codebook::archive`). Members are checked as they arrive, in the order the layout fixes:
//! the descriptor first (format, version, config, counts), then the base, then each entry's
//! record, fingerprint and checkpoint, seqs ascending below the descriptor's next seq. The
//! checkpoints go through the same stream reader and chunk sink as any upload (one sink for
//! the whole archive, so chunks shared between entries are written once), against the
//! schema the first of them fixes. A checkpoint directory's files (version 2) go through a
//! [`Received`] on that sink, as the parts of a multipart upload do: the listing in the
//! descriptor before them says which are shards and in what order they come, and every rule
//! of a directory upload holds (file names, duplicates, the index against the shards, the
//! side-file limits), broken ones answered `invalid_archive`. Nothing is visible until
//! [`ArchiveImport::finish`]: one commit creates the codebook with every entry, and an
//! archive refused at any point leaves only unreferenced chunks, which its pins' drop
//! deletes.

use std::sync::Arc;

use super::files::{Received, MAX_FILES, MAX_SIDE_BYTES, MAX_SIDE_FILE_BYTES};
use super::parts;
use super::schema::{check_or_fix, SchemaFix};
use super::{CheckpointIngest, ChunkSink};
use crate::codebook::archive::tar::{self, Member, TarError, Visitor};
use crate::codebook::archive::{
    entry_member, file_member, Descriptor, EntryDescriptor, EntryPart, FileList, BASE, BASE_FOLDER,
    DESCRIPTOR, FORMAT, VERSION, VERSION_ONE_FILE,
};
use crate::codebook::codebooks::validate_name;
use crate::codebook::metadata::{Added, Change};
use crate::codebook::records::{json, CodebookRecord, EntryRecord, Manifest, Schema};
use crate::codebook::state::State;
use crate::codebook::{time, Codebook, Error, Result, Service};
use crate::math::projection::PROJECTION_VERSION;
use crate::store::ChunkId;

/// Largest `codebook.json` read (a config is a few hundred bytes).
const MAX_DESCRIPTOR_BYTES: u64 = 1 << 20;

/// Largest next seq read: seqs start at 1 and count uploads, and this is far above any a
/// server reaches (one upload a nanosecond for a century), with room for the next seqs
/// below `i64::MAX` (PostgreSQL stores them as bigint).
const MAX_NEXT_SEQ: u64 = 1 << 62;

/// How many times longer than the bytes an upload sent the server may write its metadata back:
/// it writes numbers out (`1e15` as `1000000000000000.0`, 4.5 times as long) and nothing else
/// longer, so an archive's metadata is held to this many times the upload limit.
const METADATA_REWRITTEN: usize = 5;

/// What an import made: the codebook's name, its entries and the bytes it stored for the
/// first time.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Imported {
    pub name: String,
    pub entries: u64,
    pub logical_bytes: u64,
    pub stored_bytes: u64,
}

/// One `PUT .../archive`: fed the body in pieces, then finished.
pub struct ArchiveImport {
    reader: tar::Reader,
    at: Importing,
}

/// Where the import is in the archive's layout.
enum Next {
    Descriptor,
    /// The base (when the descriptor promised one), an entry's record or the end.
    BaseOrEntry,
    /// The given part of entry `seq`, whose record came.
    Part(u64, EntryPart),
    /// File `at` of the listed checkpoint directory of entry `seq` (None: of the base).
    File(Option<u64>, usize),
    Finished,
}

/// The member being read.
enum Reading {
    Small {
        name: String,
        bytes: Vec<u8>,
    },
    Checkpoint(Box<CheckpointIngest>),
    /// A file of the directory being received (a shard when true).
    File {
        name: String,
        shard: bool,
    },
}

/// A checkpoint directory being received: its listing, the parts so far, and their bytes.
struct DirIn {
    list: FileList,
    received: Received,
    bytes: u64,
    side_bytes: u64,
}

/// An entry whose record and fingerprint arrived, waiting for its checkpoint.
struct Pending {
    described: EntryDescriptor,
    fingerprint: Vec<f32>,
}

struct Importing {
    svc: Arc<Service>,
    name: String,
    /// Largest checkpoint accepted (the server's limit for one upload).
    max_checkpoint_bytes: u64,
    next: Next,
    descriptor: Option<Descriptor>,
    reading: Option<Reading>,
    /// The one sink every checkpoint goes into (None while a checkpoint has it).
    sink: Option<ChunkSink>,
    schema: Option<SchemaFix>,
    base: Option<(ChunkId, Manifest)>,
    pending: Option<Pending>,
    dir: Option<DirIn>,
    added: Vec<Added>,
}

impl ArchiveImport {
    pub fn new(svc: &Arc<Service>, name: &str, max_checkpoint_bytes: u64) -> Result<ArchiveImport> {
        validate_name(name)?;
        let at = Importing {
            svc: svc.clone(),
            name: name.to_string(),
            max_checkpoint_bytes,
            next: Next::Descriptor,
            descriptor: None,
            reading: None,
            sink: Some(ChunkSink::new(svc.clone(), None)),
            schema: None,
            base: None,
            pending: None,
            dir: None,
            added: Vec::new(),
        };
        at.refuse_existing()?;
        Ok(ArchiveImport {
            reader: tar::Reader::default(),
            at,
        })
    }

    pub fn feed(&mut self, data: &[u8]) -> Result<()> {
        self.reader.feed(data, &mut self.at)
    }

    /// The body ended: checks the archive is whole and creates the codebook.
    pub fn finish(self) -> Result<Imported> {
        self.reader.finish().map_err(Error::from)?;
        self.at.commit()
    }
}

impl From<TarError> for Error {
    fn from(e: TarError) -> Error {
        Error::InvalidArchive(e.0)
    }
}

fn invalid(msg: String) -> Error {
    Error::InvalidArchive(msg)
}

impl Visitor for Importing {
    type Error = Error;

    fn start(&mut self, m: &Member) -> Result<()> {
        if let Next::File(owner, at) = self.next {
            return self.file_start(m, owner, at);
        }
        let checkpoint = match (&self.next, m.name.as_str()) {
            (Next::Descriptor, DESCRIPTOR) => self.small_ok(m, MAX_DESCRIPTOR_BYTES)?,
            (Next::BaseOrEntry, _) if self.awaiting_base() && self.base_is_directory() => {
                self.next = Next::File(None, 0);
                return self.file_start(m, None, 0);
            }
            (Next::BaseOrEntry, BASE) if self.awaiting_base() => true,
            (Next::BaseOrEntry, _) if self.awaiting_base() => {
                return Err(invalid(format!(
                    "`{}` comes where the archive's `{BASE}` should (its {DESCRIPTOR} says it has a base)",
                    m.name
                )))
            }
            (Next::BaseOrEntry, name) => match entry_member(name) {
                Some((_, EntryPart::Entry)) => self.small_ok(m, self.max_entry_json())?,
                _ => return Err(self.out_of_order(m)),
            },
            (Next::Part(seq, part), name) if entry_member(name) == Some((*seq, *part)) => {
                match part {
                    EntryPart::Fingerprint => self.small_ok(m, self.fingerprint_bytes())?,
                    _ => true,
                }
            }
            _ => return Err(self.out_of_order(m)),
        };
        self.reading = Some(if checkpoint {
            self.check_checkpoint_size(m)?;
            let mut sink = self
                .sink
                .take()
                .expect("the sink is back between checkpoints");
            if let Some(fix) = &self.schema {
                sink.expect_schema(fix.schema());
            }
            Reading::Checkpoint(Box::new(CheckpointIngest::into_sink(sink)))
        } else {
            Reading::Small {
                name: m.name.clone(),
                bytes: Vec::with_capacity(m.size as usize),
            }
        });
        Ok(())
    }

    fn data(&mut self, bytes: &[u8]) -> Result<()> {
        match self.reading.as_mut().expect("data comes inside a member") {
            Reading::Small { bytes: b, .. } => {
                b.extend_from_slice(bytes);
                Ok(())
            }
            Reading::Checkpoint(c) => c.feed(bytes),
            Reading::File { name, shard } => {
                let dir = self.dir.as_mut().expect("a directory is open");
                let fed = match shard {
                    true => dir.received.checkpoint_data(bytes),
                    false => dir.received.file_data(bytes),
                };
                fed.map_err(|e| in_archive(name, e))
            }
        }
    }

    fn end(&mut self) -> Result<()> {
        match self.reading.take().expect("a member ends after it starts") {
            Reading::Small { name, bytes } => self.small_member(&name, &bytes),
            Reading::Checkpoint(c) => self.checkpoint_member(*c),
            Reading::File { name, shard } => self.file_end(&name, shard),
        }
    }

    fn finished(&mut self) -> Result<()> {
        let Some(d) = &self.descriptor else {
            return Err(invalid(format!(
                "the archive is empty: it has no `{DESCRIPTOR}`"
            )));
        };
        match self.next {
            Next::BaseOrEntry if !(d.base && self.base.is_none()) => {}
            _ => {
                return Err(invalid(
                    "the archive ends in the middle of an entry or before its base".into(),
                ))
            }
        }
        if self.added.len() as u64 != d.entries {
            return Err(invalid(format!(
                "the archive holds {} entries but its {DESCRIPTOR} says {}",
                self.added.len(),
                d.entries
            )));
        }
        self.next = Next::Finished;
        Ok(())
    }
}

/// The checks and steps behind the visitor.
impl Importing {
    fn refuse_existing(&self) -> Result<()> {
        match self.svc.codebook(&self.name) {
            Ok(_) => Err(Error::CodebookExists(format!(
                "codebook `{}` already exists; import under another name, or delete it first",
                self.name
            ))),
            Err(Error::CodebookNotFound(_)) => Ok(()),
            Err(e) => Err(e),
        }
    }

    fn descriptor(&self) -> &Descriptor {
        self.descriptor
            .as_ref()
            .expect("members after the descriptor")
    }

    /// Whether the base is the next checkpoint: promised, and not read yet.
    fn awaiting_base(&self) -> bool {
        self.descriptor().base && self.base.is_none()
    }

    fn base_is_directory(&self) -> bool {
        self.descriptor().base_files.is_some()
    }

    /// The metadata as the exporting server wrote it (see [`METADATA_REWRITTEN`]).
    fn max_metadata(&self) -> usize {
        METADATA_REWRITTEN * self.svc.limits.max_metadata_bytes
    }

    fn max_entry_json(&self) -> u64 {
        // The metadata, and room for the rest of the record.
        self.max_metadata() as u64 + 4096
    }

    fn fingerprint_bytes(&self) -> u64 {
        4 * self.descriptor().config.fingerprint_dim as u64
    }

    /// A small member of at most `max` bytes (a fingerprint: exactly its size); false, as it is
    /// not a checkpoint.
    fn small_ok(&self, m: &Member, max: u64) -> Result<bool> {
        let exact = entry_member(&m.name).is_some_and(|(_, p)| p == EntryPart::Fingerprint);
        if exact && m.size != max {
            return Err(invalid(format!(
                "`{}` is {} bytes; fingerprint_dim {} needs {max} (little-endian f32)",
                m.name,
                m.size,
                max / 4
            )));
        }
        if m.size > max {
            return Err(invalid(format!(
                "`{}` is {} bytes; at most {max} are allowed",
                m.name, m.size
            )));
        }
        Ok(false)
    }

    fn check_checkpoint_size(&self, m: &Member) -> Result<()> {
        let limit = self.max_checkpoint_bytes;
        if m.size > limit {
            return Err(Error::TooLarge(format!(
                "`{}` is {} bytes, larger than the server's limit of {limit} bytes for one checkpoint",
                m.name, m.size
            )));
        }
        Ok(())
    }

    fn out_of_order(&self, m: &Member) -> Error {
        let expected = match &self.next {
            Next::Descriptor => format!("`{DESCRIPTOR}` first"),
            Next::BaseOrEntry => "an entry's `entries/{seq}/entry.json` or the end".to_string(),
            Next::Part(seq, part) => format!("`{}`", part.member(*seq)),
            Next::File(owner, at) => match self.listing(*owner).members().nth(*at) {
                Some((file, _)) => format!("`{}` (as its listing says)", file_member(*owner, file)),
                None => "the next listed file".to_string(),
            },
            Next::Finished => "nothing".to_string(),
        };
        invalid(format!(
            "unexpected member `{}`: the archive should have {expected} there (see the archive layout in api/README.md)",
            m.name
        ))
    }

    fn small_member(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        match self.next {
            Next::Descriptor => {
                let mut d = self.parse_descriptor(bytes)?;
                if let Some(schema) = d.schema.take() {
                    let sink = self
                        .sink
                        .as_mut()
                        .expect("no checkpoint before the descriptor");
                    self.schema = Some(SchemaFix::store(schema, sink)?);
                }
                self.descriptor = Some(d);
                self.next = Next::BaseOrEntry;
            }
            Next::Part(seq, EntryPart::Fingerprint) => {
                let fingerprint = match parts::vector(name, bytes, true)? {
                    parts::FingerprintPart::Fingerprint(z)
                    | parts::FingerprintPart::Features(z) => z,
                };
                let pending = self
                    .pending
                    .as_mut()
                    .expect("a fingerprint follows its record");
                pending.fingerprint = fingerprint;
                self.next = match pending.described.files {
                    Some(_) => Next::File(Some(seq), 0),
                    None => Next::Part(seq, EntryPart::Checkpoint),
                };
            }
            _ => {
                let described = self.parse_entry(name, bytes)?;
                self.next = Next::Part(described.seq, EntryPart::Fingerprint);
                self.pending = Some(Pending {
                    described,
                    fingerprint: Vec::new(),
                });
            }
        }
        Ok(())
    }

    fn parse_descriptor(&self, bytes: &[u8]) -> Result<Descriptor> {
        let d: Descriptor = serde_json::from_slice(bytes)
            .map_err(|e| invalid(format!("`{DESCRIPTOR}` is not a codebook descriptor: {e}")))?;
        if d.format != FORMAT || !(VERSION_ONE_FILE..=VERSION).contains(&d.version) {
            return Err(invalid(format!(
                "`{DESCRIPTOR}` says format `{}` version {}; this server reads `{FORMAT}` versions {VERSION_ONE_FILE} to {VERSION}",
                d.format, d.version
            )));
        }
        if let Some(list) = &d.base_files {
            if !d.base {
                return Err(invalid(format!(
                    "`{DESCRIPTOR}` lists the base's files but says there is no base"
                )));
            }
            check_list(DESCRIPTOR, "the base", d.version, list)?;
        }
        let c = &d.config;
        c.validate().map_err(Error::InvalidConfig)?;
        if c.projection_version != PROJECTION_VERSION {
            return Err(Error::InvalidConfig(format!(
                "the archive's codebook uses projection version {}; this server has version {PROJECTION_VERSION}",
                c.projection_version
            )));
        }
        check_time(DESCRIPTOR, &d.created_at)?;
        check_schema(d.schema.as_ref())?;
        if !(1..=MAX_NEXT_SEQ).contains(&d.next_seq) {
            return Err(invalid(format!(
                "`{DESCRIPTOR}` says next seq {}; seqs start at 1, and a server's stay below {MAX_NEXT_SEQ}",
                d.next_seq
            )));
        }
        if let Some(cap) = c.capacity.filter(|&cap| d.entries > cap) {
            return Err(invalid(format!(
                "the archive holds {} entries, over its codebook's capacity of {cap}",
                d.entries
            )));
        }
        // A projection the server cannot build is refused before anything is stored.
        State::new(self.record_of(&d), None, &self.svc.limits)?;
        Ok(d)
    }

    fn parse_entry(&self, name: &str, bytes: &[u8]) -> Result<EntryDescriptor> {
        let e: EntryDescriptor = serde_json::from_slice(bytes)
            .map_err(|err| invalid(format!("`{name}` is not an entry record: {err}")))?;
        let (seq, _) = entry_member(name).expect("checked at the member's start");
        if e.seq != seq {
            return Err(invalid(format!("`{name}` says seq {}", e.seq)));
        }
        let last = self.added.last().map(|a| a.entry.seq).unwrap_or(0);
        if seq <= last {
            let what = if seq == last { "twice" } else { "out of order" };
            return Err(invalid(format!(
                "entry {seq} appears {what}: entries come once each, seq ascending"
            )));
        }
        let next_seq = self.descriptor().next_seq;
        if seq >= next_seq {
            return Err(invalid(format!(
                "entry {seq} is not below the next seq {next_seq} that `{DESCRIPTOR}` gives"
            )));
        }
        parts::metadata(&json(&e.metadata), self.max_metadata())?;
        check_time(name, &e.created_at)?;
        if let Some(list) = &e.files {
            let what = format!("entry {seq}");
            check_list(name, &what, self.descriptor().version, list)?;
        }
        Ok(e)
    }

    /// A checkpoint ended: checked against the schema (the first fixes it), its manifest
    /// stored and made durable, and the sink taken back.
    fn checkpoint_member(&mut self, ingest: CheckpointIngest) -> Result<()> {
        let (manifest, mut sink) = ingest.finish()?;
        let result = self.keep_checkpoint(manifest, &mut sink);
        self.sink = Some(sink);
        result
    }

    fn keep_checkpoint(&mut self, manifest: Manifest, sink: &mut ChunkSink) -> Result<()> {
        let current = self.schema.as_ref().map(|f| f.schema());
        if let Some(fix) = check_or_fix(current.as_deref(), &manifest, sink)? {
            self.schema = Some(fix);
        }
        let id = sink.put_chunk(&json(&manifest))?;
        sink.publish()?;
        let Some(p) = self.pending.take() else {
            self.base = Some((id, manifest));
            return Ok(());
        };
        let entry = EntryRecord {
            seq: p.described.seq,
            created_at: p.described.created_at,
            metadata: p.described.metadata,
            logical_bytes: manifest.logical_bytes(),
            manifest: id,
            chunks: manifest.chunk_set(id),
            key: None,
            pinned: p.described.pinned,
        };
        self.added.push(Added {
            entry,
            fingerprint: p.fingerprint,
            digest: None,
        });
        self.next = Next::BaseOrEntry;
        Ok(())
    }

    /// The listing of the directory of the base (None) or of entry `owner`.
    fn listing(&self, owner: Option<u64>) -> &FileList {
        let list = match owner {
            None => self.descriptor().base_files.as_ref(),
            Some(_) => self
                .pending
                .as_ref()
                .and_then(|p| p.described.files.as_ref()),
        };
        list.expect("a directory's files are read after its listing")
    }

    /// File `at` of a listed directory begins: it must be the listed one, within the limits of
    /// an upload; the first opens the directory's [`Received`] on the archive's sink.
    fn file_start(&mut self, m: &Member, owner: Option<u64>, at: usize) -> Result<()> {
        let (file, shard) = match self.listing(owner).members().nth(at) {
            Some((f, shard)) if file_member(owner, f) == m.name => (f.to_string(), shard),
            _ => return Err(self.out_of_order(m)),
        };
        if at == 0 {
            let mut sink = self
                .sink
                .take()
                .expect("the sink is back between checkpoints");
            if let Some(fix) = &self.schema {
                sink.expect_schema(fix.schema());
            }
            self.dir = Some(DirIn {
                list: self.listing(owner).clone(),
                received: Received::new(self.svc.clone(), None).with_sink(sink),
                bytes: 0,
                side_bytes: 0,
            });
        }
        let max = self.max_checkpoint_bytes;
        let dir = self.dir.as_mut().expect("a directory is open");
        dir.bytes += m.size;
        if dir.bytes > max {
            return Err(Error::TooLarge(format!(
                "the files of {} are over the server's limit of {max} bytes for one checkpoint by `{}`",
                owner.map_or("the base".to_string(), |seq| format!("entry {seq}")),
                m.name
            )));
        }
        if !shard {
            dir.side_bytes += m.size;
            if m.size > MAX_SIDE_FILE_BYTES || dir.side_bytes > MAX_SIDE_BYTES {
                return Err(invalid(format!(
                    "`{}` is {} bytes: a file beside a checkpoint may have at most \
                     {MAX_SIDE_FILE_BYTES} bytes, and all of a checkpoint's at most {MAX_SIDE_BYTES}",
                    m.name, m.size
                )));
            }
        }
        let started = match shard {
            true => dir.received.checkpoint_start(Some(file)),
            false => dir.received.file_start(Some(file)),
        };
        started.map_err(|e| in_archive(&m.name, e))?;
        self.reading = Some(Reading::File {
            name: m.name.clone(),
            shard,
        });
        Ok(())
    }

    /// A directory's file ended; after its last, the directory is one checkpoint.
    fn file_end(&mut self, name: &str, shard: bool) -> Result<()> {
        let Next::File(owner, at) = self.next else {
            return Err(Error::Internal(
                "a directory's file outside a directory".into(),
            ));
        };
        let dir = self.dir.as_mut().expect("a directory is open");
        let ended = match shard {
            true => dir.received.checkpoint_end(),
            false => dir.received.file_end(),
        };
        ended.map_err(|e| in_archive(name, e))?;
        if at + 1 < dir.list.count() {
            self.next = Next::File(owner, at + 1);
            return Ok(());
        }
        let dir = self.dir.take().expect("a directory is open");
        let folder = match owner {
            None => format!("{BASE_FOLDER}/"),
            Some(seq) => file_member(Some(seq), ""),
        };
        let (manifest, mut sink) = dir.received.finish().map_err(|e| in_archive(&folder, e))?;
        let kept = self.keep_checkpoint(manifest, &mut sink);
        self.sink = Some(sink);
        if owner.is_none() {
            self.next = Next::BaseOrEntry;
        }
        kept
    }

    /// The new codebook's record, before its base and schema.
    fn record_of(&self, d: &Descriptor) -> CodebookRecord {
        CodebookRecord {
            name: self.name.clone(),
            config: d.config.clone(),
            created_at: d.created_at.clone(),
            next_seq: d.next_seq,
            schema: None,
            base: None,
            base_logical_bytes: 0,
            stored_bytes: 0,
            version: None,
        }
    }

    /// Creates the codebook with everything the archive held, in one commit.
    fn commit(mut self) -> Result<Imported> {
        if !matches!(self.next, Next::Finished) {
            return Err(invalid("the archive has no end marker".into()));
        }
        let mut sink = self.sink.take().expect("no checkpoint is open at the end");
        let mut record = self.record_of(self.descriptor.as_ref().expect("read"));
        let mut change = Change::default();
        if let Some(fix) = &self.schema {
            fix.record(&mut record, &mut change.refs);
        }
        if let Some((id, m)) = &self.base {
            record.base = Some(*id);
            record.base_logical_bytes = m.logical_bytes();
            sink.reference(&mut change.refs, &m.chunk_set(*id));
        }
        let entries: Vec<EntryRecord> = self.added.iter().map(|a| a.entry.clone()).collect();
        for e in &entries {
            sink.reference(&mut change.refs, &e.chunks);
        }
        change.added = std::mem::take(&mut self.added);
        let logical_bytes =
            entries.iter().map(|e| e.logical_bytes).sum::<u64>() + record.base_logical_bytes;
        let svc = &self.svc;
        let count = entries.len() as u64;
        // Built before the commit (its schema's chunk published, to be read), so that nothing
        // after it can fail: a committed import is always in the map and answered 201 (not a
        // 5xx for a codebook that exists on disk).
        sink.publish()?;
        let mut state = State::load(svc.chunks(), record.clone(), entries, &svc.limits)?;
        let _naming = svc.naming.lock().unwrap_or_else(|p| p.into_inner());
        if svc.known(&self.name).is_some() {
            return Err(Error::CodebookExists(format!(
                "codebook `{}` was created while the archive was read; nothing was imported",
                self.name
            )));
        }
        let (stored_bytes, freed) = match sink.commit(&mut record, change) {
            // Another server created it meanwhile (a new codebook commits onto no version).
            Err(Error::Stale(_)) => {
                return Err(Error::CodebookExists(format!(
                    "codebook `{}` was created on another server while the archive was read; nothing was imported",
                    self.name
                )))
            }
            other => other?,
        };
        drop(freed);
        state.record = record;
        svc.insert_new(Codebook::new(state));
        Ok(Imported {
            name: self.name,
            entries: count,
            logical_bytes,
            stored_bytes,
        })
    }
}

/// A directory's error as an archive's: a rule of directory uploads broken by `member`.
fn in_archive(member: &str, e: Error) -> Error {
    match e {
        Error::InvalidUpload(m) | Error::TooLarge(m) => invalid(format!("`{member}`: {m}")),
        other => other,
    }
}

/// The listing of `what`'s files in `member` (an archive of layout `version`): shards, each
/// file once, and more than one file (one shard alone is written as a single checkpoint).
fn check_list(member: &str, what: &str, version: u32, list: &FileList) -> Result<()> {
    let bad = |why: String| {
        Err(invalid(format!(
            "`{member}` lists the files of {what}: {why}"
        )))
    };
    if version == VERSION_ONE_FILE {
        return bad(format!(
            "a version {VERSION_ONE_FILE} archive has no checkpoint directories (they came with version {VERSION})"
        ));
    }
    if list.shards.is_empty() || list.count() < 2 {
        return bad("a checkpoint directory has a shard and at least one other file; a lone shard is archived as one checkpoint file".into());
    }
    if list.count() > MAX_FILES {
        return bad(format!(
            "{} files, over the limit of {MAX_FILES}",
            list.count()
        ));
    }
    let mut names = std::collections::HashSet::new();
    match list.members().find(|(f, _)| !names.insert(*f)) {
        Some((f, _)) => bad(format!("`{f}` is listed twice; each file comes once")),
        None => Ok(()),
    }
}

/// A schema as a checkpoint fixes them: each tensor named once.
fn check_schema(schema: Option<&Schema>) -> Result<()> {
    let Some(schema) = schema else {
        return Ok(());
    };
    let mut names = std::collections::HashSet::new();
    match schema.tensors.iter().find(|t| !names.insert(&t.name)) {
        Some(t) => Err(invalid(format!(
            "`{DESCRIPTOR}` has a schema that names tensor `{}` twice",
            t.name
        ))),
        None => Ok(()),
    }
}

/// A creation time as the server writes them (RFC 3339, UTC, milliseconds).
fn check_time(member: &str, t: &str) -> Result<()> {
    if time::is_rfc3339_millis(t) {
        return Ok(());
    }
    Err(invalid(format!(
        "`{member}` has created_at `{t}`; times are RFC 3339 in UTC with milliseconds, like 2026-12-18T09:00:00.000Z"
    )))
}

#[cfg(test)]
mod tests {
    #[test]
    fn metadata_written_back_stays_within_its_bound() {
        let sent = [
            "1e15",
            "-1e15",
            "1E15",
            "9e15",
            "1e-5",
            "1e-6",
            "1.5e-7",
            "5e-324",
            "0.1e1",
            "1e16",
            "1.7976931348623157e308",
            "123456789012345678901234567890",
            "\"\\u0041\\/\"",
        ];
        for sent in sent {
            let v: serde_json::Value = serde_json::from_str(sent).unwrap();
            let written = serde_json::to_string(&v).unwrap();
            assert!(
                written.len() <= super::METADATA_REWRITTEN * sent.len(),
                "{sent} -> {written}"
            );
        }
    }
}
