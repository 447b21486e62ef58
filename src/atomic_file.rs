//! Files that appear whole or not at all: written to a temporary sibling (`NAME.tmp`), synced,
//! then renamed over the destination, so a crash or `kill -9` at any point leaves either the
//! previous complete file or the new complete one, never a half-written one.

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// The temporary sibling `path` is written to before the rename: `NAME.tmp` in the same folder
/// (a rename is only atomic within one file system).
pub fn temp_path(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    PathBuf::from(tmp)
}

/// Writes `bytes` to `path` atomically: temp file, `fsync`, rename, then a best-effort `fsync`
/// of the folder so the rename itself survives a power loss. On any error (a full disk, a
/// vanished folder) the temp file is removed and `path` keeps what it held.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = TempFile::new(temp_path(path));
    {
        let mut f = fs::File::create(tmp.path())?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    tmp.persist(path)?;
    sync_parent(path);
    Ok(())
}

/// A temporary file that is removed when dropped unless [`TempFile::persist`] renamed it into
/// place: an error or an early return while writing it leaves nothing behind (on a full disk
/// a left-over temp file would keep the disk full).
#[derive(Debug)]
pub struct TempFile {
    path: PathBuf,
    armed: bool,
}

impl TempFile {
    /// Guards `path` (which the caller then creates and writes).
    pub fn new(path: PathBuf) -> Self {
        Self { path, armed: true }
    }

    /// The temporary file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renames the temporary file to `dest`; on failure it is removed.
    pub fn persist(mut self, dest: &Path) -> io::Result<()> {
        fs::rename(&self.path, dest)?;
        self.armed = false;
        Ok(())
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if self.armed {
            // Best effort: it may not have been created yet.
            let _ = fs::remove_file(&self.path);
        }
    }
}

/// `fsync` of the folder holding `path`, ignoring errors (not every file system allows it).
pub fn sync_parent(path: &Path) {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && let Ok(d) = fs::File::open(dir)
    {
        let _ = d.sync_all();
    }
}
