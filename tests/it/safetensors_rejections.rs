//! Every way a safetensors file can be invalid, one test each: codemerge rejects it with an
//! error naming the problem, fed whole or byte by byte, and (except where noted) the reference
//! crate rejects it too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use crate::common::sink::{file_with_header, reference_verdict, stream, CollectSink};
use codemerge::safetensors::{
    parse_header, Header, Limits, SafetensorsError, StreamReader, TensorInfo, TensorSink,
};

/// Records the largest single allocation made by the current thread, so a test can show that a
/// huge declared header length is refused without allocating it.
struct TrackingAllocator;

thread_local! {
    static LARGEST_ALLOCATION: Cell<usize> = const { Cell::new(0) };
}

fn note_allocation(bytes: usize) {
    let _ = LARGEST_ALLOCATION.try_with(|c| c.set(c.get().max(bytes)));
}

unsafe impl GlobalAlloc for TrackingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation(new_size);
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static ALLOCATOR: TrackingAllocator = TrackingAllocator;

fn largest_allocation_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST_ALLOCATION.with(|c| c.set(0));
    let out = f();
    (out, LARGEST_ALLOCATION.with(Cell::get))
}

/// Our error for `file`, checking that whole-file and byte-by-byte feeding agree on its kind.
fn our_error(file: &[u8], limits: Limits) -> SafetensorsError {
    let whole = stream(file, &[0], limits).expect_err("accepted an invalid file");
    let bytewise = stream(file, &[1], limits).expect_err("accepted an invalid file byte by byte");
    assert_eq!(
        std::mem::discriminant(&whole),
        std::mem::discriminant(&bytewise),
        "{whole} vs {bytewise}"
    );
    whole
}

/// Both the reference crate and we reject `file`; returns our error.
fn both_reject(file: &[u8]) -> SafetensorsError {
    let reference = reference_verdict(file);
    assert!(
        reference.is_err(),
        "reference crate accepted it: {reference:?}"
    );
    our_error(file, Limits::default())
}

const F32_2: &str = r#"{"dtype":"F32","shape":[2],"data_offsets":"#;

fn two_tensors(a: &str, b: &str, data_bytes: usize) -> Vec<u8> {
    let json = format!(r#"{{"a":{F32_2}{a}}},"b":{F32_2}{b}}}}}"#);
    file_with_header(json.as_bytes(), &vec![0u8; data_bytes])
}

fn valid_file() -> Vec<u8> {
    two_tensors("[0,8]", "[8,16]", 16)
}

#[test]
fn the_valid_baseline_is_accepted_by_both() {
    assert_eq!(reference_verdict(&valid_file()), Ok(2));
    let (header, _) = stream(&valid_file(), &[3], Limits::default()).unwrap();
    assert_eq!(header.data_bytes, 16);
}

#[test]
fn gapped_offsets_are_rejected() {
    let err = both_reject(&two_tensors("[0,8]", "[12,20]", 20));
    assert_eq!(
        err,
        SafetensorsError::InvalidOffsets {
            name: "b".into(),
            begin: 12,
            end: 20,
            expected_begin: 8
        }
    );
    let message = err.to_string();
    assert!(message.contains("`b`") && message.contains("[12, 20]") && message.contains(" 8 "));
}

#[test]
fn overlapping_offsets_are_rejected() {
    let err = both_reject(&two_tensors("[0,8]", "[4,12]", 12));
    assert!(
        matches!(err, SafetensorsError::InvalidOffsets { ref name, begin: 4, expected_begin: 8, .. } if name == "b"),
        "{err:?}"
    );
}

#[test]
fn offsets_not_starting_at_zero_are_rejected() {
    let json = format!(r#"{{"a":{F32_2}[4,12]}}}}"#);
    let err = both_reject(&file_with_header(json.as_bytes(), &[0; 12]));
    assert!(
        matches!(
            err,
            SafetensorsError::InvalidOffsets {
                begin: 4,
                expected_begin: 0,
                ..
            }
        ),
        "{err:?}"
    );
}

#[test]
fn end_before_begin_is_rejected() {
    let json = r#"{"a":{"dtype":"U8","shape":[4],"data_offsets":[0,4]},"b":{"dtype":"U8","shape":[0],"data_offsets":[4,2]}}"#;
    let err = both_reject(&file_with_header(json.as_bytes(), &[0; 4]));
    assert_eq!(
        err,
        SafetensorsError::InvalidOffsets {
            name: "b".into(),
            begin: 4,
            end: 2,
            expected_begin: 4
        }
    );
}

#[test]
fn size_not_matching_shape_times_dtype_is_rejected() {
    let json = format!(r#"{{"a":{F32_2}[0,4]}}}}"#);
    let err = both_reject(&file_with_header(json.as_bytes(), &[0; 4]));
    assert_eq!(
        err,
        SafetensorsError::SizeMismatch {
            name: "a".into(),
            dtype: "F32".into(),
            shape: vec![2],
            begin: 0,
            end: 4,
            expected_bytes: 8,
            actual_bytes: 4
        }
    );
}

#[test]
fn trailing_bytes_are_rejected_as_soon_as_they_arrive() {
    let mut file = valid_file();
    file.push(0);
    let err = both_reject(&file);
    assert_eq!(
        err,
        SafetensorsError::TrailingBytes {
            data_bytes: 16,
            extra_bytes: 1
        }
    );
    // The error comes from feed itself, not only from finish.
    let mut reader = StreamReader::new(Limits::default());
    let mut sink = CollectSink::default();
    assert!(reader.feed(&file, &mut sink).is_err());
    assert_eq!(sink.ended, [0, 1], "the valid tensors were delivered first");
}

#[test]
fn truncated_length_prefix_is_rejected() {
    let err = both_reject(&valid_file()[..5]);
    assert_eq!(err, SafetensorsError::LengthPrefixTruncated { got: 5 });
    assert_eq!(
        our_error(&[], Limits::default()),
        SafetensorsError::LengthPrefixTruncated { got: 0 }
    );
}

#[test]
fn truncated_header_is_rejected() {
    let file = valid_file();
    let n = u64::from_le_bytes(file[..8].try_into().unwrap());
    let err = both_reject(&file[..8 + 10]);
    assert_eq!(
        err,
        SafetensorsError::HeaderTruncated {
            got: 10,
            expected: n
        }
    );
}

#[test]
fn truncated_data_is_rejected_naming_the_tensor() {
    let file = valid_file();
    let err = both_reject(&file[..file.len() - 3]);
    assert_eq!(
        err,
        SafetensorsError::DataTruncated {
            name: "b".into(),
            got: 13,
            expected: 16
        }
    );
}

#[test]
fn header_length_over_the_limit_fails_on_the_prefix_without_allocating_it() {
    let mut file = (100_000_001u64).to_le_bytes().to_vec();
    file.extend_from_slice(b"{}");
    assert!(reference_verdict(&file).is_err());
    let mut reader = StreamReader::new(Limits::default());
    let mut sink = CollectSink::default();
    let (result, largest) = largest_allocation_during(|| reader.feed(&file[..8], &mut sink));
    assert_eq!(
        result,
        Err(SafetensorsError::HeaderTooLarge {
            header_bytes: 100_000_001,
            limit: 100_000_000
        })
    );
    assert!(largest < 1 << 20, "allocated {largest} bytes");
    // The reader stays failed.
    assert_eq!(
        reader.feed(b"{}", &mut sink),
        Err(SafetensorsError::ReaderFailed)
    );
    assert!(sink.header.is_none());

    let huge = u64::MAX.to_le_bytes();
    let err = our_error(&huge, Limits::default());
    assert!(matches!(
        err,
        SafetensorsError::HeaderTooLarge {
            header_bytes: u64::MAX,
            ..
        }
    ));
}

#[test]
fn header_limit_is_configurable() {
    let limits = Limits {
        max_header_bytes: 16,
        ..Limits::default()
    };
    let err = our_error(&valid_file(), limits);
    assert!(
        matches!(err, SafetensorsError::HeaderTooLarge { limit: 16, .. }),
        "{err:?}"
    );
    assert!(matches!(
        parse_header(b"{}                 ", &limits),
        Err(SafetensorsError::HeaderTooLarge {
            header_bytes: 19,
            limit: 16
        })
    ));
}

#[test]
fn header_length_beyond_the_file_is_rejected_without_allocating_it() {
    let mut file = (99_999_992u64).to_le_bytes().to_vec();
    file.extend_from_slice(br#"{"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]}}"#);
    assert!(reference_verdict(&file).is_err());
    let (err, largest) = largest_allocation_during(|| our_error(&file, Limits::default()));
    assert!(
        matches!(
            err,
            SafetensorsError::HeaderTruncated {
                got: 53,
                expected: 99_999_992
            }
        ),
        "{err:?}"
    );
    assert!(largest < 1 << 20, "allocated {largest} bytes");
}

#[test]
fn unknown_dtype_is_rejected_naming_tensor_and_dtype() {
    for dtype in ["F33", "f32", "C64", ""] {
        let json = format!(r#"{{"w":{{"dtype":"{dtype}","shape":[1],"data_offsets":[0,4]}}}}"#);
        let err = both_reject(&file_with_header(json.as_bytes(), &[0; 4]));
        assert_eq!(
            err,
            SafetensorsError::UnknownDtype {
                name: "w".into(),
                dtype: dtype.into()
            }
        );
    }
    let json = r#"{"w":{"dtype":5,"shape":[1],"data_offsets":[0,4]}}"#;
    let err = both_reject(&file_with_header(json.as_bytes(), &[0; 4]));
    assert!(matches!(err, SafetensorsError::InvalidTensorEntry { ref name, .. } if name == "w"));
}

#[test]
fn non_string_metadata_values_are_rejected() {
    for value in ["1", "null", "[]", "{}", "true"] {
        let json = format!(r#"{{"__metadata__":{{"ok":"x","bad":{value}}}}}"#);
        let err = both_reject(&file_with_header(json.as_bytes(), &[]));
        assert!(
            matches!(err, SafetensorsError::InvalidMetadata { .. }),
            "{value}: {err:?}"
        );
    }
    let err = both_reject(&file_with_header(br#"{"__metadata__":"text"}"#, &[]));
    assert!(
        matches!(err, SafetensorsError::InvalidMetadata { .. }),
        "{err:?}"
    );
}

#[test]
fn null_metadata_is_no_metadata_like_the_reference() {
    let file = file_with_header(br#"{"__metadata__":null}"#, &[]);
    assert_eq!(reference_verdict(&file), Ok(0));
    let (header, _) = stream(&file, &[0], Limits::default()).unwrap();
    assert_eq!(header.metadata, None);
}

#[test]
fn invalid_json_is_rejected() {
    for json in [
        &b"{\"a\":"[..],
        b"",
        b"[]",
        b"{}x",
        b"{\"a\":{}}",
        b"\"str\"",
    ] {
        let err = both_reject(&file_with_header(json, &[]));
        assert!(
            matches!(
                err,
                SafetensorsError::HeaderJson { .. } | SafetensorsError::InvalidTensorEntry { .. }
            ),
            "{:?}: {err:?}",
            String::from_utf8_lossy(json)
        );
    }
}

#[test]
fn non_utf8_header_is_rejected() {
    let err = both_reject(&file_with_header(b"{\"\xff\":1}", &[]));
    assert_eq!(err, SafetensorsError::HeaderNotUtf8 { valid_up_to: 2 });
}

#[test]
fn duplicate_tensor_name_is_rejected_though_the_reference_keeps_the_last() {
    let json = br#"{"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]}}"#;
    let file = file_with_header(json, &[7]);
    // The reference crate collapses the two into one tensor: a file whose header says two
    // different things about `a` should not be stored.
    assert_eq!(reference_verdict(&file), Ok(1));
    assert_eq!(
        our_error(&file, Limits::default()),
        SafetensorsError::DuplicateName { name: "a".into() }
    );
    let twice = br#"{"__metadata__":{},"__metadata__":{}}"#;
    assert!(reference_verdict(&file_with_header(twice, &[])).is_err());
    assert!(matches!(
        our_error(&file_with_header(twice, &[]), Limits::default()),
        SafetensorsError::DuplicateName { .. }
    ));
}

#[test]
fn more_tensors_than_the_limit_are_rejected() {
    let json = br#"{"__metadata__":{"k":"v"},"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"b":{"dtype":"U8","shape":[1],"data_offsets":[1,2]},"c":{"dtype":"U8","shape":[1],"data_offsets":[2,3]}}"#;
    let file = file_with_header(json, &[1, 2, 3]);
    let two = Limits {
        max_tensors: 2,
        ..Limits::default()
    };
    let three = Limits {
        max_tensors: 3,
        ..Limits::default()
    };
    assert_eq!(
        our_error(&file, two),
        SafetensorsError::TooManyTensors { limit: 2 }
    );
    assert_eq!(stream(&file, &[0], three).unwrap().0.tensors.len(), 3);
    assert_eq!(Limits::default().max_tensors, 100_000);
}

#[test]
fn shape_whose_element_count_overflows_u64_is_rejected() {
    let json = br#"{"a":{"dtype":"U8","shape":[4294967296,4294967296,2],"data_offsets":[0,0]}}"#;
    let err = both_reject(&file_with_header(json, &[]));
    assert_eq!(
        err,
        SafetensorsError::ShapeOverflow {
            name: "a".into(),
            shape: vec![1 << 32, 1 << 32, 2]
        }
    );
    // The element count fits in u64 but its bits do not.
    let json = br#"{"a":{"dtype":"U64","shape":[1152921504606846976],"data_offsets":[0,0]}}"#;
    let err = both_reject(&file_with_header(json, &[]));
    assert!(
        matches!(err, SafetensorsError::ShapeOverflow { .. }),
        "{err:?}"
    );
    // A zero dimension first keeps the running product at 0, as in the reference crate.
    let json = br#"{"a":{"dtype":"U8","shape":[0,4294967296,4294967296],"data_offsets":[0,0]}}"#;
    let file = file_with_header(json, &[]);
    assert_eq!(reference_verdict(&file), Ok(1));
    assert_eq!(
        stream(&file, &[0], Limits::default()).unwrap().0.tensors[0].numel(),
        0
    );
}

#[test]
fn sub_byte_tensor_not_filling_whole_bytes_is_rejected() {
    let json = br#"{"a":{"dtype":"F4","shape":[3],"data_offsets":[0,1]}}"#;
    let err = both_reject(&file_with_header(json, &[0]));
    assert!(
        matches!(err, SafetensorsError::MisalignedSubByte { numel: 3, .. }),
        "{err:?}"
    );
    let json = br#"{"a":{"dtype":"F4","shape":[4],"data_offsets":[0,2]}}"#;
    assert_eq!(reference_verdict(&file_with_header(json, &[0, 0])), Ok(1));
    assert!(stream(&file_with_header(json, &[0, 0]), &[1], Limits::default()).is_ok());
}

#[test]
fn offsets_that_are_not_two_unsigned_integers_are_rejected() {
    for offsets in [
        "[0]",
        "[0,4,8]",
        "[-1,3]",
        "[0,4.0]",
        "[0,18446744073709551616]",
    ] {
        let json = format!(r#"{{"a":{{"dtype":"F32","shape":[1],"data_offsets":{offsets}}}}}"#);
        let err = both_reject(&file_with_header(json.as_bytes(), &[0; 4]));
        assert!(
            matches!(err, SafetensorsError::InvalidTensorEntry { .. }),
            "{offsets}: {err:?}"
        );
    }
}

struct FailingSink {
    calls: usize,
}

impl TensorSink for FailingSink {
    fn header(&mut self, _: &Header, _: &[u8]) -> Result<(), SafetensorsError> {
        Ok(())
    }
    fn tensor_data(&mut self, _: usize, _: &TensorInfo, _: &[u8]) -> Result<(), SafetensorsError> {
        self.calls += 1;
        Err(SafetensorsError::Sink("disk full".into()))
    }
    fn tensor_end(&mut self, _: usize, _: &TensorInfo) -> Result<(), SafetensorsError> {
        Ok(())
    }
}

#[test]
fn a_sink_error_aborts_the_stream_with_its_reason() {
    let file = valid_file();
    let mut reader = StreamReader::new(Limits::default());
    let mut sink = FailingSink { calls: 0 };
    let err = reader.feed(&file, &mut sink).unwrap_err();
    assert_eq!(err, SafetensorsError::Sink("disk full".into()));
    assert_eq!(err.to_string(), "disk full");
    assert_eq!(sink.calls, 1);
    assert_eq!(
        reader.feed(&[], &mut sink),
        Err(SafetensorsError::ReaderFailed)
    );
    assert_eq!(
        reader.finish(&mut sink),
        Err(SafetensorsError::ReaderFailed)
    );
}
