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
