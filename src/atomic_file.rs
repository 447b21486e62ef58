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
/// of the folder so the rename itself survives a power loss.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = temp_path(path);
    {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    sync_parent(path);
    Ok(())
}

/// `fsync` of the folder holding `path`, ignoring errors (not every file system allows it).
pub fn sync_parent(path: &Path) {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && let Ok(d) = fs::File::open(dir)
    {
        let _ = d.sync_all();
    }
}
