//! `opgp bench`: the tool's own throughput measurements.

use std::path::PathBuf;
use std::time::Instant;

use burn::optim::AdamWConfig;
use opgp::compute::{Compute, DeviceChoice};
use opgp::model::{HostBatch, Opgp, OpgpConfig, synthetic_batch};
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
    /// Stage 1: training steps per second (forward, loss, backward, gradient-norm clipping,
    /// AdamW: the step `opgp train` takes) on a synthetic batch, fresh weights.
    Train(TrainBenchArgs),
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
    /// `cpu` (burn-flex, one part of the batch per core; burn-ndarray with
    /// `OPGP_CPU_BACKEND=ndarray`) or `gpu` (burn-wgpu, the software adapter too); `auto` takes a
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

/// Options of `opgp bench train`.
#[derive(clap::Args, Debug)]
pub struct TrainBenchArgs {
    /// Network config (TOML); the paper config (`assets/configs/paper.toml`) when absent. Its
    /// `[train]` table gives the weight decay and the clipping norm.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Samples per step (B); the config's `train.batch_size` when absent.
    #[arg(long)]
    pub batch: Option<usize>,
    /// `cpu` (burn-flex, or burn-ndarray with `OPGP_CPU_BACKEND=ndarray`) or `gpu` (burn-wgpu,
    /// the software adapter too); `auto` takes a hardware GPU when there is one.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Untimed steps first (allocation, shader compilation).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Timed steps (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Seed of the weights and the synthetic batch.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Print one JSON object (with `samples_per_s` and `steps_per_s`) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Result of `opgp bench train`.
#[derive(Debug, serde::Serialize)]
pub struct TrainBenchReport {
    /// `cpu` or `gpu`.
    pub device: String,
    /// Which burn backend ran the network (`flex`, `ndarray`, `wgpu`).
    pub backend: String,
    /// Adapter name on the GPU.
    pub adapter: Option<String>,
    /// The config file, or `paper` for the built-in default.
    pub config: String,
    /// B.
    pub batch: usize,
    /// Data-parallel replicas the batch was cut into (the CPU's cores with flex).
    pub replicas: usize,
    /// Input grid side.
    pub grid: usize,
    /// 1 / median seconds per step.
    pub steps_per_s: f64,
    /// B / median seconds per step.
    pub samples_per_s: f64,
    /// Median seconds per step (up to the readback of the loss and the update's last kernel).
    pub seconds_per_step: f64,
    /// Seconds of every timed step.
    pub runs_s: Vec<f64>,
}

/// Result of `opgp bench forward`.
#[derive(Debug, serde::Serialize)]
pub struct ForwardBenchReport {
    /// `cpu` or `gpu`.
    pub device: String,
    /// Which burn backend ran the network (`flex`, `ndarray`, `wgpu`).
    pub backend: String,
    /// Adapter name on the GPU.
    pub adapter: Option<String>,
    /// The config file, or `paper` for the built-in default.
    pub config: String,
    /// B.
    pub batch: usize,
    /// Parts the batch was cut into, run in parallel threads (the CPU's cores with flex).
    pub parts: usize,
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
        BenchWhat::Train(a) => train(a),
    }
}

/// The network config of `--config` (the paper's without one) and its label.
fn network_config(path: Option<&std::path::Path>) -> anyhow::Result<(OpgpConfig, String)> {
    Ok(match path {
        Some(p) => (OpgpConfig::from_file(p)?, p.display().to_string()),
        None => (OpgpConfig::paper(), "paper".to_string()),
    })
}

/// `flex`, `ndarray` or `wgpu`: the burn backend that runs the network on `compute`.
fn backend_name(compute: &Compute) -> String {
    match compute {
        Compute::Gpu(_) => "wgpu".to_string(),
        Compute::Cpu(b) => b.name().to_string(),
    }
}

/// `warmup` untimed calls of `pass`, then `repeats` timed ones: their seconds.
fn timed_runs(
    warmup: usize,
    repeats: usize,
    mut pass: impl FnMut() -> anyhow::Result<f64>,
) -> anyhow::Result<Vec<f64>> {
    for _ in 0..warmup {
        pass()?;
    }
    (0..repeats).map(|_| pass()).collect()
}

fn train(a: TrainBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.repeats > 0, "--repeats must be at least 1");
    let (cfg, label) = network_config(a.config.as_deref())?;
    cfg.validate()?;
    let batch = a.batch.unwrap_or(cfg.train.batch_size);
    anyhow::ensure!(batch > 0, "--batch must be at least 1");
    let compute = Compute::resolve(a.device)?;
    let device = compute.burn_device()?.autodiff();
    device.seed(a.seed);
    let mut model = Some(Opgp::new(&cfg, &device)?);
    let (input, targets) = synthetic_batch(&cfg, batch, a.seed);
    let host = HostBatch { input, targets };
    let mut opt = AdamWConfig::new().with_weight_decay(cfg.train.weight_decay as f32).init();
    // As `opgp train` runs it: data-parallel replicas on the CPU's cores with flex.
    let devices = vec![device; compute.parallel_parts().min(batch)];
    let mut step = 0u64;
    let pass = || -> anyhow::Result<f64> {
        let m = model.take().ok_or_else(|| anyhow::anyhow!("a previous step failed"))?;
        let t = Instant::now();
        let s = opgp::train::train_step(m, &mut opt, &cfg, &host, &devices, step, cfg.train.lr)?;
        // The step read its loss back; wait for the update's last kernel too.
        devices[0].sync().map_err(|e| anyhow::anyhow!("waiting for the device: {e:?}"))?;
        let seconds = t.elapsed().as_secs_f64();
        anyhow::ensure!(s.terms[0].is_finite(), "the loss is {} at step {step}", s.terms[0]);
        model = Some(s.model);
        step += 1;
        Ok(seconds)
    };
    let runs_s = timed_runs(a.warmup, a.repeats, pass)?;
    let seconds_per_step = median(&runs_s);
    let report = TrainBenchReport {
        device: if compute.gpu().is_some() { "gpu" } else { "cpu" }.to_string(),
        backend: backend_name(&compute),
        adapter: compute.gpu().map(|g| g.info.name.clone()),
        config: label,
        batch,
        replicas: devices.len(),
        grid: cfg.input.grid,
        steps_per_s: 1.0 / seconds_per_step,
        samples_per_s: batch as f64 / seconds_per_step,
        seconds_per_step,
        runs_s,
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "train: {} config, B={} ({} replicas), grid {} on {} ({}){}: {:.2} steps/s, {:.1} samples/s ({:.3} s per step, median of {})",
            report.config,
            report.batch,
            report.replicas,
            report.grid,
            report.device,
            report.backend,
            report.adapter.as_deref().map(|n| format!(", {n}")).unwrap_or_default(),
            report.steps_per_s,
            report.samples_per_s,
            report.seconds_per_step,
            report.runs_s.len(),
        );
    }
    Ok(())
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
    let (cfg, label) = network_config(a.config.as_deref())?;
    let compute = Compute::resolve(a.device)?;
    let device = compute.burn_device()?;
    device.seed(a.seed);
    let model = Opgp::new(&cfg, &device)?;
    let (hi, _) = synthetic_batch(&cfg, a.batch, a.seed);
    // On the CPU the batch is cut into parts run in parallel threads, as `opgp eval` runs it
    // (`Compute::parallel_parts`).
    let inputs = opgp::model::part_ranges(a.batch, compute.parallel_parts())
        .into_iter()
        .map(|r| hi.slice(r).to_tensors(&cfg, &device))
        .collect::<Result<Vec<_>, _>>()?;
    let pass = || -> anyhow::Result<f64> {
        let t = Instant::now();
        let outs = opgp::model::forward_parts(&model, &inputs);
        // burn is lazy: wait for the pass's last kernel.
        device.sync().map_err(|e| anyhow::anyhow!("waiting for the device: {e:?}"))?;
        drop(outs);
        Ok(t.elapsed().as_secs_f64())
    };
    let runs_s = timed_runs(a.warmup, a.repeats, pass)?;
    let seconds_per_batch = median(&runs_s);
    let report = ForwardBenchReport {
        device: if compute.gpu().is_some() { "gpu" } else { "cpu" }.to_string(),
        backend: backend_name(&compute),
        adapter: compute.gpu().map(|g| g.info.name.clone()),
        config: label,
        batch: a.batch,
        parts: inputs.len(),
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
            "forward: {} config, B={} ({} parts), grid {} on {} ({}){}: {:.1} samples/s ({:.3} s per batch, median of {})",
            report.config,
            report.batch,
            report.parts,
            report.grid,
            report.device,
            report.backend,
            report.adapter.as_deref().map(|n| format!(", {n}")).unwrap_or_default(),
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
