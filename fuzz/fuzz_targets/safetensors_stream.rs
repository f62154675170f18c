//! Arbitrary bytes, in arbitrary piece sizes, through the safetensors StreamReader.
#![no_main]

#[path = "../checks.rs"]
mod checks;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    checks::safetensors_stream(data);
});
