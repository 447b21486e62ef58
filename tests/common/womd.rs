//! Where the real WOMD scenario is, and skipping when it is absent.

use std::path::PathBuf;

/// `../shared/womd` beside the crate root; `None` (with a note) where it is absent, e.g. on a
/// user's machine: WOMD may not be redistributed, so it is never in the repository.
pub fn womd_dir(test: &str) -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/womd");
    if dir.join("waymo-open-dataset/motion_data_one_scenario.tfrecord").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "{test}: skipped: real WOMD data not found at {} (only on the project's machines)",
            dir.display()
        );
        None
    }
}

/// The one real scenario's TFRecord file.
pub fn real_scenario(test: &str) -> Option<PathBuf> {
    womd_dir(test).map(|d| d.join("waymo-open-dataset/motion_data_one_scenario.tfrecord"))
}
