//! Codebook archives: one codebook as a single tar file (`GET`/`PUT
//! /v1/codebooks/{name}/archive`), to back it up, or to move it between servers (an embedded
//! one and a PostgreSQL + S3 deployment alike).
//!
//! An archive is a POSIX tar ([`tar`]) of these members, in this order:
//!
//! | member | what |
//! |---|---|
//! | `codebook.json` | [`Descriptor`]: format and version, the codebook's config, creation time, next seq, whether a base follows, how many entries, its schema once a checkpoint fixed it (that checkpoint may be gone), and the base's files when it is a directory |
//! | `base.safetensors` | the base checkpoint, when there is one and it is one file |
//! | `base/{file}` | or each file of a base stored as a checkpoint directory |
//! | `entries/{seq}/entry.json` | [`EntryDescriptor`]: seq, creation time, metadata, pinned, and its files when it is a directory |
//! | `entries/{seq}/fingerprint.f32` | the fingerprint, little-endian f32 |
//! | `entries/{seq}/checkpoint.safetensors` | the checkpoint, byte for byte as uploaded |
//! | `entries/{seq}/files/{file}` | or each file of a checkpoint directory, byte for byte |
//!
//! with the members of each entry together and the entries in ascending seq. The
//! name the codebook had is not in it: an import names the codebook it creates. Idempotency
//! keys are not either (they guard one client's retries against one server); the merge
//! cache is rebuilt by use. Scores are not stored: the importing server computes them from
//! the fingerprints and the config, which gives the scores the exporting server had (up to
//! rounding: its engine was updated one entry at a time).
//!
//! **Checkpoint directories** (version 2). A checkpoint uploaded as a directory (shards, an
//! index, side files: `ingest::files`) is written as one member per file, named by its file
//! name, in the manifest's order: the shards, then the side files, each in upload order, so
//! `tar -xf` gives back the directory as it was pushed. Which files are shards and which are
//! side files is not left to their names (a side file may end in `.safetensors`): the
//! descriptor that precedes them lists both ([`FileList`]: `base_files` in `codebook.json`,
//! `files` in `entry.json`), and the members must come exactly as listed. An import feeds them
//! through the same [`crate::codebook::ingest::files::Received`] as a multipart upload of the
//! directory, so the rules (names, one index that maps exactly the shards' tensors, side-file
//! limits) are the upload's and the stored entry is the exported one, file for file. File
//! names go in the ustar name field (at most 100 bytes) with the folder in its prefix, and a
//! longer one (uploads allow 255) in a POSIX extended header's `path` record before it
//! ([`tar`]), so an archive without such names is byte for byte what servers before them
//! wrote. Only a member name over [`tar::MAX_NAME_BYTES`], which no upload stores, would make
//! the codebook `not_archivable`.
//!
//! **Versions.** An archive is written as version 2 only when it holds a checkpoint
//! directory; any other archive is version 1, byte for byte what servers before directories
//! wrote, so they still read it. This server reads both; a version 1 archive that lists files
//! is refused.
//!
//! An export reads one snapshot and pins every chunk it names before the first byte, so the
//! archive is that state whole even while uploads and evictions go on ([`export`]). An import
//! ([`crate::codebook::ingest::ArchiveImport`]) checks every member as it arrives, stores the
//! chunks, and creates the codebook in one commit at the end: an archive refused at any point
//! creates nothing.

mod export;
pub mod tar;

pub use export::ArchiveStream;

use serde::{Deserialize, Serialize};

use super::config::CodebookConfig;
use super::records::{EntryRecord, Manifest, Schema};

/// `format` of every archive's descriptor.
pub const FORMAT: &str = "codemerge-archive";
/// The newest archive layout, which this server writes when a checkpoint is a directory.
pub const VERSION: u32 = 2;
/// The layout of archives without checkpoint directories, which every server reads.
pub const VERSION_ONE_FILE: u32 = 1;

pub const DESCRIPTOR: &str = "codebook.json";
pub const BASE: &str = "base.safetensors";
/// The folder of a base stored as a checkpoint directory.
pub const BASE_FOLDER: &str = "base";

/// `codebook.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Descriptor {
    pub format: String,
    pub version: u32,
    pub config: CodebookConfig,
    pub created_at: String,
    pub next_seq: u64,
    pub base: bool,
    pub entries: u64,
    /// The tensors every checkpoint must have; absent until a checkpoint fixed them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schema: Option<Schema>,
    /// The base's files when it is a checkpoint directory (version 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_files: Option<FileList>,
}

/// The files of a checkpoint directory, in the order their members follow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileList {
    /// The safetensors shards, in the manifest's order (the first one's header is the
    /// checkpoint's).
    pub shards: Vec<String>,
    /// Every other file (the index among them), in the manifest's order.
    pub side: Vec<String>,
}

impl FileList {
    /// The files of a stored checkpoint; None for one stored as a single file.
    pub fn of(m: &Manifest) -> Option<FileList> {
        let files = m.files.as_ref()?;
        Some(FileList {
            shards: files.shards.iter().map(|s| s.name.clone()).collect(),
            side: files.side.iter().map(|f| f.name.clone()).collect(),
        })
    }

    /// Every file with whether it is a shard, in member order.
    pub fn members(&self) -> impl Iterator<Item = (&str, bool)> {
        let shards = self.shards.iter().map(|s| (s.as_str(), true));
        shards.chain(self.side.iter().map(|s| (s.as_str(), false)))
    }

    /// How many files: shards and side files.
    pub fn count(&self) -> usize {
        self.shards.len() + self.side.len()
    }
}

/// The member name of file `file` of the directory of entry `seq`, or of the base (None).
pub fn file_member(owner: Option<u64>, file: &str) -> String {
    match owner {
        None => format!("{BASE_FOLDER}/{file}"),
        Some(seq) => format!("entries/{seq}/files/{file}"),
    }
}

/// `entries/{seq}/entry.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EntryDescriptor {
    pub seq: u64,
    pub created_at: String,
    pub metadata: serde_json::Value,
    pub pinned: bool,
    /// Its files when its checkpoint is a directory (version 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<FileList>,
}

impl EntryDescriptor {
    pub fn of(e: &EntryRecord, files: Option<FileList>) -> EntryDescriptor {
        EntryDescriptor {
            seq: e.seq,
            created_at: e.created_at.clone(),
            metadata: e.metadata.clone(),
            pinned: e.pinned,
            files,
        }
    }
}

/// The three members of an entry with a single-file checkpoint, in archive order (a
/// directory's files take the checkpoint's place).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntryPart {
    Entry,
    Fingerprint,
    Checkpoint,
}

impl EntryPart {
    pub const ALL: [EntryPart; 3] = [
        EntryPart::Entry,
        EntryPart::Fingerprint,
        EntryPart::Checkpoint,
    ];

    fn file(self) -> &'static str {
        match self {
            EntryPart::Entry => "entry.json",
            EntryPart::Fingerprint => "fingerprint.f32",
            EntryPart::Checkpoint => "checkpoint.safetensors",
        }
    }

    /// The member name of this part of entry `seq`.
    pub fn member(self, seq: u64) -> String {
        format!("entries/{seq}/{}", self.file())
    }
}

/// What a member name is: one of an entry's parts (seq written in plain decimal), or None for
/// any other name.
pub fn entry_member(name: &str) -> Option<(u64, EntryPart)> {
    let rest = name.strip_prefix("entries/")?;
    let (seq, file) = rest.split_once('/')?;
    let canonical =
        !seq.is_empty() && !seq.starts_with('0') && seq.bytes().all(|b| b.is_ascii_digit());
    if !canonical {
        return None;
    }
    let part = EntryPart::ALL.into_iter().find(|p| p.file() == file)?;
    Some((seq.parse().ok()?, part))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entry_members_are_named_exactly() {
        assert_eq!(
            entry_member("entries/12/entry.json"),
            Some((12, EntryPart::Entry))
        );
        assert_eq!(
            entry_member(&EntryPart::Checkpoint.member(3)),
            Some((3, EntryPart::Checkpoint))
        );
        for bad in [
            "entries/012/entry.json",
            "entries/0/entry.json",
            "entries//entry.json",
            "entries/1/../entry.json",
            "entries/1/entry.json/x",
            "/entries/1/entry.json",
            "entries/1a/entry.json",
            "entries/99999999999999999999999/entry.json",
            "entries/1/other",
        ] {
            assert_eq!(entry_member(bad), None, "{bad}");
        }
        // A directory's files are not entry parts, whatever they are called.
        assert_eq!(entry_member(&file_member(Some(3), "entry.json")), None);
        assert_eq!(file_member(None, "config.json"), "base/config.json");
    }
}
