//! [`ChunkStore`] on the file system: `chunks/ab/abcdef…` named by BLAKE3 hash.
//!
//! A write goes to `tmp/` first, is fsynced, renamed into place and the directory fsynced, so a
//! chunk file is either whole or absent after a crash. Leftover temporaries are removed at open.
//!
//! A new chunk is renamed into place only where no file of that name is (`RENAME_NOREPLACE`,
//! or a hard link where the file system lacks it): of two uploads that write the same chunk
//! at once, perhaps as deltas of different references, the first to publish keeps its file and
//! the other learns so from `publish`. Only `stage_over` renames over a stored file.

use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::{ChunkBytes, ChunkId, ChunkStore, Staged, Staging, StoreError, WRITE_ALIGN};

pub struct FsChunkStore {
    pub(super) root: PathBuf,
    tmp: PathBuf,
    counter: AtomicU64,
}

impl FsChunkStore {
    pub fn open(root: &Path) -> Result<FsChunkStore, StoreError> {
        let tmp = root.join("tmp");
        fs::create_dir_all(&tmp).map_err(|e| StoreError::from_io("creating the chunk store", e))?;
        let store = FsChunkStore {
            root: root.to_path_buf(),
            tmp,
            counter: AtomicU64::new(0),
        };
        store.clean_temporaries()?;
        Ok(store)
    }

    fn open_chunk(&self, id: &ChunkId) -> Result<File, StoreError> {
        match File::open(self.path(id)) {
            Ok(f) => Ok(f),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(StoreError::MissingChunk(*id))
            }
            Err(e) => Err(StoreError::from_io("opening a chunk", e)),
        }
    }

    /// Writes `data` to a temporary of its own for `publish` to move into place.
    fn write_tmp(&self, id: &ChunkId, data: &[u8], how: Staging) -> Result<Staged, StoreError> {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self
            .tmp
            .join(format!("{}.{}.{}", id.to_hex(), std::process::id(), n));
        if let Err(e) = write_new(&tmp, data) {
            let _ = fs::remove_file(&tmp);
            return Err(StoreError::from_io("writing a chunk", e));
        }
        Ok(Staged {
            id: *id,
            tmp: Some(tmp),
            how,
        })
    }

    fn path(&self, id: &ChunkId) -> PathBuf {
        let hex = id.to_hex();
        self.root.join(&hex[..2]).join(&hex)
    }
}

/// Asks the kernel to read a file into the page cache in the background. Best effort.
fn willneed(path: &Path) {
    use std::os::fd::AsRawFd;
    if let Ok(file) = File::open(path) {
        // SAFETY: an open file descriptor; the advice only schedules reads (pages already
        // cached cost a lookup). A failure just means no read-ahead.
        unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_WILLNEED) };
    }
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| StoreError::from_io("syncing a chunk directory", e))
}

/// Creates `path` holding `data`, not yet synced.
///
/// Aligned data (see [`WRITE_ALIGN`]) goes to the disk with direct I/O, which skips the page
/// cache: a buffered write copies every byte into freshly allocated cache pages, and on a VM
/// whose host takes back the guest's free memory, first touching those pages costs more than
/// the disk itself (3 s per GiB against 0.65 s measured, see PERFORMANCE.md). The fsync in
/// `publish` still makes the file and its size durable. A file system without direct I/O
/// (EINVAL) gets a buffered write.
fn write_new(path: &Path, data: &[u8]) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    if !data.is_empty()
        && data.len().is_multiple_of(WRITE_ALIGN)
        && (data.as_ptr() as usize).is_multiple_of(WRITE_ALIGN)
    {
        use std::os::unix::fs::OpenOptionsExt;
        let direct = fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(libc::O_DIRECT)
            .open(path)
            .and_then(|mut f| f.write_all(data));
        match direct {
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {}
            done => return done,
        }
    }
    File::create(path)?.write_all(data)
}

/// Moves `tmp` to `dest` unless a file is there: false when one is (`tmp` is left as it was).
fn rename_new(tmp: &Path, dest: &Path) -> std::io::Result<bool> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes());
        let (from, to) = (c(tmp)?, c(dest)?);
        // SAFETY: two NUL-terminated paths that outlive the call, which only reads them
        // (relative ones resolve against the working directory, as `fs::rename`'s do).
        let rc = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                from.as_ptr(),
                libc::AT_FDCWD,
                to.as_ptr(),
                libc::RENAME_NOREPLACE,
            )
        };
        let err = std::io::Error::last_os_error();
        match rc {
            0 => return Ok(true),
            _ if err.kind() == std::io::ErrorKind::AlreadyExists => return Ok(false),
            // A file system without RENAME_NOREPLACE: the link below refuses the same way.
            _ if matches!(err.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) => {}
            _ => return Err(err),
        }
    }
    match fs::hard_link(tmp, dest) {
        Ok(()) => fs::remove_file(tmp).map(|()| true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(e),
    }
}

/// Threads that wait on the disk at once in `publish`: concurrent fsyncs share ext4's journal
/// commits, so a batch costs about one wait instead of one per file.
const SYNC_THREADS: usize = 8;

fn parallel<T: Sync>(
    items: &[T],
    f: impl Fn(&T) -> Result<(), StoreError> + Sync,
) -> Result<(), StoreError> {
    let per = items.len().div_ceil(SYNC_THREADS).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(per)
            .map(|part| scope.spawn(|| part.iter().try_for_each(&f)))
            .collect();
        handles.into_iter().try_for_each(|h| {
            h.join()
                .unwrap_or(Err(StoreError::Io("a sync thread panicked".into())))
        })
    })
}

impl ChunkStore for FsChunkStore {
    fn stage(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        if self.path(id).exists() {
            return Ok(Staged {
                id: *id,
                tmp: None,
                how: Staging::Found,
            });
        }
        self.write_tmp(id, data, Staging::New)
    }

    /// Published by a rename over the stored file: readers that have it open keep the old one.
    fn stage_over(&self, id: &ChunkId, data: &[u8]) -> Result<Staged, StoreError> {
        self.write_tmp(id, data, Staging::Over)
    }

    fn publish(&self, staged: Vec<Staged>) -> Result<Vec<ChunkId>, StoreError> {
        let pending: Vec<(PathBuf, PathBuf, Staged)> = staged
            .into_iter()
            .filter_map(|s| Some((s.tmp.clone()?, self.path(&s.id), s)))
            .collect();
        let mut found = Vec::new();
        let result = (|| {
            parallel(&pending, |(tmp, _, _)| {
                File::open(tmp)
                    .and_then(|f| f.sync_all())
                    .map_err(|e| StoreError::from_io("syncing a chunk", e))
            })?;
            let mut dirs = std::collections::BTreeSet::new();
            for (tmp, dest, s) in &pending {
                let dir = dest.parent().expect("chunk paths have a parent");
                if dirs.insert(dir.to_path_buf()) {
                    fs::create_dir_all(dir)
                        .map_err(|e| StoreError::from_io("creating a chunk directory", e))?;
                }
                let io = |e| StoreError::from_io("renaming a chunk into place", e);
                if s.how == Staging::Over {
                    fs::rename(tmp, dest).map_err(io)?;
                } else if !rename_new(tmp, dest).map_err(io)? {
                    let _ = fs::remove_file(tmp);
                    found.push(s.id);
                }
            }
            let dirs: Vec<PathBuf> = dirs.into_iter().collect();
            parallel(&dirs, |d| sync_dir(d))
        })();
        if result.is_err() {
            for (tmp, _, _) in &pending {
                let _ = fs::remove_file(tmp);
            }
        }
        result.map(|()| found)
    }

    fn keeps_first(&self) -> Result<bool, StoreError> {
        Ok(true)
    }

    fn discard(&self, staged: Vec<Staged>) {
        for s in staged {
            if let Some(tmp) = s.tmp {
                let _ = fs::remove_file(tmp);
            }
        }
    }

    fn get(&self, id: &ChunkId) -> Result<Vec<u8>, StoreError> {
        let mut buf = Vec::new();
        self.open_chunk(id)?
            .read_to_end(&mut buf)
            .map_err(|e| StoreError::from_io("reading a chunk", e))?;
        if ChunkId::of(&buf) != *id {
            return Err(StoreError::CorruptChunk(*id));
        }
        Ok(buf)
    }

    fn load(&self, id: &ChunkId) -> Result<ChunkBytes, StoreError> {
        map_whole(&self.open_chunk(id)?)
    }

    fn prefetch(&self, id: &ChunkId) {
        willneed(&self.path(id));
    }

    fn read_ranges(&self, id: &ChunkId, ranges: &[(u64, usize)]) -> Result<Vec<u8>, StoreError> {
        read_ranges_of(&self.open_chunk(id)?, id, ranges)
    }

    fn len(&self, id: &ChunkId) -> Result<u64, StoreError> {
        match fs::metadata(self.path(id)) {
            Ok(m) => Ok(m.len()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(StoreError::MissingChunk(*id))
            }
            Err(e) => Err(StoreError::from_io("reading a chunk's length", e)),
        }
    }

    fn contains(&self, id: &ChunkId) -> Result<bool, StoreError> {
        Ok(self.path(id).exists())
    }

    fn remove(&self, id: &ChunkId) -> Result<(), StoreError> {
        match fs::remove_file(self.path(id)) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(StoreError::from_io("removing a chunk", e)),
        }
    }

    fn list(&self) -> Result<Vec<ChunkId>, StoreError> {
        let mut out = Vec::new();
        let io = |e| StoreError::from_io("listing chunks", e);
        for dir in fs::read_dir(&self.root).map_err(io)? {
            let dir = dir.map_err(io)?;
            if dir.file_name() == "tmp" || !dir.file_type().map_err(io)?.is_dir() {
                continue;
            }
            for f in fs::read_dir(dir.path()).map_err(io)? {
                let f = f.map_err(io)?;
                if let Some(id) = f.file_name().to_str().and_then(ChunkId::from_hex) {
                    out.push(id);
                }
            }
        }
        Ok(out)
    }

    fn available_bytes(&self) -> Result<Option<u64>, StoreError> {
        use std::os::unix::ffi::OsStrExt;
        let path = std::ffi::CString::new(self.root.as_os_str().as_bytes())
            .map_err(|_| StoreError::Io("the chunk directory's path has a NUL byte".into()))?;
        let mut st = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
        // SAFETY: `path` is a valid C string and `st` a writable statvfs for the call to fill.
        let rc = unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) };
        if rc != 0 {
            return Err(StoreError::from_io(
                "reading the free space of the chunk directory",
                std::io::Error::last_os_error(),
            ));
        }
        // SAFETY: statvfs returned 0, so it filled `st`.
        let st = unsafe { st.assume_init() };
        // The field types differ across platforms (u32 on some 32-bit ones).
        #[allow(clippy::unnecessary_cast)]
        Ok(Some(
            (st.f_bavail as u64).saturating_mul(st.f_frsize as u64),
        ))
    }

    fn clean_temporaries(&self) -> Result<usize, StoreError> {
        let io = |e| StoreError::from_io("cleaning chunk temporaries", e);
        let mut n = 0;
        for f in fs::read_dir(&self.tmp).map_err(io)? {
            fs::remove_file(f.map_err(io)?.path()).map_err(io)?;
            n += 1;
        }
        Ok(n)
    }
}

/// The bytes at `ranges` of chunk file `file` (see [`super::ChunkStore::read_ranges`]).
pub(super) fn read_ranges_of(
    file: &File,
    id: &ChunkId,
    ranges: &[(u64, usize)],
) -> Result<Vec<u8>, StoreError> {
    use std::os::unix::fs::FileExt;
    let mut out = vec![0u8; ranges.iter().map(|r| r.1).sum()];
    let mut at = 0;
    for &(off, len) in ranges {
        file.read_exact_at(&mut out[at..at + len], off)
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::UnexpectedEof => StoreError::CorruptChunk(*id),
                _ => StoreError::from_io("reading a chunk", e),
            })?;
        at += len;
    }
    Ok(out)
}

/// The whole of a chunk file, mapped (see [`Mapped`]).
pub(super) fn map_whole(file: &File) -> Result<ChunkBytes, StoreError> {
    let len = file
        .metadata()
        .map_err(|e| StoreError::from_io("reading a chunk's length", e))?
        .len() as usize;
    if len == 0 {
        return Ok(Box::new(Vec::new()));
    }
    Ok(Box::new(Mapped::of(file, len)?))
}

/// A whole chunk file mapped read-only: merges and downloads read chunks through this instead of
/// `read`, which saves a copy of every byte (a quarter of a merge's CPU time went to it).
///
/// Sound because chunk files are never written after they are renamed into place: they are
/// only ever unlinked, which leaves existing mappings intact. (A disk error while the mapping
/// is populated is an error return, see [`Mapped::populate`]; one while a page dropped from
/// the page cache meanwhile is read in again is a SIGBUS, where the same error through `read`
/// would fail the request either way.)
///
/// The mapping asks for huge pages (`MADV_HUGEPAGE`) before its pages are read in. Chunk
/// files are written with direct I/O, so their first read fills the page cache; read through
/// such a mapping, the kernel fills it with 2 MiB folios and maps each with one page-table
/// entry, where a plain mapping reads and maps 4 KiB pages one by one. On the development
/// machine (kernel 7.3, ext4), mapping and reading 256 MiB of direct-written 4 MiB chunk files
/// ran at 7.5-8 GB/s that way against 2.6-3.5 GB/s with 4 KiB pages (docs/PERFORMANCE.md,
/// "Chunks in huge pages"). The first reader of a chunk decides: an upload's read-back
/// (`ChunkSink::read_back`) maps it this way, and merges find it in 2 MiB folios while those
/// pages stay cached. A chunk brought back in by [`willneed`] (a merge's read-ahead hint,
/// after the page cache dropped it or after a restart) comes in 4 KiB pages. Not measured
/// with transparent huge pages set to `never`.
struct Mapped {
    ptr: std::ptr::NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is read-only and owned by this value; sharing `&[u8]` into it across
// threads is as safe as sharing any immutable byte slice.
unsafe impl Send for Mapped {}
unsafe impl Sync for Mapped {}

impl Mapped {
    fn of(file: &File, len: usize) -> Result<Mapped, StoreError> {
        let mapped = Mapped::map(file, len, 0)?;
        if mapped.populate()? {
            return Ok(mapped);
        }
        // A kernel without MADV_POPULATE_READ (before 5.14): map as before, populated at once.
        drop(mapped);
        Mapped::map(file, len, libc::MAP_POPULATE)
    }

    /// A private read-only mapping of the first `len` (> 0) bytes of `file`, with `flags`.
    fn map(file: &File, len: usize, flags: libc::c_int) -> Result<Mapped, StoreError> {
        use std::os::fd::AsRawFd;
        // SAFETY: a fresh private read-only mapping of `len` (> 0) bytes of an open file; the
        // result is checked before use.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE | flags,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(StoreError::from_io(
                "mapping a chunk",
                std::io::Error::last_os_error(),
            ));
        }
        let ptr = std::ptr::NonNull::new(ptr.cast::<u8>())
            .ok_or_else(|| StoreError::Io("mapping a chunk returned null".into()))?;
        Ok(Mapped { ptr, len })
    }

    /// Asks for huge pages (see the type's doc), then reads the whole mapping in now, as
    /// `MAP_POPULATE` would. False where the kernel has no `MADV_POPULATE_READ`. The huge-page
    /// advice is only advice: its result is not looked at. Of the reading's errors, a page
    /// that cannot be read (EFAULT, where a later access would be a SIGBUS) or is poisoned
    /// (EHWPOISON) fails the read here; any other (ENOMEM under a memory limit, EINTR) leaves
    /// the pages to be faulted in as they are read, as `MAP_POPULATE` silently did.
    fn populate(&self) -> Result<bool, StoreError> {
        // SAFETY: advice on exactly the mapping this value owns; neither call changes its
        // contents or lifetime.
        unsafe {
            libc::madvise(self.ptr.as_ptr().cast(), self.len, libc::MADV_HUGEPAGE);
            if libc::madvise(self.ptr.as_ptr().cast(), self.len, libc::MADV_POPULATE_READ) == 0 {
                return Ok(true);
            }
        }
        let err = std::io::Error::last_os_error();
        match err.raw_os_error() {
            Some(libc::EINVAL) | Some(libc::ENOSYS) => Ok(false),
            Some(libc::EFAULT) | Some(libc::EHWPOISON) => Err(StoreError::Io(format!(
                "a chunk file could not be read from the disk: {err}"
            ))),
            _ => Ok(true),
        }
    }
}

impl AsRef<[u8]> for Mapped {
    fn as_ref(&self) -> &[u8] {
        // SAFETY: `ptr` is a live mapping of `len` readable bytes until `drop`.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in `of`; no slice into it outlives `self`.
        unsafe { libc::munmap(self.ptr.as_ptr().cast(), self.len) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Aligned data takes the direct-I/O path, the rest the buffered one; both read back whole.
    #[test]
    fn aligned_and_unaligned_chunks_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let store = FsChunkStore::open(dir.path()).unwrap();
        let mut mem = vec![0u8; 3 * WRITE_ALIGN];
        let start = mem.as_ptr().align_offset(WRITE_ALIGN);
        for (i, b) in mem.iter_mut().enumerate() {
            *b = (i % 251) as u8;
        }
        let aligned = &mem[start..start + 2 * WRITE_ALIGN];
        let unaligned = &mem[start + 1..start + 1000];
        let staged = [aligned, unaligned]
            .iter()
            .map(|d| store.stage(&ChunkId::of(d), d).unwrap())
            .collect();
        store.publish(staged).unwrap();
        for d in [aligned, unaligned] {
            assert_eq!(store.get(&ChunkId::of(d)).unwrap(), d);
        }
        assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
    }

    /// A mapped load gives the stored bytes (an empty chunk too), whatever happens to the file
    /// name afterwards (the sweep unlinks; a mapping stays valid).
    #[test]
    fn load_maps_the_stored_bytes_and_outlives_an_unlink() {
        let dir = tempfile::tempdir().unwrap();
        let store = FsChunkStore::open(dir.path()).unwrap();
        let data: Vec<u8> = (0..100_000u32).map(|i| (i * 7 % 256) as u8).collect();
        for d in [&data[..], &[][..]] {
            let id = ChunkId::of(d);
            let staged = vec![store.stage(&id, d).unwrap()];
            store.publish(staged).unwrap();
            let loaded = store.load(&id).unwrap();
            assert_eq!(store.len(&id).unwrap(), d.len() as u64);
            store.remove(&id).unwrap();
            assert_eq!(loaded.as_ref().as_ref(), d);
            assert!(matches!(store.load(&id), Err(StoreError::MissingChunk(_))));
            assert!(matches!(store.len(&id), Err(StoreError::MissingChunk(_))));
        }
    }
}
