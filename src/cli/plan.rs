//! `opgp plan`: one scene with its predicted occupancy, the k network plans, the refined plan
//! and the logged future, as a PNG.

use std::path::PathBuf;

use anyhow::Context;
use opgp::compute::{Compute, DeviceChoice};
use opgp::eval::picture::plan_scene;
use opgp::eval::{BUNDLED_MODEL, EvalConfig, NetworkStage1};
use opgp::features::FeatureConfig;
use opgp::refine::{Refiner, RefinerConfig};

/// Plan one scene and draw it: network plans (grey), the top-scoring one (red, Vanilla-IL),
/// the refined one (white, OPGP), the logged future (yellow), over the map, agents and
/// occupancy.
#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// Training run folder of the network (default: the bundled small model).
    #[arg(long, value_name = "RUN", default_value = BUNDLED_MODEL)]
    pub checkpoint: PathBuf,
    /// WOMD TFRecord file (or glob).
    #[arg(long, value_name = "FILE")]
    pub input: String,
    /// Index of the scenario among the records read (0 = first).
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    /// Output PNG.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Image pixels per grid cell.
    #[arg(long, default_value_t = 4)]
    pub scale: usize,
    /// auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

/// Runs the subcommand.
pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    let compute = Compute::resolve(args.device)?;
    let device = compute.burn_device()?;
    let checkpoint = super::bundled(&args.checkpoint);
    let net = NetworkStage1::load(&checkpoint, device)
        .with_context(|| format!("loading the network from {}", checkpoint.display()))?;
    let refiner = Refiner::new(RefinerConfig::default(), compute.gpu())?;
    let scenario = super::scenario_at(&args.input, args.index)?;
    let features = FeatureConfig::opgp();
    // plan_scene validates too; here to say what validation skipped or repaired.
    let valid = opgp::features::validate(&scenario, &features)
        .with_context(|| format!("scenario {} fails validation", scenario.scenario_id()))?;
    for (reason, n) in valid.repairs().iter() {
        eprintln!("repaired: {n} x {reason}");
    }
    let anchor =
        usize::try_from(scenario.current_time_index()).context("negative current_time_index")?;
    let img = plan_scene(
        &scenario,
        &features,
        anchor,
        &net,
        &refiner,
        &EvalConfig::default(),
        args.scale,
    )?;
    img.write_png(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} (scenario {})", args.out.display(), scenario.scenario_id());
    Ok(())
}
