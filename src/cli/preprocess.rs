//! `opgp preprocess`: scenarios → cached samples, one cache shard per input file.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use opgp::cache::{FailuresFile, build_shard, failures_path, shard_paths};
use opgp::features::FeatureConfig;
use opgp::womd::tfrecord::{ReaderOptions, expand_paths};

/// Turn WOMD scenarios into cached training / evaluation samples.
///
/// Each input file becomes one shard `DIR/<file name>.opgc`. Shards are written to a temp file
/// and renamed when complete, so rerunning after an interruption redoes only missing shards.
/// A folder built with another feature config is refused, and so is a finished shard whose
/// input has changed since (`DIR/<file name>.opgc.source.json` records the input's length and
/// CRC-32C). Every scenario is validated first
/// (10 Hz timestamps, finite and bounded values, positive sizes, a valid SDC): scenarios that
/// cannot be processed are skipped, and repairs (an agent dropped, a map point removed) made;
/// both are counted by reason and listed in `DIR/<file name>.opgc.failures.json`
/// (`{"skipped": [...], "repaired": [...]}`); they do not stop the run.
#[derive(clap::Args, Debug)]
pub struct PreprocessArgs {
    /// WOMD TFRecord files, globs (quote globs) or folders (a folder means its `*.tfrecord*`
    /// files, sorted; an error when it has none).
    #[arg(long, required = true, num_args = 1.., value_name = "FILES|GLOB")]
    pub input: Vec<String>,
    /// Output cache folder (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Process only shard I of N of the input files (file i goes to shard i mod N). Without it,
    /// I comes from SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX when `--num-shards` is given.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Number of shards N when I comes from the environment (Slurm array, Kubernetes
    /// indexed Job).
    #[arg(long, value_name = "N", conflicts_with = "shard")]
    pub num_shards: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
    /// Feature preset (`opgp` or `challenge`).
    #[arg(long, default_value = "opgp", value_parser = ["opgp", "challenge"])]
    pub grid: String,
    /// A TOML `FeatureConfig` instead of a preset.
    #[arg(long, value_name = "FILE", conflicts_with = "grid")]
    pub config: Option<PathBuf>,
    /// Skip corrupt TFRecord records (counted) instead of failing the file.
    #[arg(long)]
    pub skip_corrupt: bool,
    /// Also take a sample every N steps after the current one while the future still fits
    /// (the feature config's `anchor_stride`; 10 gives 4 samples per 9.1 s scene). Overrides
    /// the preset's or the config file's value; part of the cache's config hash.
    #[arg(long, value_name = "N")]
    pub anchor_stride: Option<usize>,
    /// Accept inputs that give no samples at all (an empty cache); without it that is an
    /// error (exit 1) for an unsharded run.
    #[arg(long)]
    pub allow_empty: bool,
}

/// (I, N) from `--shard`, or from the environment with `--num-shards`.
fn shard_of(args: &PreprocessArgs) -> anyhow::Result<(usize, usize)> {
    if let Some(s) = &args.shard {
        let (i, n) = s.split_once('/').with_context(|| format!("--shard {s:?}: expected I/N"))?;
        let i: usize =
            i.trim().parse().with_context(|| format!("--shard {s:?}: I is not a number"))?;
        let n: usize =
            n.trim().parse().with_context(|| format!("--shard {s:?}: N is not a number"))?;
        if n == 0 || i >= n {
            bail!("--shard {s}: need 0 <= I < N");
        }
        return Ok((i, n));
    }
    if let Some(n) = args.num_shards {
        for var in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
            if let Ok(v) = std::env::var(var) {
                let i: usize = v.parse().with_context(|| format!("{var}={v:?} is not an index"))?;
                if i >= n {
                    bail!("{var}={i} is not below --num-shards {n}");
                }
                return Ok((i, n));
            }
        }
        bail!("--num-shards needs SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX in the environment");
    }
    Ok((0, 1))
}

/// Checks (or writes) `DIR/features.json`, the config the folder is built with.
fn check_folder(out: &Path, cfg: &FeatureConfig) -> anyhow::Result<()> {
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let manifest = out.join(opgp::cache::MANIFEST);
    let hash = format!("{:016x}", cfg.hash());
    if manifest.exists() {
        let text = fs::read_to_string(&manifest)
            .with_context(|| format!("reading {}", manifest.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", manifest.display()))?;
        let found = v["config_hash"].as_str().unwrap_or("?");
        if found != hash {
            bail!(
                "{} was built with feature config hash {found}, this run uses {hash}; use its config (see features.json) or another --out folder",
                out.display()
            );
        }
        return Ok(());
    }
    let v = serde_json::json!({ "config_hash": hash, "format_version": opgp::cache::VERSION, "config": cfg });
    opgp::atomic_file::write(&manifest, serde_json::to_string_pretty(&v)?.as_bytes())
        .with_context(|| format!("writing {}", manifest.display()))?;
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: PreprocessArgs) -> anyhow::Result<()> {
    let mut cfg = super::features::load_config(args.config.as_deref(), &args.grid)?;
    if let Some(n) = args.anchor_stride {
        cfg.anchor_stride = n;
    }
    cfg.validate()?;
    let (shard, num_shards) = shard_of(&args)?;
    let all = expand_paths(&args.input)?;
    // Checked over every input, not just this shard's, so all shards of a job agree.
    let dests = shard_paths(&args.out, &all)?;
    // One writer per shard of the cache folder (shards of one job write different files),
    // taken once the inputs are known to be usable and before anything is written.
    let _lock = opgp::out_lock::lock(&args.out, &format!("preprocess-{shard}-of-{num_shards}"))?;
    let files: Vec<(PathBuf, PathBuf)> = all
        .into_iter()
        .zip(dests)
        .enumerate()
        .filter(|(i, _)| i % num_shards == shard)
        .map(|(_, p)| p)
        .collect();
    check_folder(&args.out, &cfg)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("starting worker threads")?;
    let options = ReaderOptions { skip_corrupt: args.skip_corrupt, ..ReaderOptions::default() };
    let bar = ProgressBar::new(files.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} files  {msg}  [{elapsed_precise}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let (mut scenarios, mut samples, mut new_samples, mut bytes, mut resumed) =
        (0usize, 0usize, 0usize, 0u64, 0usize);
    let mut failures: BTreeMap<String, usize> = BTreeMap::new();
    let mut repaired: BTreeMap<String, u64> = BTreeMap::new();
    for (file, dest) in &files {
        let done = scenarios;
        let mut report = pool
            .install(|| {
                build_shard(file, dest, &cfg, options, |n| {
                    bar.set_message(format!("{} scenarios", done + n))
                })
            })
            // The shard's own path is in every error below this (named once, not twice).
            .with_context(|| format!("building the cache shard of {}", file.display()))?;
        scenarios += report.scenarios;
        samples += report.samples;
        if report.resumed {
            resumed += 1;
            // The counts of a shard built earlier live in its failures file.
            if let Some(f) = FailuresFile::read(&failures_path(dest))? {
                report.failures = f.skipped;
                report.repairs = f.repaired;
            }
        } else {
            new_samples += report.samples;
            bytes += report.bytes;
        }
        for (reason, n) in report.failure_counts() {
            *failures.entry(reason).or_default() += n;
        }
        for (reason, n) in report.repair_counts() {
            *repaired.entry(reason).or_default() += n;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    eprintln!(
        "shard {shard}/{num_shards}: {} files ({resumed} already done), {scenarios} scenarios read, {samples} samples in the cache, {new_samples} new: {bytes} bytes ({:.0} B/sample), {:.1} s",
        files.len(),
        bytes as f64 / new_samples.max(1) as f64,
        start.elapsed().as_secs_f64()
    );
    for (reason, n) in &failures {
        eprintln!("  not processed: {n} x {reason}");
    }
    for (reason, n) in &repaired {
        eprintln!("  repaired: {n} x {reason}");
    }
    if samples == 0 && num_shards == 1 && !args.allow_empty {
        anyhow::bail!(
            "no samples made from {} ({scenarios} scenarios read): the cache in {} is empty (pass --allow-empty to accept that)",
            args.input.join(" "),
            args.out.display()
        );
    }
    Ok(())
}
