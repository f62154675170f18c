//! The machine's own rates, measured in the same run as the fleet so that its figures can be
//! read as ratios: `dd bs=4M conv=fsync` of one checkpoint file into the server's data
//! directory (the disk's write rate, what an upload is held to) and `cat` of K checkpoint
//! files to /dev/null (the read rate of a merge's inputs; the files were just written, so they
//! are in the page cache, as a merge's freshly uploaded inputs are). Each is the median of
//! three runs.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use crate::model::Model;
use crate::stats::median;

/// Seconds for one checkpoint (`dd`) and for K of them (`cat`).
pub struct Disk {
    pub write_s: f64,
    pub read_s: f64,
}

/// Checkpoint ids of the reference files, apart from every upload's.
const FIRST_ID: u64 = 3_000_000;

pub fn measure(data_dir: &Path, model: &Model, k: usize) -> Disk {
    let scratch = tempfile::tempdir().unwrap();
    let files: Vec<_> = (0..k as u64)
        .map(|i| {
            let path = scratch.path().join(format!("ref{i}.safetensors"));
            std::fs::write(&path, model.checkpoint(FIRST_ID + i)).unwrap();
            path
        })
        .collect();
    let out = data_dir.join("x");
    let write_s = median(
        (0..3)
            .map(|_| {
                let mut dd = Command::new("dd");
                dd.arg(format!("if={}", files[0].display()))
                    .arg(format!("of={}", out.display()))
                    .args(["bs=4M", "conv=fsync", "status=none"]);
                let s = timed(&mut dd);
                std::fs::remove_file(&out).unwrap();
                s
            })
            .collect(),
    );
    let read_s = median(
        (0..3)
            .map(|_| timed(Command::new("cat").args(&files).stdout(Stdio::null())))
            .collect(),
    );
    Disk { write_s, read_s }
}

/// Runs `cmd` to its end, which must succeed; its wall time in seconds.
fn timed(cmd: &mut Command) -> f64 {
    let t = Instant::now();
    let status = cmd.status().expect("the command runs");
    assert!(status.success(), "{cmd:?}: {status}");
    t.elapsed().as_secs_f64()
}
