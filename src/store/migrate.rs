//! Storage format versions. The version lives in the index under `meta/format`; each step
//! upgrades one version to the next and is described in `migrations/` at the repository root.
//!
//! Opening a directory of a newer (unknown) version fails with a message instead of guessing.

use super::{Index, Op, StoreError};

pub const FORMAT_VERSION: u32 = 2;
const VERSION_KEY: &[u8] = b"meta/format";
/// Where the index's chunks are: `files` (the data directory's `chunks/`) or a bucket's URL.
const CHUNKS_KEY: &[u8] = b"meta/chunks";
/// Where an unfinished `codemerge move` is taking them.
const MOVING_KEY: &[u8] = b"meta/moving";
/// The PostgreSQL URL `codemerge move` took this index's metadata to: the index is then only
/// a record of that, and refuses to be served.
const MOVED_KEY: &[u8] = b"meta/metadata-moved";

/// One upgrade step: from `from` to `from + 1`.
struct Step {
    from: u32,
    run: fn(&dyn Index) -> Result<(), StoreError>,
}

/// The steps, in order, each with its `migrations/000N-*.md`.
const STEPS: &[Step] = &[Step {
    from: 1,
    run: v1_to_v2,
}];

/// Version 2 stores chunks as frames of `store::codec` too. Format-1 chunks stay as they are
/// (raw) and are read as before, so nothing is rewritten: the step only records that a build
/// which cannot decode frames must not open the directory any more.
fn v1_to_v2(_index: &dyn Index) -> Result<(), StoreError> {
    Ok(())
}

/// Checks that the index's chunks are at `given` (`files` or `s3://BUCKET/PREFIX`), and records
/// it in a new index. An index from before this record has its chunks in files. Opening an
/// index with chunks elsewhere would read missing chunks and sweep the wrong store, so it is
/// refused with the location the index was made with. A new index is refused on a chunk
/// store that is not `empty`: those chunks belong to other metadata, and the sweep at start
/// would delete every one of them.
pub fn check_chunk_location(
    index: &dyn Index,
    given: &str,
    empty: &dyn Fn() -> Result<bool, StoreError>,
) -> Result<(), StoreError> {
    let record = || index.commit(vec![Op::Put(CHUNKS_KEY.to_vec(), given.into())]);
    let found = match index.get(CHUNKS_KEY)? {
        Some(v) => String::from_utf8_lossy(&v).into_owned(),
        None if has_data(index)? => "files".to_string(),
        None if !empty()? => return Err(StoreError::Foreign(given.to_string())),
        None => return record(),
    };
    if found == given {
        return match index.get(CHUNKS_KEY)? {
            Some(_) => Ok(()),
            None => record(),
        };
    }
    Err(wrong_location(found, given))
}

/// The refusal to open metadata whose chunks are at `found` on chunks at `given`.
pub fn wrong_location(found: String, given: &str) -> StoreError {
    let hint = match found.as_str() {
        "files" => "start without --chunks (the chunk files are in the data directory)".into(),
        url => format!("start with --chunks {url}"),
    };
    StoreError::Location {
        found,
        given: given.to_string(),
        hint,
    }
}

/// Where the index's chunks are: `files` or a bucket's URL.
pub fn chunk_location(index: &dyn Index) -> Result<String, StoreError> {
    Ok(index
        .get(CHUNKS_KEY)?
        .map_or("files".into(), |v| String::from_utf8_lossy(&v).into_owned()))
}

/// Records that the index's metadata now lives at `url` (a database).
pub fn mark_metadata_moved(index: &dyn Index, url: &str) -> Result<(), StoreError> {
    index.commit(vec![Op::Put(MOVED_KEY.to_vec(), url.into())])
}

/// Refuses an index whose metadata was moved to a database: serving it would fork the
/// codebooks in two.
pub fn check_not_moved(index: &dyn Index) -> Result<(), StoreError> {
    match index.get(MOVED_KEY)? {
        None => Ok(()),
        Some(url) => Err(StoreError::Moved(
            String::from_utf8_lossy(&url).into_owned(),
        )),
    }
}

/// Where a `codemerge move` that has not finished was taking the index's chunks.
pub fn moving_to(index: &dyn Index) -> Result<Option<String>, StoreError> {
    Ok(index
        .get(MOVING_KEY)?
        .map(|v| String::from_utf8_lossy(&v).into_owned()))
}

/// Records that a move of the index's chunks to `url` begins.
pub fn begin_move(index: &dyn Index, url: &str) -> Result<(), StoreError> {
    index.commit(vec![Op::Put(MOVING_KEY.to_vec(), url.into())])
}

/// Records that the index's chunks are now at `url`, the move done (once they are all there).
pub fn finish_move(index: &dyn Index, url: &str) -> Result<(), StoreError> {
    index.commit(vec![
        Op::Put(CHUNKS_KEY.to_vec(), url.into()),
        Op::Delete(MOVING_KEY.to_vec()),
    ])
}

/// Whether the index holds anything beyond its `meta/` records.
fn has_data(index: &dyn Index) -> Result<bool, StoreError> {
    Ok(index
        .scan_prefix(b"")?
        .iter()
        .any(|(k, _)| !k.starts_with(b"meta/")))
}

pub fn check_and_upgrade(index: &dyn Index) -> Result<(), StoreError> {
    let found = match index.get(VERSION_KEY)? {
        None => {
            // A new directory, or one with no codebooks: stamp it with the current version.
            if !index.scan_prefix(b"")?.is_empty() {
                return Err(StoreError::Version {
                    found: 0,
                    supported: FORMAT_VERSION,
                    hint:
                        "the index has data but no format version; it was not written by codemerge"
                            .into(),
                });
            }
            index.commit(vec![Op::Put(
                VERSION_KEY.to_vec(),
                FORMAT_VERSION.to_string().into_bytes(),
            )])?;
            return Ok(());
        }
        Some(v) => std::str::from_utf8(&v)
            .ok()
            .and_then(|s| s.parse::<u32>().ok())
            .ok_or_else(|| StoreError::Version {
                found: 0,
                supported: FORMAT_VERSION,
                hint: "the format version record is unreadable".into(),
            })?,
    };
    if found > FORMAT_VERSION {
        return Err(StoreError::Version {
            found,
            supported: FORMAT_VERSION,
            hint: "upgrade codemerge to a release that knows this format".into(),
        });
    }
    let mut version = found;
    while version < FORMAT_VERSION {
        let step = STEPS
            .iter()
            .find(|s| s.from == version)
            .ok_or_else(|| StoreError::Version {
                found,
                supported: FORMAT_VERSION,
                hint: format!("no migration step from version {version}"),
            })?;
        (step.run)(index)?;
        version += 1;
        index.commit(vec![Op::Put(
            VERSION_KEY.to_vec(),
            version.to_string().into_bytes(),
        )])?;
    }
    Ok(())
}
