//! The bodies of the fuzz targets, shared by `fuzz/fuzz_targets/*` (libFuzzer, via
//! scripts/fuzz.sh) and `tests/it/fuzz_replay.rs` (stable, in CI). Each takes arbitrary bytes and
//! panics only when an invariant breaks; a panic is the finding.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use codemerge::codebook::ingest::{BaseUpload, EntryUpload};
use codemerge::codebook::Service;
use codemerge::http::ApiError;
use codemerge::safetensors::{
    Header, Limits, SafetensorsError, StreamReader, TensorInfo, TensorSink,
};

/// Records what a StreamReader hands over and checks the callback order of `TensorSink`.
#[derive(Default)]
struct Collect {
    header: Option<Header>,
    data: Vec<Vec<u8>>,
    ended: usize,
}

impl TensorSink for Collect {
    fn header(&mut self, header: &Header, _raw: &[u8]) -> Result<(), SafetensorsError> {
        assert!(self.header.is_none(), "header delivered twice");
        self.header = Some(header.clone());
        self.data = vec![Vec::new(); header.tensors.len()];
        Ok(())
    }

    fn tensor_data(
        &mut self,
        index: usize,
        tensor: &TensorInfo,
        bytes: &[u8],
    ) -> Result<(), SafetensorsError> {
        assert_eq!(index, self.ended, "data for tensor {index} out of order");
        self.data[index].extend_from_slice(bytes);
        assert!(
            self.data[index].len() as u64 <= tensor.nbytes(),
            "more bytes than the tensor has"
        );
        Ok(())
    }

    fn tensor_end(&mut self, index: usize, tensor: &TensorInfo) -> Result<(), SafetensorsError> {
        assert_eq!(index, self.ended, "tensor_end out of order");
        assert_eq!(
            self.data[index].len() as u64,
            tensor.nbytes(),
            "tensor ended early"
        );
        self.ended += 1;
        Ok(())
    }
}

/// Feeds `file` in pieces of the given sizes, cycled (0: the rest at once).
fn stream(file: &[u8], pieces: &[usize]) -> Result<(Header, Collect), SafetensorsError> {
    let mut sink = Collect::default();
    let mut reader = StreamReader::new(Limits::default());
    let (mut rest, mut i) = (file, 0);
    while !rest.is_empty() {
        let n = match pieces[i % pieces.len()] {
            0 => rest.len(),
            n => n.min(rest.len()),
        };
        reader.feed(&rest[..n], &mut sink)?;
        rest = &rest[n..];
        i += 1;
    }
    let header = reader.finish(&mut sink)?;
    assert_eq!(
        sink.header.as_ref(),
        Some(&header),
        "finish and the sink disagree"
    );
    assert_eq!(sink.ended, header.tensors.len(), "not every tensor ended");
    Ok((header, sink))
}

/// Input: one byte n (mod 4), n piece sizes, then the file. Never panics; the verdict does not
/// depend on the piece sizes; whatever is accepted the reference crate accepts too, with the
/// same tensors, shapes and bytes. Returns whether the file was accepted.
pub fn safetensors_stream(input: &[u8]) -> bool {
    let Some((&n, rest)) = input.split_first() else {
        return false;
    };
    let n = usize::from(n % 4);
    if rest.len() < n {
        return false;
    }
    let (sizes, file) = rest.split_at(n);
    let pieces: Vec<usize> = if sizes.is_empty() {
        vec![0]
    } else {
        sizes.iter().map(|&s| usize::from(s)).collect()
    };
    let ours = stream(file, &pieces);
    let whole = stream(file, &[0]);
    // The kind of error, not its numbers: trailing bytes are refused as soon as they arrive,
    // so `extra_bytes` counts those of the piece that brought them.
    assert_eq!(
        ours.as_ref()
            .map(|(h, _)| h)
            .map_err(std::mem::discriminant),
        whole
            .as_ref()
            .map(|(h, _)| h)
            .map_err(std::mem::discriminant),
        "the verdict depends on the piece sizes {pieces:?}: {:?} vs {:?}",
        ours.as_ref().err(),
        whole.as_ref().err()
    );
    let Ok((header, sink)) = ours else {
        return false;
    };
    let reference = safetensors::SafeTensors::deserialize(file)
        .unwrap_or_else(|e| panic!("we accepted a file the reference crate refuses: {e}"));
    assert_eq!(reference.len(), header.tensors.len(), "tensor count");
    for (t, data) in header.tensors.iter().zip(&sink.data) {
        let view = reference
            .tensor(&t.name)
            .unwrap_or_else(|e| panic!("tensor `{}` missing in the reference: {e}", t.name));
        let shape: Vec<u64> = view.shape().iter().map(|&d| d as u64).collect();
        assert_eq!(shape, t.shape, "shape of `{}`", t.name);
        assert_eq!(
            format!("{:?}", view.dtype()),
            t.dtype,
            "dtype of `{}`",
            t.name
        );
        assert_eq!(view.data(), &data[..], "bytes of `{}`", t.name);
    }
    true
}

/// A small valid checkpoint of the codebook's schema: one F32 tensor `w` of 3 values.
pub fn checkpoint(values: [f32; 3]) -> Vec<u8> {
    let header = br#"{"w":{"dtype":"F32","shape":[3],"data_offsets":[0,12]}}"#;
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

pub const PART_NAMES: &[&str] = &[
    "fingerprint",
    "features",
    "checkpoint",
    "metadata",
    "parent",
    "key",
    "bogus",
];

/// One part of the fuzz input's encoding (see [`UploadFixture::entry_upload`]).
pub fn encode_part(out: &mut Vec<u8>, name: usize, flags: u8, bytes: &[u8]) {
    out.push(name as u8);
    out.push(flags);
    out.extend_from_slice(&(bytes.len().min(u16::MAX as usize) as u16).to_le_bytes());
    out.extend_from_slice(&bytes[..bytes.len().min(u16::MAX as usize)]);
}

/// A temp data dir with codebook `fz` (d' = 3) holding a base and entry 1, so that `parent`
/// (a seq or `base`) and schema checks have something to meet.
pub struct UploadFixture {
    _dir: tempfile::TempDir,
    data_dir: PathBuf,
    svc: Arc<Service>,
}

fn chunk_files(data_dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for d in std::fs::read_dir(data_dir.join("chunks"))
        .into_iter()
        .flatten()
        .flatten()
    {
        for f in std::fs::read_dir(d.path()).into_iter().flatten().flatten() {
            out.push(f.path());
        }
    }
    out.sort();
    out
}

impl Default for UploadFixture {
    fn default() -> Self {
        Self::new()
    }
}

impl UploadFixture {
    pub fn new() -> UploadFixture {
        let dir = tempfile::tempdir().expect("a temp dir");
        let data_dir = dir.path().join("data");
        let (_, svc) = codemerge::open_app(
            &codemerge::store::Storage::embedded(&data_dir),
            Default::default(),
            Default::default(),
            Default::default(),
        )
        .expect("the store opens");
        let config = serde_json::from_str(r#"{"fingerprint_dim": 3}"#).unwrap();
        svc.create_codebook("fz", config).expect("the codebook");
        let mut base = BaseUpload::new(&svc, "fz").unwrap();
        base.feed(&checkpoint([0.5, -0.5, 1.0])).unwrap();
        base.finish().expect("the base");
        let mut up = EntryUpload::new(&svc, "fz").unwrap();
        up.part("fingerprint", false, b"[1, 0, 2]").unwrap();
        up.files.checkpoint_start(None).unwrap();
        up.files
            .checkpoint_data(&checkpoint([1.0, -1.0, 2.0]))
            .unwrap();
        up.files.checkpoint_end().unwrap();
        up.finish().expect("entry 1");
        UploadFixture {
            _dir: dir,
            data_dir,
            svc,
        }
    }

    /// Input: parts, each `[name index, flags, len u16 LE, bytes]` (name index mod 7 into
    /// [`PART_NAMES`]; flags bit 0 = sent as application/octet-stream, the rest + 1 = the
    /// piece size a checkpoint arrives in), driven as `http::entries` drives an upload. A
    /// failed upload must be a 4xx and leave the chunk files as they were; an accepted one is
    /// deleted again, which must also leave them as they were. Returns whether it was accepted.
    pub fn entry_upload(&self, input: &[u8]) -> bool {
        let before = chunk_files(&self.data_dir);
        let result = self.run_upload(input);
        let accepted = result.is_ok();
        let staged =
            std::fs::read_dir(self.data_dir.join("chunks").join("tmp")).map_or(0, |d| d.count());
        assert_eq!(
            staged, 0,
            "staged chunk files left after the upload ({result:?})"
        );
        match result {
            Ok(seq) => {
                assert!(seq > 1, "a new entry has a new seq, got {seq}");
                self.svc
                    .delete_entry("fz", seq)
                    .expect("the new entry deletes");
            }
            Err(e) => {
                let message = e.to_string();
                let api = ApiError::from(e);
                assert!(
                    api.status.is_client_error(),
                    "a bad upload is a 4xx, got {} {}: {message}",
                    api.status,
                    api.code
                );
            }
        }
        let mut after = chunk_files(&self.data_dir);
        after.retain(|f| f.parent().and_then(Path::file_name) != Some("tmp".as_ref()));
        let mut before = before;
        before.retain(|f| f.parent().and_then(Path::file_name) != Some("tmp".as_ref()));
        assert_eq!(before, after, "the chunk files changed");
        let (entries, _) = self.svc.list_entries("fz", 0, 10).unwrap();
        assert_eq!(entries.len(), 1, "only entry 1 is left");
        accepted
    }

    fn run_upload(&self, mut input: &[u8]) -> Result<u64, codemerge::codebook::Error> {
        let mut up = EntryUpload::new(&self.svc, "fz")?;
        while input.len() >= 4 {
            let name = PART_NAMES[usize::from(input[0]) % PART_NAMES.len()];
            let flags = input[1];
            let len = usize::from(u16::from_le_bytes([input[2], input[3]]));
            let bytes = &input[4..(4 + len).min(input.len())];
            input = &input[4 + bytes.len()..];
            if name == "checkpoint" {
                up.files.checkpoint_start(None)?;
                for piece in bytes.chunks(usize::from(flags >> 1) + 1) {
                    up.files.checkpoint_data(piece)?;
                }
                up.files.checkpoint_end()?;
            } else {
                up.part(name, flags & 1 == 1, bytes)?;
            }
        }
        let (result, _created) = up.finish()?;
        Ok(result.entry.seq)
    }
}
