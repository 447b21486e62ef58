//! `opgp render`: a PNG of one scenario's sample.

use std::path::PathBuf;

use anyhow::Context;
use opgp::features::{sample_at, validate};
use opgp::render::{Future, render_scene};

/// Draw one scenario: road graph, agents with history trails, future occupancy per class in
/// colour (fainter = later), the SDC and its reference route.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// WOMD TFRecord file (or glob).
    #[arg(long, value_name = "FILE")]
    pub input: String,
    /// Index of the scenario among the records read (0 = first).
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    /// Output PNG.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Grid preset (`opgp` or `challenge`).
    #[arg(long, default_value = "opgp", value_parser = ["opgp", "challenge"])]
    pub grid: String,
    /// A TOML `FeatureConfig` instead of a preset.
    #[arg(long, value_name = "FILE", conflicts_with = "grid")]
    pub config: Option<PathBuf>,
    /// Image pixels per grid cell.
    #[arg(long, default_value_t = 6)]
    pub scale: usize,
    /// Anchor step (default: the scenario's current step).
    #[arg(long)]
    pub anchor: Option<usize>,
}

/// Runs the subcommand.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let cfg = super::features::load_config(args.config.as_deref(), &args.grid)?;
    let scenario = super::scenario_at(&args.input, args.index)?;
    let anchor = args.anchor.unwrap_or(scenario.current_time_index().max(0) as usize);
    let what = || format!("scenario {}", scenario.scenario_id());
    let valid = validate(&scenario, &cfg).with_context(what)?;
    for (reason, n) in valid.repairs().iter() {
        eprintln!("repaired: {n} x {reason}");
    }
    let sample = sample_at(&valid, &cfg, anchor).with_context(what)?;
    let img = render_scene(Some(valid.scenario()), &sample, &cfg, args.scale, Future::Logged);
    img.write_png(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {} ({}x{})", args.out.display(), img.width, img.height);
    Ok(())
}
