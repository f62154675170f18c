//! The one error type of the safetensors module. Each message names what is wrong (the tensor,
//! the offsets, the limit) so that a person reading an HTTP 4xx body can fix their file.
//!
//! Must not: carry transport or storage concerns; the HTTP layer maps these to status codes.

/// Everything that can be wrong with a safetensors file, or that a [`crate::safetensors::TensorSink`]
/// reports to abort a stream.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SafetensorsError {
    #[error(
        "file ends after {got} of the 8 bytes of the header-length prefix \
         (a safetensors file starts with its header length as a little-endian u64)"
    )]
    LengthPrefixTruncated { got: usize },

    #[error("header length is {header_bytes} bytes, over the limit of {limit} bytes")]
    HeaderTooLarge { header_bytes: u64, limit: u64 },

    #[error(
        "file ends inside the header: got {got} of the {expected} header bytes \
         declared by the length prefix"
    )]
    HeaderTruncated { got: u64, expected: u64 },

    #[error("header is not valid UTF-8 (first invalid byte at header offset {valid_up_to})")]
    HeaderNotUtf8 { valid_up_to: usize },

    #[error("header is not a valid safetensors JSON object: {reason}")]
    HeaderJson { reason: String },

    #[error("`__metadata__` must be a JSON object mapping strings to strings: {reason}")]
    InvalidMetadata { reason: String },

    #[error("key `{name}` appears more than once in the header; tensor names must be unique")]
    DuplicateName { name: String },

    #[error("header lists more than {limit} tensors, the most this server accepts")]
    TooManyTensors { limit: usize },

    #[error(
        "tensor `{name}` has unknown dtype `{dtype}` (known: BOOL, U8, I8, F8_E5M2, F8_E4M3, \
         F8_E8M0, I16, U16, F16, BF16, I32, U32, F32, F64, I64, U64, F4, F6_E2M3, F6_E3M2)"
    )]
    UnknownDtype { name: String, dtype: String },

    #[error(
        "tensor `{name}`: {reason} (each tensor needs \"dtype\", \"shape\" and \
         \"data_offsets\": [begin, end])"
    )]
    InvalidTensorEntry { name: String, reason: String },

    #[error(
        "tensor `{name}` has data_offsets [{begin}, {end}] but must start at data byte \
         {expected_begin} and not end before it starts: sorted by offset, tensors must cover \
         the data section from 0 without gaps or overlaps"
    )]
    InvalidOffsets {
        name: String,
        begin: u64,
        end: u64,
        expected_begin: u64,
    },

    #[error("tensor `{name}` with shape {shape:?}: element count x dtype bits overflows 64 bits")]
    ShapeOverflow { name: String, shape: Vec<u64> },

    #[error(
        "tensor `{name}` of sub-byte dtype {dtype} has {numel} elements, which do not fill a \
         whole number of bytes"
    )]
    MisalignedSubByte {
        name: String,
        dtype: String,
        numel: u64,
    },

    #[error(
        "tensor `{name}` ({dtype}, shape {shape:?}) needs {expected_bytes} bytes but its \
         data_offsets [{begin}, {end}] span {actual_bytes}"
    )]
    SizeMismatch {
        name: String,
        dtype: String,
        shape: Vec<u64>,
        begin: u64,
        end: u64,
        expected_bytes: u64,
        actual_bytes: u64,
    },

    #[error("`{name}` is reserved for the metadata map and cannot name a tensor")]
    ReservedName { name: String },

    #[error("data section would exceed 2^64 bytes at tensor `{name}`")]
    DataTooLarge { name: String },

    #[error(
        "file ends inside tensor `{name}`: the data section has {got} of the {expected} bytes \
         the header declares"
    )]
    DataTruncated {
        name: String,
        got: u64,
        expected: u64,
    },

    #[error(
        "unexpected bytes after the end of the data section (at least {extra_bytes} more after \
         the {data_bytes} data bytes the header declares); a safetensors file must end with its \
         last tensor"
    )]
    /// `extra_bytes` counts what had arrived when the reader stopped, not the whole excess.
    TrailingBytes { data_bytes: u64, extra_bytes: u64 },

    #[error("the reader already failed on an earlier error; start a new reader")]
    ReaderFailed,

    /// A sink aborted the stream; the string is the sink's own reason.
    #[error("{0}")]
    Sink(String),
}
