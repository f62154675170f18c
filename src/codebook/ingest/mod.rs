//! Uploads: entries (multipart parts, in any order) and the base checkpoint (a raw body).
//!
//! The checkpoint arrives in pieces and goes straight through the safetensors stream reader
//! (`checkpoint`) into the chunk sink (`sink`), which writes every chunk while the next one
//! arrives. Only the `finish` of an upload (`entry`, `base`) touches the index, in one commit,
//! once every chunk is durable; until then the chunks are held by pins, so an upload that fails
//! or is cut off leaves nothing a reader sees and nothing kept. `schema` holds the schema check
//! both uploads share, `parts` the decoding of an entry's small parts.

mod archive;
mod base;
mod checkpoint;
mod entry;
pub mod files;
mod parts;
mod schema;
mod sink;

pub use archive::{ArchiveImport, Imported};
pub use base::BaseUpload;
pub use checkpoint::CheckpointIngest;
pub use entry::{EntryUpload, UploadResult};
pub use sink::{ChunkSink, References};
