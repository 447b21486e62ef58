//! `opgp eval`: stage 1 + stage 2 over a dataset, the paper's Table I and Table II.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use opgp::cache::CacheReader;
use opgp::compute::{Compute, DeviceChoice};
use opgp::eval::accumulate::{ChangedScene, EvalAccumulator};
use opgp::eval::closed_loop::picture::write_rollouts;
use opgp::eval::closed_loop::{ClosedLoopConfig, ClosedLoopPart, simulate_batch};
use opgp::eval::config::OccupancySource;
use opgp::eval::picture::{plan_sample, plan_scene};
use opgp::eval::run::evaluate_with_progress;
use opgp::eval::selection::PlanSelection;
use opgp::eval::{
    BUNDLED_DIM_MODEL, BUNDLED_MODEL, BUNDLED_OCCUPANCY_ONLY_MODEL, CompareModels, CompareOptions,
    ConstantVelocity, EvalConfig, EvalInput, EvalOptions, EvalReport, NetworkStage1, ShardSpec,
    Stage1, TimingsReport, compare,
};
use opgp::features::FeatureConfig;
use opgp::model::PlanHeadKind;
use opgp::refine::{Refiner, RefinerConfig};
use opgp::sim::AgentMode;
use opgp::womd::tfrecord::{ReaderOptions, ScenarioStream, expand_paths};

/// The bundled synthetic validation shard (relative to the project root).
pub const DEFAULT_DATA: &str = "assets/data/val/*.tfrecord";
/// The one real WOMD scenario, used too when present (never bundled).
pub const REAL_SCENARIO: &str =
    "../shared/womd/waymo-open-dataset/motion_data_one_scenario.tfrecord";

/// A network-free stage 1.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Baseline {
    /// Constant velocity: the ego keeps its velocity, every agent stays where it is.
    Cv,
}

/// Evaluate OPGP: stage 1 (network) and stage 2 (refiner) over a dataset; print Table I
/// (Vanilla-IL = the chosen network plan, OPGP = refined) and Table II (occupancy PR-AUC,
/// soft-IoU).
///
/// With no arguments it evaluates the bundled synthetic validation shard (and the real WOMD
/// scenario at ../shared/womd when present). Results are sharded with `--shard I/N` (or a
/// Slurm array / Kubernetes indexed Job) and written to OUT/part-IIIII-of-NNNNN.json after
/// every batch; `opgp merge` combines the parts into exactly the unsharded numbers. Rerunning
/// an interrupted shard continues where it stopped.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Training run folder (or checkpoint file) of the network. Default: the bundled model
    /// (assets/models/small, found beside the current folder or where the binary was built);
    /// an error if it is missing, never a silent fallback to a baseline.
    #[arg(long, value_name = "RUN")]
    pub checkpoint: Option<PathBuf>,
    /// Network-free stage 1 instead of a network (`cv`: constant velocity).
    #[arg(long, value_enum, conflicts_with = "checkpoint")]
    pub baseline: Option<Baseline>,
    /// WOMD TFRecord files, globs (quote globs) or folders (a folder means its `*.tfrecord*`
    /// files, sorted), or one sample-cache folder from `opgp preprocess` (a folder holding
    /// `*.opgc` shards). Default: assets/data/val/*.tfrecord plus the real scenario in
    /// ../shared/womd when present.
    #[arg(long, num_args = 1.., value_name = "FILES|CACHE")]
    pub data: Vec<String>,
    /// Output folder: partial results, and report.json + report.md for an unsharded run.
    #[arg(long, value_name = "DIR", default_value = "runs/eval")]
    pub out: PathBuf,
    /// Evaluate only shard I of N (scenario i goes to shard i mod N). Without it, I comes from
    /// SLURM_ARRAY_TASK_ID (N from SLURM_ARRAY_TASK_COUNT) or JOB_COMPLETION_INDEX (N from
    /// --num-shards).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Number of shards N when I comes from the environment.
    #[arg(long, value_name = "N", conflicts_with = "shard")]
    pub num_shards: Option<usize>,
    /// Print the report as one JSON object instead of Markdown tables.
    #[arg(long)]
    pub json: bool,
    /// `auto` (a hardware GPU if any, else the CPU), `cpu`, or `gpu` (any adapter, the
    /// software one included).
    #[arg(long, default_value = "auto", value_name = "auto|cpu|gpu")]
    pub device: DeviceChoice,
    /// Scenarios (or cached samples) per batch.
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub batch: usize,
    /// Accept an input without a single scenario: report it with every rate and mean `null`
    /// (JSON) or `–` (Markdown) and exit 0. Without it that is an error (exit 1). Scenes
    /// that were all skipped are reported (with their reasons) either way.
    #[arg(long)]
    pub allow_empty: bool,
    /// Ignore this shard's earlier partial result and start over.
    #[arg(long)]
    pub fresh: bool,
    /// Fail on a corrupt TFRecord record instead of skipping and counting it.
    #[arg(long)]
    pub strict: bool,
    /// What stage 2 refines against: `network` (the network's occupancy, post-processed as
    /// the published code does) or `oracle` (the logged future occupancy: stage 2 with perfect
    /// prediction, which separates its quality from the network's). Overrides the eval
    /// config's `occupancy_source`.
    #[arg(long, value_enum, value_name = "network|oracle")]
    pub occupancy: Option<OccupancySource>,
    /// Which of the network's plans is Vanilla-IL's and stage 2's starting plan: `top_score`
    /// (the paper; the default) or `min_expected_fde` (the mode with the least expected L2
    /// error at 5 s under the scores' softmax: about 1 m closer to the log, more collisions
    /// after refinement on the dev split). Overrides the eval config's `plan_selection`.
    #[arg(long, value_enum, value_name = "RULE")]
    pub plan_selection: Option<PlanSelection>,
    /// A TOML `EvalConfig` (protocol numbers; defaults documented in the library).
    #[arg(long, value_name = "FILE")]
    pub eval_config: Option<PathBuf>,
    /// A TOML `RefinerConfig` for stage 2.
    #[arg(long, value_name = "FILE")]
    pub refiner_config: Option<PathBuf>,
    /// Write OUT/worst-RR-ID.png for the N scenes where refinement moved the plan most (at most
    /// the `keep_most_changed` of the eval config, 16 by default): network plans grey,
    /// Vanilla-IL red, OPGP white, the log yellow. From a cache, the boxes drawn are those of
    /// the agents the sample holds.
    #[arg(long, value_name = "N")]
    pub render_worst: Option<usize>,
    /// Worker threads for featurisation and the CPU refiner (default: all cores).
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
    /// Also evaluate in closed loop: each scene simulated at 10 Hz from its current step, the
    /// ego replanning from the simulated scene (methods log, constant_velocity, vanilla_il,
    /// opgp), Waymax-style metrics in `closed_loop` of the report. TFRecord input only.
    #[arg(long)]
    pub closed_loop: bool,
    /// Closed-loop agents: `idm` (reactive: logged path, IDM speed) or `log` (replay).
    #[arg(long, value_parser = ["log", "idm"], requires = "closed_loop")]
    pub agents: Option<String>,
    /// Closed loop: seconds between replans (a multiple of 0.1 in [0.1, 5]; default 1.0).
    #[arg(long, value_name = "S", requires = "closed_loop")]
    pub replan_s: Option<f64>,
    /// Closed loop: seconds simulated (default 8; shorter where the log ends).
    #[arg(long, value_name = "S", requires = "closed_loop")]
    pub horizon_s: Option<f64>,
    /// A TOML `ClosedLoopConfig` (IDM, tracker and metric numbers; defaults documented in
    /// the library); --agents, --replan-s and --horizon-s override it.
    #[arg(long, value_name = "FILE", requires = "closed_loop")]
    pub closed_loop_config: Option<PathBuf>,
    /// Compare the paper's baselines and OPGP's ablations on the same scenes in one run:
    /// Table I rows vanilla_il, dim, dim_stage2, opgp, opgp_no_warp, opgp_no_safety,
    /// opgp_oracle, constant_velocity and log, each paired against Vanilla-IL; Table II rows
    /// opgp, occupancy_only and persistence. The OPGP network is --checkpoint (default the
    /// bundled one); writes OUT/compare.json and OUT/compare.md. One process, no shards.
    #[arg(
        long,
        conflicts_with_all = ["baseline", "closed_loop", "shard", "num_shards", "render_worst", "occupancy"]
    )]
    pub compare: bool,
    /// The DIM network for --compare (a run folder with `plan.head = "dim"`).
    #[arg(long, value_name = "RUN", requires = "compare", default_value = BUNDLED_DIM_MODEL)]
    pub dim_checkpoint: PathBuf,
    /// The occupancy-only network for --compare (a run folder with `plan.head = "none"`).
    #[arg(
        long,
        value_name = "RUN",
        requires = "compare",
        default_value = BUNDLED_OCCUPANCY_ONLY_MODEL
    )]
    pub occupancy_only_checkpoint: PathBuf,
}

/// The closed-loop protocol from the arguments, if `--closed-loop`.
fn closed_loop_of(args: &EvalArgs) -> anyhow::Result<Option<ClosedLoopConfig>> {
    if !args.closed_loop {
        return Ok(None);
    }
    let mut c: ClosedLoopConfig =
        toml_or_default(args.closed_loop_config.as_deref(), "closed-loop config")?;
    if let Some(a) = &args.agents {
        c.agents = if a == "log" { AgentMode::Log } else { AgentMode::Idm };
    }
    if let Some(r) = args.replan_s {
        c.replan_s = r;
    }
    if let Some(h) = args.horizon_s {
        c.horizon_s = h;
    }
    c.validate()?;
    Ok(Some(c))
}

/// Reads a TOML config, or the default.
fn toml_or_default<T: serde::de::DeserializeOwned + Default>(
    path: Option<&Path>,
    what: &str,
) -> anyhow::Result<T> {
    match path {
        None => Ok(T::default()),
        Some(p) => {
            let text = fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {what} {}", p.display()))
        }
    }
}

/// The default data: the bundled shard (cwd, else the crate's own folder) and the real
/// scenario when present.
fn default_data() -> Vec<String> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let base =
        if Path::new("assets/data/val").is_dir() { PathBuf::new() } else { manifest.to_path_buf() };
    let mut v = vec![base.join(DEFAULT_DATA).to_string_lossy().into_owned()];
    let real = base.join(REAL_SCENARIO);
    if real.is_file() {
        v.push(real.to_string_lossy().into_owned());
    }
    v
}

/// TFRecord files, or a cache folder with the config it was built with (its features.json).
fn input_of(data: &[String]) -> anyhow::Result<EvalInput> {
    let data = if data.is_empty() { default_data() } else { data.to_vec() };
    if let [one] = data.as_slice() {
        let p = Path::new(one);
        // A folder is a cache when it holds shards (or is empty of TFRecords and has a cache
        // config); otherwise its TFRecord files are the data (`expand_paths`).
        let is_cache_dir = p.is_dir()
            && (!opgp::cache::shard_files(p)?.is_empty()
                || (opgp::womd::tfrecord::folder_records(p).is_err()
                    && p.join("features.json").is_file()));
        if is_cache_dir || p.extension().is_some_and(|e| e == opgp::cache::EXTENSION) {
            let dir = if p.is_dir() { p } else { p.parent().unwrap_or(Path::new(".")) };
            let features = opgp::cache::folder_config(dir)?.unwrap_or_else(FeatureConfig::opgp);
            return Ok(EvalInput::Cache { path: p.to_path_buf(), features });
        }
    }
    let files = expand_paths(&data).context("finding the evaluation data")?;
    Ok(EvalInput::TfRecord { files, features: FeatureConfig::opgp() })
}

/// Whether a run over `scenes` evaluated and `skipped` counted scenes must stop (unless
/// `--allow-empty`): an input without a single scene. Scenes that were all skipped are a
/// report of their own (the counted reasons, every rate `null`), with a warning.
pub fn refuse_empty(
    data: &[String],
    scenes: u64,
    skipped: &std::collections::BTreeMap<String, u64>,
    allow_empty: bool,
) -> anyhow::Result<()> {
    let what = if data.is_empty() { DEFAULT_DATA.to_string() } else { data.join(" ") };
    if scenes > 0 || allow_empty {
        return Ok(());
    }
    if skipped.is_empty() {
        bail!(
            "no scenes in {what}: it holds no scenario records, and a report over zero scenes has no rates (pass --allow-empty to write one anyway, with null rates)"
        );
    }
    let parts: Vec<String> = skipped.iter().map(|(k, v)| format!("{v} {k}")).collect();
    eprintln!(
        "warning: no scene of {what} could be evaluated ({} skipped): every rate and mean is null",
        parts.join(", ")
    );
    Ok(())
}

/// Stage 1 from the arguments.
fn stage1_of(args: &EvalArgs, compute: &Compute) -> anyhow::Result<Box<dyn Stage1>> {
    let run = match (&args.checkpoint, args.baseline) {
        (Some(ckpt), _) => {
            if !ckpt.exists() {
                bail!(
                    "checkpoint {} does not exist (give a training run folder from `opgp train`, or --baseline cv)",
                    ckpt.display()
                );
            }
            run_folder_of(&super::bundled(ckpt))
        }
        (None, Some(Baseline::Cv)) => return Ok(Box::new(ConstantVelocity)),
        (None, None) => {
            // Constant velocity only when asked for: a missing model is an error.
            let bundled = super::bundled(Path::new(BUNDLED_MODEL));
            if !bundled.join("config.toml").is_file() {
                bail!(
                    "no bundled model at {BUNDLED_MODEL} (nor at {}): give --checkpoint RUN, or --baseline cv for the constant-velocity baseline",
                    Path::new(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL).display()
                );
            }
            bundled
        }
    };
    // A network without a planning head has no plans to evaluate (only `--compare` scores it).
    network_of(&run, compute, &[PlanHeadKind::Modes, PlanHeadKind::Dim])
}

/// The run folder a `--checkpoint` names: itself, or the run folder around a checkpoint file
/// (RUN/checkpoint/model.bpk).
fn run_folder_of(ckpt: &Path) -> PathBuf {
    let run = if ckpt.is_file() {
        ckpt.parent().and_then(Path::parent).unwrap_or(Path::new("."))
    } else {
        ckpt
    };
    run.to_path_buf()
}

/// The network of a training run folder on the compute device; an error unless its planning
/// head is one of `heads`.
fn network_of(
    run: &Path,
    compute: &Compute,
    heads: &[PlanHeadKind],
) -> anyhow::Result<Box<dyn Stage1>> {
    if !run.join("config.toml").is_file() {
        bail!(
            "{} is not a training run folder (no config.toml): give one written by `opgp train`",
            run.display()
        );
    }
    let device = compute.burn_device()?;
    let net = NetworkStage1::load(run, device)
        .with_context(|| format!("loading the network from {}", run.display()))?;
    let head = net.config().plan.head;
    if !heads.contains(&head) {
        let want: Vec<String> = heads.iter().map(|h| format!("\"{}\"", h.name())).collect();
        let hint = if head == PlanHeadKind::None {
            " (an occupancy-only network has no plans: `opgp eval --compare` scores its occupancy)"
        } else {
            ""
        };
        bail!(
            "{} has plan.head = \"{}\", this needs {}{hint}",
            run.display(),
            head.name(),
            want.join(" or ")
        );
    }
    // On the GPU the outputs stay on the device for stage 2, and transfers are counted.
    Ok(match compute.gpu() {
        Some(g) => Box::new(net.on_gpu(g.transfers.clone())),
        None => Box::new(net.in_parts(compute.parallel_parts())),
    })
}

/// The spinner of a run over scenes (`{pos} scenes`, elapsed time, a message).
fn scenes_spinner() -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {pos} scenes  [{elapsed_precise}]  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    bar
}

/// `opgp eval --compare`.
fn run_compare(
    args: &EvalArgs,
    config: EvalConfig,
    refiner: RefinerConfig,
    input: &EvalInput,
    compute: &Compute,
    device: String,
) -> anyhow::Result<()> {
    let run_of = |p: &Path| run_folder_of(&super::bundled(p));
    let opgp = network_of(
        &run_of(args.checkpoint.as_deref().unwrap_or(Path::new(BUNDLED_MODEL))),
        compute,
        &[PlanHeadKind::Modes],
    )
    .context("the OPGP network (--checkpoint)")?;
    let dim = network_of(&run_of(&args.dim_checkpoint), compute, &[PlanHeadKind::Dim])
        .context("the DIM baseline (--dim-checkpoint)")?;
    let occupancy_only =
        network_of(&run_of(&args.occupancy_only_checkpoint), compute, &[PlanHeadKind::None])
            .context("the occupancy-only baseline (--occupancy-only-checkpoint)")?;
    let models = CompareModels {
        opgp: opgp.as_ref(),
        dim: dim.as_ref(),
        occupancy_only: occupancy_only.as_ref(),
    };
    let options = CompareOptions {
        batch_items: args.batch,
        skip_corrupt: !args.strict,
        config,
        refiner,
        device: device.clone(),
    };
    let bar = scenes_spinner();
    bar.set_message(format!("comparing 3 networks, 6 stage-2 arms on {device}"));
    let report = compare(input, &models, compute.gpu(), &options, &mut |n| bar.set_position(n))
        .context("comparing the baselines")?;
    bar.finish_and_clear();
    refuse_empty(&args.data, report.compare.scenes, &report.compare.skipped, args.allow_empty)?;
    let t = &report.compare.timings;
    eprintln!(
        "compared on {} scenes in {:.1} s (features {:.1} s, stage 1 {}, stage 2 and metrics {:.1} s)",
        report.compare.scenes,
        t.total_s,
        t.features_s,
        t.stage1_s.iter().map(|(k, v)| format!("{k} {v:.1} s")).collect::<Vec<_>>().join(", "),
        t.stage2_s
    );
    fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let (json, md) = opgp::eval::compare::report_paths(&args.out);
    opgp::atomic_file::write(&json, report.to_json().as_bytes())
        .with_context(|| format!("writing {}", json.display()))?;
    opgp::atomic_file::write(&md, report.to_markdown().as_bytes())
        .with_context(|| format!("writing {}", md.display()))?;
    if args.json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_markdown());
    }
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let mut cfg: EvalConfig = toml_or_default(args.eval_config.as_deref(), "eval config")?;
    if let Some(source) = args.occupancy {
        cfg.occupancy_source = source;
    }
    if let Some(rule) = args.plan_selection {
        cfg.plan_selection = rule;
    }
    let rcfg: RefinerConfig = toml_or_default(args.refiner_config.as_deref(), "refiner config")?;
    let shard =
        ShardSpec::resolve(args.shard.as_deref(), args.num_shards, |v| std::env::var(v).ok())?;
    let input = input_of(&args.data)?;
    // One writer per shard of an output folder; taken before anything is written there.
    let lock_name = if args.compare {
        "eval-compare".to_string()
    } else {
        format!("eval-{}", shard.file_name().trim_end_matches(".json"))
    };
    let _lock = opgp::out_lock::lock(&args.out, &lock_name)?;
    let compute = Compute::resolve(args.device).context("choosing the device")?;
    let device = match &compute {
        Compute::Gpu(g) => format!("gpu: {}", g.summary()),
        Compute::Cpu(_) => "cpu".to_string(),
    };
    // The global pool (not `install`): a stage 1 need not be `Send`.
    if let Some(n) = args.jobs {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("starting worker threads")?;
    }
    if args.compare {
        return run_compare(&args, cfg, rcfg, &input, &compute, device);
    }
    let stage1 = stage1_of(&args, &compute)?;
    let refiner = Refiner::new(rcfg, compute.gpu()).context("building the refiner")?;
    let options = EvalOptions {
        shard,
        batch_items: args.batch,
        out_dir: Some(args.out.clone()),
        resume: !args.fresh,
        skip_corrupt: !args.strict,
        device: device.clone(),
        config: cfg,
        closed_loop: closed_loop_of(&args)?,
    };
    let bar = scenes_spinner();
    bar.set_message(format!("shard {}/{} on {device}", shard.index, shard.count));
    let outcome = evaluate_with_progress(&input, stage1.as_ref(), &refiner, &options, &mut |n| {
        bar.set_position(n)
    })
    .with_context(|| {
        format!(
            "evaluating shard {}/{} (partial results in {})",
            shard.index,
            shard.count,
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    let p = &outcome.partial;
    let report = EvalReport::new(&p.accumulator, &p.device, &p.stage1)
        .with_closed_loop(p.closed_loop.as_ref())
        .with_transfers(p.transfers.as_ref());
    let t = &p.timings;
    let timings = TimingsReport::new(t, args.batch, p.closed_loop.as_ref().map(|c| &c.timings));
    eprintln!(
        "shard {}/{}: {} scenes ({} resumed items) in {:.1} s; stage 1 (B={}{}): {:.1} samples/s ({:.2} s), stage 2 {:.1} scenes/s ({:.2} s), features {:.2} s, metrics {:.2} s",
        shard.index,
        shard.count,
        report.scenes,
        outcome.resumed_items,
        t.total_s,
        args.batch,
        match compute.parallel_parts() {
            1 => String::new(),
            n => format!(", {n} parts"),
        },
        timings.stage1_samples_per_s.unwrap_or(0.0),
        t.stage1_s,
        t.stage2_problems as f64 / t.stage2_s.max(1e-9),
        t.stage2_s,
        t.features_s,
        t.metrics_s
    );
    if let Some(c) = &p.closed_loop {
        let t = &c.timings;
        eprintln!(
            "closed loop: {} scenes, {} scene-steps in {:.1} s: {:.1} scene-steps/s (4 rollouts each; features {:.1} s, stage 1 {:.1} s for {} samples, stage 2 {:.1} s, simulation {:.1} s, metrics {:.1} s)",
            c.accumulator.scenes,
            t.scene_steps,
            t.total_s,
            t.scene_steps_per_s(),
            t.features_s,
            t.stage1_s,
            t.stage1_samples,
            t.stage2_s,
            t.sim_s,
            t.metrics_s
        );
    }
    if let Some(path) = &outcome.path {
        eprintln!("partial result: {}", path.display());
    }
    if shard.count == 1 {
        refuse_empty(&args.data, report.scenes, &report.skipped, args.allow_empty)?;
    } else if report.scenes == 0 {
        // Other shards may hold the scenes: `opgp merge` refuses an empty total.
        eprintln!("warning: shard {}/{} evaluated no scenes", shard.index, shard.count);
    }
    if shard.count == 1 {
        // The results and, beside them, the run's `timings` (what a resumed run changes).
        let json = args.out.join("report.json");
        opgp::atomic_file::write(&json, report.to_json_with_timings(&timings)?.as_bytes())
            .with_context(|| format!("writing {}", json.display()))?;
        let md = args.out.join("report.md");
        opgp::atomic_file::write(&md, report.to_markdown().as_bytes())
            .with_context(|| format!("writing {}", md.display()))?;
    } else {
        eprintln!(
            "this is shard {}/{}: combine all shards with `opgp merge {}`",
            shard.index,
            shard.count,
            args.out.display()
        );
    }
    if let Some(n) = args.render_worst {
        let written = render_worst(
            n,
            &input,
            &p.accumulator,
            stage1.as_ref(),
            &refiner,
            &options,
            &args.out,
        )?;
        eprintln!(
            "wrote {written} pictures of the scenes refinement changed most to {}",
            args.out.display()
        );
        if let Some(part) = &p.closed_loop {
            let written = render_closed_loop(
                n,
                &input,
                part,
                stage1.as_ref(),
                &refiner,
                &options,
                &args.out,
            )?;
            eprintln!(
                "wrote {written} animated pictures of the worst OPGP closed-loop rollouts (IL left, OPGP right) to {}",
                args.out.display()
            );
        }
    }
    if args.json {
        println!("{}", report.to_json_with_timings(&timings)?);
    } else {
        print!("{}", report.to_markdown());
    }
    Ok(())
}

/// Pictures of the `n` most-changed scenes, re-read from the input and re-planned: from a
/// TFRecord input with every track's box, from a cache with the boxes the sample holds.
fn render_worst(
    n: usize,
    input: &EvalInput,
    acc: &EvalAccumulator,
    stage1: &dyn Stage1,
    refiner: &Refiner,
    options: &EvalOptions,
    out: &Path,
) -> anyhow::Result<usize> {
    let wanted: Vec<&ChangedScene> = acc.most_changed.iter().take(n).collect();
    let rank_of = |id: &str, anchor: u32| {
        wanted.iter().position(|w| w.scenario_id == id && w.anchor_step == anchor)
    };
    let write = |rank: usize, img: opgp::render::Image| -> anyhow::Result<()> {
        let path = out.join(format!("worst-{rank:02}-{}.png", wanted[rank].scenario_id));
        img.write_png(&path).with_context(|| format!("writing {}", path.display()))
    };
    let mut written = 0;
    match input {
        EvalInput::TfRecord { files, features } => {
            let reader = ReaderOptions { skip_corrupt: true, ..ReaderOptions::default() };
            for item in ScenarioStream::new(files.clone(), reader) {
                let (_, scenario) = item.context("re-reading scenes to draw")?;
                for (rank, w) in wanted
                    .iter()
                    .enumerate()
                    .filter(|(_, w)| w.scenario_id == scenario.scenario_id())
                {
                    write(
                        rank,
                        plan_scene(
                            &scenario,
                            features,
                            w.anchor_step as usize,
                            stage1,
                            refiner,
                            &options.config,
                            4,
                        )?,
                    )?;
                    written += 1;
                }
            }
        }
        EvalInput::Cache { path, features } => {
            let reader = CacheReader::open(path, features)
                .with_context(|| format!("re-reading {} to draw", path.display()))?;
            for i in 0..reader.len() {
                if written == wanted.len() {
                    break;
                }
                // A record that no longer decodes was counted as a skip by the run.
                let Ok(sample) = reader.get(i) else { continue };
                if let Some(rank) = rank_of(&sample.scenario_id, sample.anchor_step) {
                    write(
                        rank,
                        plan_sample(None, &sample, features, stage1, refiner, &options.config, 4)?,
                    )?;
                    written += 1;
                }
            }
        }
    }
    Ok(written)
}

/// Animated pictures (APNG) of the Vanilla-IL and OPGP rollouts of the `n` scenes whose OPGP
/// rollout went worst, re-read from the input and simulated again (the same rollouts: the
/// simulation is deterministic).
fn render_closed_loop(
    n: usize,
    input: &EvalInput,
    part: &ClosedLoopPart,
    stage1: &dyn Stage1,
    refiner: &Refiner,
    options: &EvalOptions,
    out: &Path,
) -> anyhow::Result<usize> {
    let EvalInput::TfRecord { files, features } = input else { return Ok(0) };
    let wanted: Vec<&str> =
        part.accumulator.worst.iter().take(n).map(|w| w.scenario_id.as_str()).collect();
    let reader = ReaderOptions { skip_corrupt: true, ..ReaderOptions::default() };
    let mut chosen: Vec<(usize, opgp::womd::Scenario)> = Vec::new();
    for item in ScenarioStream::new(files.clone(), reader) {
        let (_, scenario) = item.context("re-reading scenes to draw")?;
        if let Some(rank) = wanted.iter().position(|w| *w == scenario.scenario_id())
            && !chosen.iter().any(|(r, _)| *r == rank)
        {
            chosen.push((rank, scenario));
        }
    }
    chosen.sort_by_key(|(r, _)| *r);
    let (ranks, scenarios): (Vec<usize>, Vec<opgp::womd::Scenario>) = chosen.into_iter().unzip();
    let mut scratch = ClosedLoopPart::new(&part.config);
    let sims = simulate_batch(
        &scenarios,
        features,
        stage1,
        refiner,
        &options.config,
        &part.config,
        &mut scratch,
    )?;
    let mut written = 0;
    for (rank, sim) in ranks.iter().zip(&sims) {
        let Ok(sim) = sim else { continue };
        let path = out.join(format!("closed-loop-{rank:02}-{}.png", sim.scene.log.scenario_id()));
        write_rollouts(&path, &sim.scene, &sim.rollouts, 480)
            .with_context(|| format!("writing {}", path.display()))?;
        written += 1;
    }
    Ok(written)
}
