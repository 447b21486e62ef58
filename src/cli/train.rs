//! `opgp train`: train the stage-1 network on a sample cache.

use std::path::PathBuf;

use anyhow::Context;
use opgp::cache::folder_config;
use opgp::compute::{Compute, DeviceChoice};
use opgp::features::FeatureConfig;
use opgp::model::OpgpConfig;
use opgp::train::{TrainOptions, train_on, validate_run};

/// Train the OPGP network (AdamW, cosine warm restarts, gradient clipping) on cached samples.
///
/// The run folder gets `config.toml`, `metrics.csv` / `metrics.jsonl` (one row per epoch:
/// train losses and gradient norm; validation loss, occupancy PR-AUC and soft-IoU per class,
/// minADE / minFDE, top-1 ADE / FDE, top-1 = min-FDE rate, flow EPE) and `checkpoint/`
/// (replaced after each epoch so a crash leaves a complete one). Same seed on the CPU, same
/// loss curve. `--validate-only` prints a trained run's validation metrics on `--val-cache`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Network and schedule, e.g. assets/configs/small.toml or assets/configs/paper.toml.
    #[arg(long, value_name = "FILE", required_unless_present = "validate_only")]
    pub config: Option<PathBuf>,
    /// Cache folder written by `opgp preprocess`.
    #[arg(long, value_name = "DIR", required_unless_present = "validate_only")]
    pub cache: Option<PathBuf>,
    /// Run folder (created).
    #[arg(long, value_name = "RUN")]
    pub out: PathBuf,
    /// Validation cache; without it a hashed `val_fraction` of --cache is held out.
    #[arg(long, value_name = "DIR", required_if_eq("validate_only", "true"))]
    pub val_cache: Option<PathBuf>,
    /// Train nothing: print the validation metrics of the run folder's checkpoint on
    /// `--val-cache` as one JSON line.
    #[arg(long)]
    pub validate_only: bool,
    /// Continue from the run folder's last checkpoint (same config and seed).
    #[arg(long)]
    pub resume: bool,
    /// Start from this run folder's trained weights (its network config must match; a
    /// score-context head it lacks starts fresh), e.g. `--init assets/models/small` with
    /// `train.trainable = "score_context"` to train only that head.
    #[arg(long, value_name = "RUN")]
    pub init: Option<PathBuf>,
    /// Override the config's epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override the config's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// auto (wgpu on a hardware GPU, else the CPU), cpu (burn-flex; burn-ndarray with
    /// OPGP_CPU_BACKEND=ndarray) or gpu (wgpu, any adapter).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Train data-parallel on this many devices: the first N discrete GPUs with the gpu
    /// backend (WGPU_ADAPTER_NAME does not pick them), N replicas on the cores with cpu.
    /// Each batch is split between them (every part normalised by the whole batch, so the
    /// summed gradient is the batch's) and the summed gradient steps the optimiser on the
    /// first. Default: one per core on the CPU with flex (its elementwise kernels use one
    /// core each), else 1. Give it to reproduce a loss curve on a machine with another
    /// core count: the split changes float rounding.
    #[arg(long, value_name = "N")]
    pub devices: Option<usize>,
}

/// `--validate-only`: the run's validation metrics on `val_cache`, one JSON line.
fn validate_only(args: &TrainArgs, val_cache: &std::path::Path) -> anyhow::Result<()> {
    let features = folder_config(val_cache)?.unwrap_or_else(FeatureConfig::opgp);
    let compute = Compute::resolve(args.device)?;
    let device = compute.burn_devices(1)?.into_iter().next().context("no burn device")?;
    eprintln!("validating {} on {}", args.out.display(), compute.describe());
    let m = validate_run(&args.out, val_cache, &features, &device)
        .with_context(|| format!("validating {}", args.out.display()))?;
    println!("{}", serde_json::to_string(&m)?);
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    if args.validate_only {
        let val = args.val_cache.clone().context("--validate-only needs --val-cache")?;
        return validate_only(&args, &val);
    }
    let (Some(config_file), Some(cache)) = (args.config.clone(), args.cache.clone()) else {
        anyhow::bail!("--config and --cache are required to train");
    };
    // One trainer per run folder (two would interleave checkpoints).
    let _lock = opgp::out_lock::lock(&args.out, "train")?;
    let mut config = if args.resume && args.out.join("config.toml").is_file() {
        // A resumed run keeps the config it started with.
        OpgpConfig::from_file(args.out.join("config.toml"))?
    } else {
        OpgpConfig::from_file(&config_file)?
    };
    if let Some(e) = args.epochs {
        config.train.epochs = e;
    }
    if let Some(s) = args.seed {
        config.train.seed = s;
    }
    let features = folder_config(&cache)?.unwrap_or_else(FeatureConfig::opgp);
    let compute = Compute::resolve(args.device)?;
    let devices = compute.burn_devices(args.devices.unwrap_or_else(|| compute.parallel_parts()))?;
    eprintln!(
        "training on {}{}",
        compute.describe(),
        if devices.len() > 1 {
            format!(", data-parallel over {} devices", devices.len())
        } else {
            String::new()
        }
    );
    let opts = TrainOptions {
        config,
        cache,
        features,
        val_cache: args.val_cache,
        out: args.out.clone(),
        resume: args.resume,
        init: args.init.clone(),
        progress: true,
    };
    let history = train_on(&opts, &devices)
        .with_context(|| format!("training into {}", args.out.display()))?;
    if let (Some(first), Some(last)) = (history.first(), history.last()) {
        println!(
            "trained {} epochs: train loss {:.4} -> {:.4}; run folder {}",
            history.len(),
            first.train_loss,
            last.train_loss,
            args.out.display()
        );
    }
    Ok(())
}
