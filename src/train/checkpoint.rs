//! The checkpoint of a run folder, swapped so that a crash at any point leaves a complete one.
//!
//! A checkpoint is a folder with `model.bpk`, `optimizer.bpk` and `state.json`. Saving:
//! 1. write and sync everything into `checkpoint.tmp/` (`state.json` last);
//! 2. if `checkpoint/` exists, rename it to `checkpoint.old/` (first removing an older
//!    `checkpoint.old/`, which is then redundant: `checkpoint/` is complete);
//! 3. rename `checkpoint.tmp/` to `checkpoint/`;
//! 4. remove `checkpoint.old/`.
//!
//! Folders become `checkpoint/` or `checkpoint.old/` only by renaming a complete
//! `checkpoint.tmp/`, so at every instant one of them is complete: a crash during 1 leaves the
//! old `checkpoint/`, between 2 and 3 only `checkpoint.old/`, after 3 both or the new one.
//! Resuming takes `checkpoint/` and falls back to `checkpoint.old/` ([`latest`]), and says
//! which.

use std::fs;
use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;

use super::{TrainError, TrainState, io};
use crate::model::Opgp;

/// The checkpoint folder of a run.
pub const CURRENT: &str = "checkpoint";
/// The previous checkpoint, kept until the new one is in place.
pub const PREVIOUS: &str = "checkpoint.old";
/// Where the next checkpoint is written before it is renamed into place.
pub const STAGING: &str = "checkpoint.tmp";

/// Which of a run's two checkpoint folders a resume uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    /// `checkpoint/`, the normal case.
    Current,
    /// `checkpoint.old/`: a save was interrupted between its two renames.
    Previous,
}

/// A checkpoint found in a run folder.
#[derive(Clone, Debug, PartialEq)]
pub struct ResumePoint {
    /// Its folder.
    pub dir: PathBuf,
    /// Which one it is.
    pub slot: Slot,
    /// Its `state.json`.
    pub state: TrainState,
}

fn sync_file(path: &Path) -> Result<(), TrainError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Saves a checkpoint as the module docs describe.
pub fn save(
    out: &Path,
    model: &Opgp,
    opt: &ModuleOptimizer,
    state: &TrainState,
) -> Result<(), TrainError> {
    let tmp = out.join(STAGING);
    let dst = out.join(CURRENT);
    let old = out.join(PREVIOUS);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    model.save(tmp.join("model.bpk"))?;
    sync_file(&tmp.join("model.bpk"))?;
    opt.save(tmp.join("optimizer.bpk"))
        .map_err(|e| TrainError::Invalid(format!("saving the optimiser state: {e}")))?;
    sync_file(&tmp.join("optimizer.bpk"))?;
    let json = serde_json::to_string_pretty(state)
        .map_err(|source| TrainError::Json { path: tmp.join("state.json"), source })?;
    crate::atomic_file::write(&tmp.join("state.json"), json.as_bytes())
        .map_err(io(&tmp.join("state.json")))?; // also syncs the folder, best effort
    if dst.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        fs::rename(&dst, &old).map_err(io(&dst))?;
    }
    fs::rename(&tmp, &dst).map_err(io(&dst))?;
    crate::atomic_file::sync_parent(&dst);
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

fn read_state(dir: &Path) -> Result<Option<TrainState>, TrainError> {
    let path = dir.join("state.json");
    let text = match fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(TrainError::Io { path, source }),
    };
    serde_json::from_str(&text).map(Some).map_err(|source| TrainError::Json { path, source })
}

/// The checkpoint a resume of `out` uses: `checkpoint/`, else `checkpoint.old/`, else none.
pub fn latest(out: &Path) -> Result<Option<ResumePoint>, TrainError> {
    for (name, slot) in [(CURRENT, Slot::Current), (PREVIOUS, Slot::Previous)] {
        let dir = out.join(name);
        if let Some(state) = read_state(&dir)? {
            return Ok(Some(ResumePoint { dir, slot, state }));
        }
    }
    Ok(None)
}

/// The weights file of a run folder: `checkpoint/model.bpk`, or `checkpoint.old/model.bpk`
/// when an interrupted save left only that one.
pub fn model_file(run: &Path) -> PathBuf {
    let current = run.join(CURRENT).join("model.bpk");
    let previous = run.join(PREVIOUS).join("model.bpk");
    if !current.is_file() && previous.is_file() { previous } else { current }
}
