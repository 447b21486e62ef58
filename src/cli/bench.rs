//! `opgp bench`: the tool's own throughput measurements.

use opgp::compute::{Compute, DeviceChoice};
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
    }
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
