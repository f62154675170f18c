//! `GET .../archive`: one snapshot of a codebook streamed as an archive (see the parent
//! module for the layout). Every checkpoint is pinned before the answer starts, so the
//! archive is the snapshot's state whole; its bytes are read as they are sent.

use std::sync::Arc;

use bytes::Bytes;

use super::tar;
use super::{
    file_member, Descriptor, EntryDescriptor, EntryPart, FileList, BASE, DESCRIPTOR, FORMAT,
    VERSION, VERSION_ONE_FILE,
};
use crate::codebook::chunks::Pins;
use crate::codebook::download::CheckpointStream;
use crate::codebook::records::{f32s_to_le, json, CodebookRecord, Manifest, Schema};
use crate::codebook::snapshot::{Entries, ScoreView, Snapshot};
use crate::codebook::{Codebook, Error, Result, Service};

/// An archive ready to stream: `Content-Length` is known before the first byte.
pub struct ArchiveStream {
    pub content_length: u64,
    record: CodebookRecord,
    schema: Option<Arc<Schema>>,
    entries: Arc<Entries>,
    scores: Arc<ScoreView>,
    base: Option<Stored>,
    /// One per entry, seq ascending.
    checkpoints: Vec<Stored>,
}

/// A stored checkpoint as archive members.
enum Stored {
    /// One safetensors file.
    One(CheckpointStream),
    /// A checkpoint directory: its files in member order, with the pins that hold them all.
    Dir {
        list: FileList,
        files: Vec<CheckpointStream>,
        _pins: Pins,
    },
}

impl Stored {
    fn list(&self) -> Option<FileList> {
        match self {
            Stored::One(_) => None,
            Stored::Dir { list, .. } => Some(list.clone()),
        }
    }

    /// Its members' names and sizes, as the base (None) or entry `owner`'s checkpoint.
    fn members(&self, owner: Option<u64>) -> Vec<(String, u64)> {
        match self {
            Stored::One(c) => vec![(one_file(owner), c.content_length)],
            Stored::Dir { list, files, .. } => list
                .members()
                .zip(files)
                .map(|((file, _), f)| (file_member(owner, file), f.content_length))
                .collect(),
        }
    }
}

/// The member name of the base (None) or entry `owner`'s checkpoint stored as one file.
fn one_file(owner: Option<u64>) -> String {
    match owner {
        None => BASE.to_string(),
        Some(seq) => EntryPart::Checkpoint.member(seq),
    }
}

impl Service {
    /// Codebook `name`'s newest state as an archive, every chunk it names pinned.
    pub fn archive(self: &Arc<Self>, name: &str) -> Result<ArchiveStream> {
        let mut stream = self.read_pinned(name, true, |cb, s| self.pin_all(cb, s))?;
        let members = stream
            .members()
            .map(|(name, size)| tar::member_len(&name, size));
        stream.content_length = members.sum::<u64>() + tar::END.len() as u64;
        Ok(stream)
    }

    /// Every checkpoint of snapshot `s`, pinned; None when one was released meanwhile.
    fn pin_all(self: &Arc<Self>, cb: &Codebook, s: &Snapshot) -> Result<Option<ArchiveStream>> {
        let base = match s.record.base {
            None => None,
            Some(id) => {
                let held = || cb.read().record.base == Some(id);
                match self.pinned_manifest(id, held)? {
                    Some((m, pins)) => Some(archivable(self, &m, pins, "the base")?),
                    None => return Ok(None),
                }
            }
        };
        let mut checkpoints = Vec::with_capacity(s.entries.len());
        for (seq, e) in s.entries.iter() {
            let id = e.manifest;
            let held = || {
                let newest = cb.read();
                !newest.uncertain && newest.entries.get(seq).map(|e| e.manifest) == Some(id)
            };
            match self.pinned_manifest(id, held)? {
                Some((m, pins)) => {
                    let what = format!("entry {seq}");
                    checkpoints.push(archivable(self, &m, pins, &what)?)
                }
                None => return Ok(None),
            }
        }
        Ok(Some(ArchiveStream {
            content_length: 0,
            record: s.record.clone(),
            schema: s.schema.clone(),
            entries: s.entries.clone(),
            scores: s.scores.clone().ok_or_else(|| {
                Error::Internal("an archive read from a snapshot without fingerprints".into())
            })?,
            base,
            checkpoints,
        }))
    }
}

/// The members of a stored checkpoint (`what`): one file, or each file of a directory.
fn archivable(svc: &Arc<Service>, m: &Manifest, pins: Pins, what: &str) -> Result<Stored> {
    let Some(list) = FileList::of(m) else {
        return Ok(Stored::One(CheckpointStream::of(svc, m, pins)?));
    };
    let mut files = Vec::with_capacity(list.count());
    for (file, _) in list.members() {
        // Uploads keep file names far below the archive's bound; this guards the writer.
        if let Err(why) = tar::check_name(&file_member(Some(u64::MAX), file)) {
            return Err(Error::NotArchivable(format!(
                "{what} has a file named `{file}`, whose archive member name {why}. Pull its \
                 files with GET .../files instead"
            )));
        }
        // The directory's pins hold every file's chunks; each stream needs none of its own.
        files.push(CheckpointStream::file(svc, m, file, svc.pins())?);
    }
    Ok(Stored::Dir {
        list,
        files,
        _pins: pins,
    })
}

impl ArchiveStream {
    fn descriptor(&self) -> Vec<u8> {
        let r = &self.record;
        json(&Descriptor {
            format: FORMAT.into(),
            version: if self.has_directory() {
                VERSION
            } else {
                VERSION_ONE_FILE
            },
            config: r.config.clone(),
            created_at: r.created_at.clone(),
            next_seq: r.next_seq,
            base: self.base.is_some(),
            entries: self.entries.len() as u64,
            schema: self.schema.as_deref().cloned(),
            base_files: self.base.as_ref().and_then(Stored::list),
        })
    }

    fn has_directory(&self) -> bool {
        let dir = |s: &Stored| matches!(s, Stored::Dir { .. });
        self.base.iter().chain(&self.checkpoints).any(dir)
    }

    /// The names and sizes of the members, in archive order.
    fn members(&self) -> impl Iterator<Item = (String, u64)> + '_ {
        let fingerprint = 4 * self.record.config.fingerprint_dim as u64;
        let per_entry =
            self.entries
                .iter()
                .zip(&self.checkpoints)
                .flat_map(move |((seq, e), c)| {
                    let entry = json(&EntryDescriptor::of(e, c.list())).len() as u64;
                    let record = (EntryPart::Entry.member(*seq), entry);
                    let fp = (EntryPart::Fingerprint.member(*seq), fingerprint);
                    [record, fp].into_iter().chain(c.members(Some(*seq)))
                });
        let descriptor = (DESCRIPTOR.to_string(), self.descriptor().len() as u64);
        std::iter::once(descriptor)
            .chain(self.base.iter().flat_map(|b| b.members(None)))
            .chain(per_entry)
    }

    /// Sends the archive piece by piece; stops early (Ok) when `emit` says the client is gone.
    pub fn run(self, emit: &mut dyn FnMut(Bytes) -> bool) -> Result<()> {
        let mut out = Sender { emit, gone: false };
        out.small(DESCRIPTOR, self.descriptor());
        if let Some(b) = self.base {
            out.stored(None, b)?;
        }
        for ((seq, e), stored) in self.entries.iter().zip(self.checkpoints) {
            out.small(
                &EntryPart::Entry.member(*seq),
                json(&EntryDescriptor::of(e, stored.list())),
            );
            let z = self.scores.fingerprint(*seq).ok_or_else(|| {
                Error::Internal(format!("entry {seq} has no fingerprint in its snapshot"))
            })?;
            out.small(&EntryPart::Fingerprint.member(*seq), f32s_to_le(z));
            out.stored(Some(*seq), stored)?;
            if out.gone {
                return Ok(());
            }
        }
        out.send(Bytes::from_static(&tar::END));
        Ok(())
    }
}

/// The client's side of a running archive: stops sending once it is gone.
struct Sender<'a> {
    emit: &'a mut dyn FnMut(Bytes) -> bool,
    gone: bool,
}

impl Sender<'_> {
    fn send(&mut self, b: Bytes) {
        if !self.gone && !(self.emit)(b) {
            self.gone = true;
        }
    }

    /// A member held in memory, with its header and padding.
    fn small(&mut self, name: &str, data: Vec<u8>) {
        let size = data.len() as u64;
        self.send(Bytes::from(tar::header(name, size)));
        self.send(Bytes::from(data));
        self.pad(size);
    }

    /// The members of the base (None) or of entry `seq`'s checkpoint.
    fn stored(&mut self, owner: Option<u64>, stored: Stored) -> Result<()> {
        match stored {
            Stored::One(c) => self.checkpoint(&one_file(owner), c),
            Stored::Dir { list, files, _pins } => {
                for ((file, _), c) in list.members().zip(files) {
                    self.checkpoint(&file_member(owner, file), c)?;
                }
                Ok(())
            }
        }
    }

    /// A stored checkpoint, streamed from its chunks.
    fn checkpoint(&mut self, name: &str, stream: CheckpointStream) -> Result<()> {
        let size = stream.content_length;
        self.send(Bytes::from(tar::header(name, size)));
        if self.gone {
            return Ok(());
        }
        stream.run(&mut |b| {
            self.send(b);
            !self.gone
        })?;
        self.pad(size);
        Ok(())
    }

    fn pad(&mut self, size: u64) {
        let n = tar::padding(size);
        if n > 0 {
            self.send(Bytes::from(vec![0u8; n]));
        }
    }
}
