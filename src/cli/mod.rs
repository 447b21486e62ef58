//! One module per subcommand: a clap `Args` struct and a `run` function.

pub mod bench;
pub mod eval;
pub mod features;
pub mod info;
pub mod inspect;
pub mod merge;
pub mod plan;
pub mod preprocess;
pub mod render;
pub mod score_occupancy;
pub mod synth;
pub mod train;

/// Where a bundled asset (`assets/models/small`, a path relative to the repository root)
/// is: relative to the current folder when it is there (a checkout, or a copy of `assets/`
/// beside the user), else in the crate's own folder as it was at build time
/// (`CARGO_MANIFEST_DIR`, which `cargo install --path` and a registry install keep), so the
/// binary finds its model from any folder. Other paths are returned as given.
pub fn bundled(path: &std::path::Path) -> std::path::PathBuf {
    let is_bundled = path.is_relative() && path.starts_with("assets");
    if !is_bundled || path.exists() {
        return path.to_path_buf();
    }
    let built = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    if built.exists() { built } else { path.to_path_buf() }
}

/// The scenario at `index` (0 = first) among the records of `input` (a file or glob), or a
/// one-line error naming both.
pub fn scenario_at(input: &str, index: usize) -> anyhow::Result<opgp::womd::Scenario> {
    let mut stream = opgp::womd::tfrecord::ScenarioStream::open(
        &[input],
        opgp::womd::tfrecord::ReaderOptions::default(),
    )?;
    match stream.nth(index) {
        Some(item) => Ok(item?.1),
        None => anyhow::bail!("{input} has no scenario at index {index}"),
    }
}
