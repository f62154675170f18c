//! The codebook's schema at upload: the first stored checkpoint (an entry or the base) fixes
//! it, and every later one must have exactly its tensors (api/README.md, "Decisions the schema
//! does not say"). Each tensor is checked as the header arrives (`ChunkSink`); the whole
//! checkpoint once it is received (here).

use std::sync::Arc;

use super::ChunkSink;
use crate::codebook::metadata::{add_refs, RefDeltas};
use crate::codebook::records::{json, CodebookRecord, Manifest, Schema};
use crate::codebook::state::State;
use crate::codebook::{Error, Result};
use crate::store::ChunkId;

/// The schema an upload fixes: committed with it, then kept in memory.
pub(super) struct SchemaFix {
    id: ChunkId,
    bytes: u64,
    schema: Arc<Schema>,
}

/// Checks a received checkpoint against the codebook's schema (`current`) or, when it has none
/// yet, writes the schema this checkpoint fixes.
pub(super) fn check_or_fix(
    current: Option<&Schema>,
    manifest: &Manifest,
    sink: &mut ChunkSink,
) -> Result<Option<SchemaFix>> {
    let infos: Vec<_> = manifest.tensors.iter().map(|t| t.info.clone()).collect();
    let got = Schema::of(&infos);
    if let Some(schema) = current {
        check_complete(schema, &got)?;
        return Ok(None);
    }
    SchemaFix::store(got, sink).map(Some)
}

impl SchemaFix {
    /// Writes `schema`'s chunk, for the upload that fixes it.
    pub fn store(schema: Schema, sink: &mut ChunkSink) -> Result<SchemaFix> {
        let chunk = json(&schema);
        let id = sink.put_chunk(&chunk)?;
        Ok(SchemaFix {
            id,
            bytes: chunk.len() as u64,
            schema: Arc::new(schema),
        })
    }

    /// Names the schema in the record the upload commits, with a reference to its chunk.
    pub fn record(&self, record: &mut CodebookRecord, deltas: &mut RefDeltas) {
        record.schema = Some(self.id);
        add_refs(deltas, [(self.id, self.bytes)], 1);
    }

    pub fn schema(&self) -> Arc<Schema> {
        self.schema.clone()
    }

    /// After the commit: the codebook's schema in memory.
    pub fn apply(self, state: &mut State) {
        state.schema = Some(self.schema);
    }
}

/// Every schema tensor must be in a complete checkpoint; names the first one that is not.
fn check_complete(schema: &Schema, got: &Schema) -> Result<()> {
    for t in &schema.tensors {
        match got.get(&t.name) {
            None => {
                return Err(Error::SchemaMismatch(format!(
                    "the checkpoint has no tensor `{}`, which the codebook's schema has (send `parent` to inherit missing tensors)",
                    t.name
                )))
            }
            Some(g) if g != t => {
                return Err(Error::SchemaMismatch(format!(
                    "tensor `{}` is {} {:?} but the codebook's schema has {} {:?}",
                    t.name, g.dtype, g.shape, t.dtype, t.shape
                )))
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = got.tensors.iter().find(|t| schema.get(&t.name).is_none()) {
        return Err(Error::SchemaMismatch(format!(
            "tensor `{}` is not in the codebook's schema",
            extra.name
        )));
    }
    Ok(())
}
