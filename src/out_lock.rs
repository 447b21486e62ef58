//! One writer per output: an advisory lock (`flock`, through `std::fs::File::try_lock`) on a
//! lock file inside the output folder, taken by `eval`, `preprocess`, `train` and `merge`
//! before they write anything there. The OS drops the lock when the process ends, however it
//! ends (`kill -9` included), so there is nothing stale to clean up; the file itself stays
//! (removing it would let a third writer lock a new file while a second holds the old one).
//!
//! Readers never take it: `eval` can read a cache while `preprocess` adds to it. Sharded
//! commands lock per shard (`eval --shard 0/2` and `--shard 1/2` share a folder; two runs of
//! shard 0/2 do not), so the lock file's name carries the shard. The file holds the holder's
//! pid, which a refused writer names.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Why an output could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another process holds the lock.
    #[error(
        "{} is in use: another opgp (pid {}) holds its lock {}; wait for it to finish or give another --out",
        dir.display(),
        pid.map_or_else(|| "unknown".to_string(), |p| p.to_string()),
        path.display()
    )]
    Held {
        /// The output folder.
        dir: PathBuf,
        /// The lock file.
        path: PathBuf,
        /// The holder's pid, as it wrote it (none if unreadable).
        pid: Option<u32>,
    },
    /// The folder or the lock file could not be made or locked.
    #[error("locking {}", path.display())]
    Io {
        /// The lock file or folder.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

/// A held lock; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct OutLock {
    _file: File,
    path: PathBuf,
}

impl OutLock {
    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The lock file `name` (e.g. `eval-part-00000-of-00001`) of folder `dir`: `dir/.NAME.lock`.
pub fn lock_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!(".{name}.lock"))
}

/// Creates `dir` if needed and takes its lock `name` without waiting; [`LockError::Held`]
/// with the holder's pid when another process has it.
pub fn lock(dir: &Path, name: &str) -> Result<OutLock, LockError> {
    fs::create_dir_all(dir).map_err(|source| LockError::Io { path: dir.to_path_buf(), source })?;
    let path = lock_path(dir, name);
    let io = |source| LockError::Io { path: path.clone(), source };
    // Not truncated on open: the holder's pid must stay readable for a refused writer.
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let mut text = String::new();
            let pid = file.read_to_string(&mut text).ok().and_then(|_| text.trim().parse().ok());
            return Err(LockError::Held { dir: dir.to_path_buf(), path, pid });
        }
        Err(TryLockError::Error(e)) => return Err(io(e)),
    }
    file.set_len(0).map_err(io)?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    writeln!(file, "{}", std::process::id()).map_err(io)?;
    Ok(OutLock { _file: file, path })
}

/// True for the lock files [`lock`] makes (`.NAME.lock`): not outputs, so listings of results
/// and tests comparing output folders leave them out.
pub fn is_lock_file(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with('.') && n.ends_with(".lock"))
}
