//! Codebook archives: one codebook as a single tar file (`GET`/`PUT
//! /v1/codebooks/{name}/archive`), to back it up, or to move it between servers (an embedded
//! one and a PostgreSQL + S3 deployment alike).
//!
//! An archive is a POSIX tar ([`tar`]) of these members, in this order:
//!
//! | member | what |
//! |---|---|
//! | `codebook.json` | [`Descriptor`]: format and version, the codebook's config, creation time, next seq, whether a base follows, how many entries, and its schema once a checkpoint fixed it (that checkpoint may be gone) |
//! | `base.safetensors` | the base checkpoint, when there is one |
//! | `entries/{seq}/entry.json` | [`EntryDescriptor`]: seq, creation time, metadata, pinned |
//! | `entries/{seq}/fingerprint.f32` | the fingerprint, little-endian f32 |
//! | `entries/{seq}/checkpoint.safetensors` | the checkpoint, byte for byte as uploaded |
//!
//! with the three members of each entry together and the entries in ascending seq. The
//! name the codebook had is not in it: an import names the codebook it creates. Idempotency
//! keys are not either (they guard one client's retries against one server); the merge
//! cache is rebuilt by use. Scores are not stored: the importing server computes them from
//! the fingerprints and the config, which gives the scores the exporting server had (up to
//! rounding: its engine was updated one entry at a time).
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
use super::records::{EntryRecord, Schema};

/// `format` of every archive's descriptor.
pub const FORMAT: &str = "codemerge-archive";
/// The archive layout this server writes and reads.
pub const VERSION: u32 = 1;

pub const DESCRIPTOR: &str = "codebook.json";
pub const BASE: &str = "base.safetensors";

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
}

/// `entries/{seq}/entry.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EntryDescriptor {
    pub seq: u64,
    pub created_at: String,
    pub metadata: serde_json::Value,
    pub pinned: bool,
}

impl EntryDescriptor {
    pub fn of(e: &EntryRecord) -> EntryDescriptor {
        EntryDescriptor {
            seq: e.seq,
            created_at: e.created_at.clone(),
            metadata: e.metadata.clone(),
            pinned: e.pinned,
        }
    }
}

/// The three members of an entry, in archive order.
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
    }
}
