//! Arbitrary multipart parts through the domain's EntryUpload, against one temp codebook.
#![no_main]

#[path = "../checks.rs"]
mod checks;

use std::sync::OnceLock;

static FIXTURE: OnceLock<checks::UploadFixture> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    FIXTURE
        .get_or_init(checks::UploadFixture::new)
        .entry_upload(data);
});
