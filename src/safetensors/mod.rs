//! Safetensors: header parsing and validation, a push-style streaming reader, and the header
//! writer.
//!
//! Owns the file format only: the 8-byte little-endian header length, the JSON header, and the
//! rule that tensor bytes follow contiguously. Validation matches the reference `safetensors`
//! crate (0.6) — the differential tests in `tests/it/safetensors_*.rs` hold us to that — with one
//! deliberate difference: a tensor name that appears twice in the header is rejected (the
//! reference crate silently keeps the last one).
//!
//! Must not: import axum, tokio, sled or any other project module; buffer a file's data section;
//! panic on any input (all offset and size arithmetic is checked).

mod error;
mod header;
mod reader;
mod writer;

pub use error::SafetensorsError;
pub use header::{
    dtype_bits, dtype_size, parse_header, Header, Limits, TensorInfo, DEFAULT_MAX_HEADER_BYTES,
    DEFAULT_MAX_TENSORS,
};
pub use reader::{StreamReader, TensorSink};
pub use writer::build_header;
