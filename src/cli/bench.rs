//! `opgp bench`: the tool's own throughput measurements.

use std::path::PathBuf;
use std::time::Instant;

use opgp::compute::{Compute, DeviceChoice};
use opgp::model::{Opgp, OpgpConfig, synthetic_batch};
use opgp::refine::bench::{BenchOptions, bench_refine};

/// Measure throughput of a pipeline stage on synthetic inputs.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchWhat,
}

/// What to measure.
#[derive(clap::Subcommand, Debug)]
pub enum BenchWhat {
    /// Stage 2: refined plans per second for a deterministic synthetic batch.
    Refine(RefineBenchArgs),
    /// Stage 1: network inference (forward pass) samples per second on a synthetic batch,
    /// with freshly initialised weights (the speed does not depend on them).
    Forward(ForwardBenchArgs),
}

/// Options of `opgp bench forward`.
#[derive(clap::Args, Debug)]
pub struct ForwardBenchArgs {
    /// Network config (TOML); the paper config (`assets/configs/paper.toml`) when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Samples per batch (B).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// `cpu` (burn-ndarray) or `gpu` (burn-wgpu, the software adapter too); `auto` takes a
    /// hardware GPU when there is one.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Untimed passes first (shader compilation, autotuning, allocation).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Timed passes (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Seed of the weights and the synthetic batch.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Print one JSON object (with `samples_per_s`) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Result of `opgp bench forward`.
#[derive(Debug, serde::Serialize)]
pub struct ForwardBenchReport {
    /// `cpu` or `gpu`.
    pub device: String,
    /// Adapter name on the GPU.
    pub adapter: Option<String>,
    /// The config file, or `paper` for the built-in default.
    pub config: String,
    /// B.
    pub batch: usize,
    /// Input grid side.
    pub grid: usize,
    /// Whether burn's fusion and autotune are compiled in (`gpu-fast`).
    pub fusion_autotune: bool,
    /// B / median seconds per pass.
    pub samples_per_s: f64,
    /// Median seconds per pass (forward and the wait for its last kernel).
    pub seconds_per_batch: f64,
    /// Seconds of every timed pass.
    pub runs_s: Vec<f64>,
}

/// Options of `opgp bench refine`.
#[derive(clap::Args, Debug)]
pub struct RefineBenchArgs {
    /// Problems per batch (B).
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Gauss-Newton iteration limit.
    #[arg(long, default_value_t = 50)]
    pub iters: u32,
    /// `cpu` (CPU twins, rayon over problems) or `gpu` (WGSL kernels, any adapter including
    /// the software one); `auto` takes a hardware GPU when there is one.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Timed repetitions (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Seed of the synthetic batch.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Run every iteration up to `--iters` (convergence tests off): the worst case per plan.
    #[arg(long)]
    pub no_early_stop: bool,
    /// Print one JSON object (with `plans_per_s`) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs the subcommand.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchWhat::Refine(a) => refine(a),
        BenchWhat::Forward(a) => forward(a),
    }
}

/// The median of `v` (not empty).
fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn forward(a: ForwardBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.batch > 0, "--batch must be at least 1");
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let (cfg, label) = match &a.config {
        Some(p) => (OpgpConfig::from_file(p)?, p.display().to_string()),
        None => (OpgpConfig::paper(), "paper".to_string()),
    };
    let compute = Compute::resolve(a.device)?;
    let device = compute.burn_device()?;
    device.seed(a.seed);
    let model = Opgp::new(&cfg, &device)?;
    let (hi, _) = synthetic_batch(&cfg, a.batch, a.seed);
    let input = hi.to_tensors(&cfg, &device)?;
    let pass = || -> anyhow::Result<f64> {
        let t = Instant::now();
        let out = model.forward(&input);
        // burn is lazy: wait for the pass's last kernel.
        device.sync().map_err(|e| anyhow::anyhow!("waiting for the device: {e:?}"))?;
        drop(out);
        Ok(t.elapsed().as_secs_f64())
    };
    for _ in 0..a.warmup {
        pass()?;
    }
    let runs_s = (0..a.repeats).map(|_| pass()).collect::<anyhow::Result<Vec<f64>>>()?;
    let seconds_per_batch = median(&runs_s);
    let report = ForwardBenchReport {
        device: if compute.gpu().is_some() { "gpu" } else { "cpu" }.to_string(),
        adapter: compute.gpu().map(|g| g.info.name.clone()),
        config: label,
        batch: a.batch,
        grid: cfg.input.grid,
        fusion_autotune: opgp::gpu::burn_interop::FUSION_AND_AUTOTUNE,
        samples_per_s: a.batch as f64 / seconds_per_batch,
        seconds_per_batch,
        runs_s,
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "forward: {} config, B={}, grid {} on {}{}: {:.1} samples/s ({:.3} s per batch, median of {})",
            report.config,
            report.batch,
            report.grid,
            report.device,
            report.adapter.as_deref().map(|n| format!(" ({n})")).unwrap_or_default(),
            report.samples_per_s,
            report.seconds_per_batch,
            report.runs_s.len(),
        );
    }
    Ok(())
}

fn refine(a: RefineBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.batch > 0, "--batch must be at least 1");
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let compute = Compute::resolve(a.device)?;
    let gpu = compute.gpu();
    let opts = BenchOptions {
        batch: a.batch,
        iters: a.iters,
        seed: a.seed,
        repeats: a.repeats,
        no_early_stop: a.no_early_stop,
    };
    let report = bench_refine(&opts, gpu)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "refine: B={} iters<={} on {}{}: {:.0} plans/s ({:.3} s per batch, median of {}), mean {:.1} iterations, {} converged",
            report.batch,
            report.iters,
            report.device,
            report.adapter.as_deref().map(|n| format!(" ({n})")).unwrap_or_default(),
            report.plans_per_s,
            report.seconds_per_batch,
            report.runs_s.len(),
            report.mean_iterations,
            report.converged,
        );
    }
    Ok(())
}
