//! `opgp inspect`: one summary per scenario in TFRecord files.

use std::io::Write;

use anyhow::Context;
use opgp::womd::ScenarioSummary;
use opgp::womd::tfrecord::{ReaderOptions, ScenarioStream};

/// Summarise every scenario in WOMD TFRecord files.
#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// TFRecord files or globs (quote globs), e.g. 'training/*.tfrecord-*'.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<String>,
    /// One JSON object per line (keys: scenario_id, num_steps, current_time_index,
    /// sdc_track_index, tracks, valid_states, map_features, dynamic_map_states, lane_states).
    #[arg(long)]
    pub json: bool,
    /// Skip corrupt records (bad CRC, truncated, not a Scenario), report how many, and go on.
    #[arg(long)]
    pub skip_corrupt: bool,
}

/// Runs the subcommand.
pub fn run(args: InspectArgs) -> anyhow::Result<()> {
    let options = ReaderOptions { skip_corrupt: args.skip_corrupt, ..ReaderOptions::default() };
    let mut stream = ScenarioStream::open(&args.files, options)?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut count = 0usize;
    for item in stream.by_ref() {
        let (src, scenario) = item?;
        let summary = ScenarioSummary::of(&scenario);
        if args.json {
            writeln!(out, "{}", serde_json::to_string(&summary)?)?;
        } else {
            writeln!(out, "{}  ({} @ byte {})", summary.to_text(), src.path.display(), src.offset)?;
        }
        count += 1;
    }
    out.flush().context("writing to stdout")?;
    let skipped: Vec<String> = stream.skipped().map(|e| e.to_string()).collect();
    if args.skip_corrupt {
        for e in &skipped {
            eprintln!("skipped: {e}");
        }
        eprintln!("{count} scenarios read, {} corrupt records skipped", skipped.len());
    }
    Ok(())
}
