//! `opgp synth`: write synthetic WOMD scenario shards (see `opgp::synth`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};

use opgp::synth::{self, Family, SynthConfig, check::Figures, shard_name};
use opgp::womd::ScenarioSummary;
use opgp::womd::tfrecord::{ReaderOptions, ScenarioStream};

/// Generate synthetic scenarios in the exact WOMD format (TFRecord shards of `Scenario`
/// protos: 91 steps at 10 Hz, current step 10, SDC, tracks to predict, lane graph, signals).
///
/// Scene i depends only on (seed, i): the same seed and arguments give the same bytes,
/// whatever the thread count or shard split. Families are used round-robin by scene index.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output directory (created if missing). Shards are named
    /// `synth-00000-of-00004.tfrecord`; stale `synth-*-of-*.tfrecord` shards of another split
    /// are removed.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenarios.
    #[arg(long, default_value_t = 100)]
    pub scenarios: u64,
    /// Random seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of shards [default: one per 500 scenarios, at least one].
    #[arg(long)]
    pub shards: Option<usize>,
    /// Scene families, comma-separated: straight, intersection, t-junction, fork, parking,
    /// occluded [default: all six, or the config's].
    #[arg(long, value_delimiter = ',')]
    pub families: Vec<Family>,
    /// Generator config file (TOML with the fields of `SynthConfig`); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Read the shards back and print the plausibility figures (overlaps, speed, acceleration,
    /// red-light runs, families, constant-velocity-plan conflicts); fail if a bar is missed.
    #[arg(long)]
    pub check: bool,
    /// Worker threads [default: all cores]. Does not change the output.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Runs `opgp synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading synth config {}", p.display()))?;
            toml::from_str::<SynthConfig>(&text)
                .with_context(|| format!("parsing synth config {}", p.display()))?
        }
        None => SynthConfig::default(),
    };
    if !args.families.is_empty() {
        cfg.families = args.families.clone();
    }
    cfg.validate()?;
    let shards = args.shards.unwrap_or_else(|| args.scenarios.div_ceil(500).max(1) as usize);
    if shards == 0 {
        bail!("--shards must be at least 1");
    }
    remove_stale(&args.out, shards)?;
    let bar = ProgressBar::new(args.scenarios);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} scenes ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message("synth");
    let start = Instant::now();
    let work =
        || synth::write_shards(&cfg, &args.out, args.scenarios, args.seed, shards, &|n| bar.inc(n));
    let paths = match args.threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build()
            .context("starting worker threads")?
            .install(work),
        None => work(),
    }
    .with_context(|| format!("writing scenarios to {}", args.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let names: Vec<&str> = cfg.families.iter().map(|f| f.name()).collect();
    println!(
        "wrote {} scenarios ({}) to {} shard(s) in {} in {:.2} s ({:.0} scenes/s)",
        args.scenarios,
        names.join(", "),
        paths.len(),
        args.out.display(),
        secs,
        args.scenarios as f64 / secs.max(1e-9)
    );
    if args.check {
        let mut fig = Figures::default();
        let mut steps_ok = true;
        for (i, item) in ScenarioStream::new(paths, ReaderOptions::default()).enumerate() {
            let (_, scenario) = item.context("reading back the shards")?;
            let summary = ScenarioSummary::of(&scenario);
            steps_ok &= summary.num_steps == cfg.steps && summary.dynamic_map_states == cfg.steps;
            fig.add(&scenario, Some(cfg.family_for(i as u64)));
        }
        println!("{}", fig.to_text());
        let mut fails = fig.failures(&expected_families(&cfg, args.scenarios));
        if fig.scenes as u64 != args.scenarios {
            fails.push(format!("read back {} of {} scenarios", fig.scenes, args.scenarios));
        }
        if !steps_ok {
            fails.push("a scenario has the wrong number of steps".to_string());
        }
        if !fails.is_empty() {
            bail!("synth check failed: {}", fails.join("; "));
        }
        println!("synth check passed");
    }
    Ok(())
}

/// Families that must appear in `n` scenes (all configured ones once `n` covers the cycle).
fn expected_families(cfg: &SynthConfig, n: u64) -> Vec<Family> {
    (0..n.min(cfg.families.len() as u64)).map(|i| cfg.family_for(i)).collect()
}

/// Removes `synth-*-of-*.tfrecord` shards of a different split, so that `DIR/*` is one set.
fn remove_stale(out: &Path, shards: usize) -> anyhow::Result<()> {
    let Ok(entries) = std::fs::read_dir(out) else { return Ok(()) };
    let keep: Vec<String> = (0..shards).map(|k| shard_name(k, shards)).collect();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let ours =
            name.starts_with("synth-") && name.contains("-of-") && name.ends_with(".tfrecord");
        if ours && !keep.contains(&name) {
            std::fs::remove_file(e.path())
                .with_context(|| format!("removing stale shard {}", e.path().display()))?;
        }
    }
    Ok(())
}
