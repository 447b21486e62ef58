//! `opgp eval --compare`: the paper's baselines and ablations on the same scenes in one run.
//!
//! The data is read and featurised once. Per batch, each network runs stage 1 once and its
//! output feeds every stage-2 arm that needs it:
//!
//! | row | stage 1 | stage 2 | plan scored |
//! |---|---|---|---|
//! | `vanilla_il` | OPGP network | none | chosen mode (`plan_selection`) |
//! | `opgp` | OPGP network | default | refined |
//! | `opgp_no_warp` | OPGP network | no flow warp (`EvalConfig::flow_warp = false`) | refined |
//! | `opgp_no_safety` | OPGP network | no safety term (`RefinerConfig::w_safety = 0`) | refined |
//! | `opgp_oracle` | OPGP network | the logged future occupancy | refined |
//! | `dim` | DIM network | none | its one (mean) plan |
//! | `dim_stage2` | DIM network | default | refined |
//! | `constant_velocity` | [`ConstantVelocity`] | none | its plan |
//! | `constant_velocity_stage2` | [`ConstantVelocity`] | default | refined |
//! | `log` | — | — | the logged future's comfort |
//!
//! Table II rows: the OPGP network's occupancy, the occupancy-only network's (no planning
//! head, [`Stage1::predict_occupancy`]) and persistence (the current occupancy stays,
//! [`ConstantVelocity`]). Every row is scored on the same scenes: those stage 2 accepts
//! (a usable route, which does not depend on the plan; an arm that accepts other scenes is an
//! error); the occupancy-only network is scored on exactly those too.
//!
//! Every planning row has the usual 95 % intervals, and `paired.<row>` compares it with
//! Vanilla-IL scene by scene (McNemar's exact test on collisions). A comparison runs in one
//! process (no shards, no partial results): it is meant for up to a few thousand scenes.
//! The base protocol must be the default method (network occupancy, flow warp on, safety
//! weight > 0): each ablation changes one of them.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::accumulate::SceneCollisions;
use super::config::OccupancySource;
use super::exact::Discordance;
use super::report::{
    LogRow, OccupancyRow, PAPER_TABLE_I, PAPER_TABLE_II, PairedRow, PairedTable, PlanningRow,
    fixed, occupancy_rows, with_ci,
};
use super::run::{EvalInput, featurise, preprocess_failures, read_cached, refine_and_score};
use super::stage1::{
    ConstantVelocity, Stage1, Stage1Output, predict_checked, predict_occupancy_checked,
};
use super::{EvalAccumulator, EvalConfig, EvalError, OccupancyTable};
use crate::cache::CacheReader;
use crate::features::Sample;
use crate::gpu::GpuContext;
use crate::refine::{Refiner, RefinerConfig};
use crate::womd::Scenario;
use crate::womd::tfrecord::{ReaderOptions, ScenarioStream};

/// The networks a comparison runs.
pub struct CompareModels<'a> {
    /// The OPGP network (k scored modes; `plan.head = "modes"`).
    pub opgp: &'a dyn Stage1,
    /// The DIM network (one Gaussian plan; `plan.head = "dim"`).
    pub dim: &'a dyn Stage1,
    /// The occupancy-only network (`plan.head = "none"`).
    pub occupancy_only: &'a dyn Stage1,
}

/// How to compare.
#[derive(Clone, Debug, PartialEq)]
pub struct CompareOptions {
    /// Stream items (scenarios or cached samples) per batch. Default 8.
    pub batch_items: usize,
    /// Skip and count corrupt TFRecord records instead of failing. Default true.
    pub skip_corrupt: bool,
    /// The protocol (the ablations change one field of it each).
    pub config: EvalConfig,
    /// Stage 2 (the no-safety ablation sets `w_safety = 0`).
    pub refiner: RefinerConfig,
    /// Label of the device(s), for the report.
    pub device: String,
}

impl Default for CompareOptions {
    fn default() -> Self {
        Self {
            batch_items: 8,
            skip_corrupt: true,
            config: EvalConfig::default(),
            refiner: RefinerConfig::default(),
            device: "cpu".into(),
        }
    }
}

/// Table I of the comparison: every method's row on the same scenes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ComparePlanning {
    /// The OPGP network's chosen plan (`EvalConfig::plan_selection`).
    pub vanilla_il: PlanningRow,
    /// The DIM network's plan (its Gaussian's mean), unrefined.
    pub dim: PlanningRow,
    /// The DIM plan refined by stage 2.
    pub dim_stage2: PlanningRow,
    /// The OPGP network's top plan refined by stage 2.
    pub opgp: PlanningRow,
    /// OPGP without flow-warping the predicted occupancy.
    pub opgp_no_warp: PlanningRow,
    /// OPGP without the occupancy-safety term.
    pub opgp_no_safety: PlanningRow,
    /// OPGP with the logged future occupancy (perfect prediction).
    pub opgp_oracle: PlanningRow,
    /// The ego keeps its current velocity.
    pub constant_velocity: PlanningRow,
    /// The constant-velocity plan refined by stage 2 (stage 2 with no network plan to
    /// imitate beyond the current motion).
    pub constant_velocity_stage2: PlanningRow,
    /// The logged future's comfort (the paper's "Vanilla-Test").
    pub log: LogRow,
}

/// Table II of the comparison, each row by class (`vehicle`, `pedestrian`, `cyclist`,
/// `occluded`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CompareOccupancy {
    /// The OPGP network.
    pub opgp: BTreeMap<String, OccupancyRow>,
    /// The occupancy-only network (STrajNet-style).
    pub occupancy_only: BTreeMap<String, OccupancyRow>,
    /// The current occupancy stays where it is.
    pub persistence: BTreeMap<String, OccupancyRow>,
}

/// Stage-1 and stage-2 seconds of a comparison.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CompareTimings {
    /// Reading and featurising the data.
    pub features_s: f64,
    /// Stage 1, per network (`opgp`, `dim`, `occupancy_only`, `constant_velocity`).
    pub stage1_s: BTreeMap<String, f64>,
    /// Stage 2 and the metrics, all arms together.
    pub stage2_s: f64,
    /// The whole run.
    pub total_s: f64,
}

/// The comparison: `compare.planning.<row>`, `compare.occupancy.<row>`,
/// `compare.paired.<row>` (against Vanilla-IL), the models and the scene counts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Table I rows.
    pub planning: ComparePlanning,
    /// Each planning row against Vanilla-IL, scene by scene (Vanilla-IL first: `removed` are
    /// its collisions the row does not have).
    pub paired: BTreeMap<String, PairedTable>,
    /// Table II rows.
    pub occupancy: CompareOccupancy,
    /// Which stage 1 made which rows ([`Stage1::name`]).
    pub models: BTreeMap<String, String>,
    /// Scenes in every row.
    pub scenes: u64,
    /// Not evaluated, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// Repaired by scenario validation, by reason.
    pub repaired: BTreeMap<String, u64>,
    /// Which device ran the stages.
    pub device: String,
    /// Where the time went.
    pub timings: CompareTimings,
}

/// What `opgp eval --compare --json` prints: `{"compare": …}`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CompareReport {
    /// The comparison.
    pub compare: Comparison,
}

/// The stage-2 arms, in [`ARMS`] order: which stage 1 and which one change to the protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arm {
    /// OPGP network, the protocol as given.
    Opgp,
    /// OPGP network, `flow_warp = false`.
    NoWarp,
    /// OPGP network, `w_safety = 0`.
    NoSafety,
    /// OPGP network, the logged future occupancy.
    Oracle,
    /// DIM network.
    Dim,
    /// Constant velocity.
    ConstantVelocity,
}

/// Every arm, in declaration order (so `ARMS[a as usize] == a`).
const ARMS: [Arm; 6] =
    [Arm::Opgp, Arm::NoWarp, Arm::NoSafety, Arm::Oracle, Arm::Dim, Arm::ConstantVelocity];

const _: () = {
    let mut i = 0;
    while i < ARMS.len() {
        assert!(ARMS[i] as usize == i, "ARMS must list the arms in declaration order");
        i += 1;
    }
};

/// Which plan of an arm a row scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plan {
    /// The chosen stage-1 plan (`EvalConfig::plan_selection`).
    Stage1,
    /// The refined plan.
    Refined,
}

/// The planning rows: JSON name, Markdown label, arm, plan.
pub const ROWS: [(&str, &str, Arm, Plan); 9] = [
    ("vanilla_il", "Vanilla-IL", Arm::Opgp, Plan::Stage1),
    ("dim", "DIM-OPGP, unrefined", Arm::Dim, Plan::Stage1),
    ("dim_stage2", "DIM-OPGP + stage 2", Arm::Dim, Plan::Refined),
    ("opgp", "OPGP", Arm::Opgp, Plan::Refined),
    ("opgp_no_warp", "OPGP without flow warp", Arm::NoWarp, Plan::Refined),
    ("opgp_no_safety", "OPGP without safety term", Arm::NoSafety, Plan::Refined),
    ("opgp_oracle", "OPGP, oracle occupancy", Arm::Oracle, Plan::Refined),
    ("constant_velocity", "constant velocity", Arm::ConstantVelocity, Plan::Stage1),
    (
        "constant_velocity_stage2",
        "constant velocity + stage 2",
        Arm::ConstantVelocity,
        Plan::Refined,
    ),
];

/// A scene's key: its sample's position in the stream of samples (the same in every arm).
type SceneKey = u64;

/// One stage-2 arm in progress.
struct ArmState {
    config: EvalConfig,
    acc: EvalAccumulator,
    collisions: BTreeMap<SceneKey, SceneCollisions>,
}

/// Runs the comparison over `input` (see the module docs). `progress` is called after every
/// batch with the items (scenarios or cached samples) done so far.
pub fn compare(
    input: &EvalInput,
    models: &CompareModels<'_>,
    gpu: Option<&GpuContext>,
    options: &CompareOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<CompareReport, EvalError> {
    let t_start = Instant::now();
    options.config.validate()?;
    if options.batch_items == 0 {
        return Err(EvalError::Config("batch_items must be positive".into()));
    }
    let features = input.features();
    features.validate().map_err(EvalError::Features)?;
    let (c, r) = (&options.config, &options.refiner);
    if c.occupancy_source != OccupancySource::Network || !c.flow_warp || r.w_safety <= 0.0 {
        return Err(EvalError::Config(
            "--compare runs the ablations itself: its base protocol needs occupancy_source = \"network\", flow_warp = true and w_safety > 0".into(),
        ));
    }
    let refiner = Refiner::new(options.refiner.clone(), gpu)?;
    let no_safety = Refiner::new(RefinerConfig { w_safety: 0.0, ..options.refiner.clone() }, gpu)?;
    let mut run = CompareRun {
        models,
        refiner: &refiner,
        no_safety: &no_safety,
        arms: ARMS
            .iter()
            .map(|&arm| {
                let mut config = options.config.clone();
                match arm {
                    Arm::NoWarp => config.flow_warp = false,
                    Arm::Oracle => config.occupancy_source = OccupancySource::Oracle,
                    _ => {}
                }
                ArmState { acc: EvalAccumulator::new(&config), config, collisions: BTreeMap::new() }
            })
            .collect(),
        inputs: EvalAccumulator::new(&options.config),
        occupancy_only: OccupancyTable::default(),
        mask_ego: options.config.mask_ego_occupancy,
        timings: CompareTimings::default(),
        items: 0,
        samples_seen: 0,
    };
    match input {
        EvalInput::TfRecord { files, features } => {
            let reader =
                ReaderOptions { skip_corrupt: options.skip_corrupt, ..ReaderOptions::default() };
            let mut stream = ScenarioStream::new(files.clone(), reader);
            let mut pending: Vec<Scenario> = Vec::with_capacity(options.batch_items);
            loop {
                let t0 = Instant::now();
                let next = stream.next().transpose()?;
                run.timings.features_s += t0.elapsed().as_secs_f64();
                let last = next.is_none();
                if let Some((_, scenario)) = next {
                    pending.push(scenario);
                }
                if pending.len() == options.batch_items || (last && !pending.is_empty()) {
                    let t0 = Instant::now();
                    let samples = featurise(&pending, features, &mut run.inputs);
                    run.timings.features_s += t0.elapsed().as_secs_f64();
                    run.batch(&samples)?;
                    run.items += pending.len() as u64;
                    pending.clear();
                    progress(run.items);
                }
                if last {
                    break;
                }
            }
            run.inputs.skip("corrupt_record", stream.skipped_count() as u64);
        }
        EvalInput::Cache { path, features } => {
            let reader = CacheReader::open(path, features)?;
            let (skipped, repaired) = preprocess_failures(path)?;
            for (reason, n) in skipped {
                run.inputs.skip(&reason, n);
            }
            for (reason, n) in repaired {
                run.inputs.repair(&reason, n);
            }
            let all: Vec<usize> = (0..reader.len()).collect();
            for chunk in all.chunks(options.batch_items) {
                let t0 = Instant::now();
                let samples = read_cached(&reader, chunk, &mut run.inputs);
                run.timings.features_s += t0.elapsed().as_secs_f64();
                run.batch(&samples)?;
                run.items += chunk.len() as u64;
                progress(run.items);
            }
        }
    }
    run.timings.total_s = t_start.elapsed().as_secs_f64();
    Ok(run.report(&options.device))
}

/// A comparison in progress.
struct CompareRun<'a> {
    models: &'a CompareModels<'a>,
    refiner: &'a Refiner<'a>,
    no_safety: &'a Refiner<'a>,
    /// One per arm, indexed by `Arm as usize` (the [`ARMS`] order).
    arms: Vec<ArmState>,
    /// Skips and repairs of reading and featurising (shared by every row).
    inputs: EvalAccumulator,
    occupancy_only: OccupancyTable,
    mask_ego: bool,
    timings: CompareTimings,
    /// Stream items read.
    items: u64,
    /// Samples handed to stage 1 so far (the scene keys).
    samples_seen: u64,
}

impl CompareRun<'_> {
    /// Stage 1 of `name`, timed.
    fn stage1(
        &mut self,
        name: &str,
        stage1: &dyn Stage1,
        samples: &[Sample],
    ) -> Result<Stage1Output, EvalError> {
        let t0 = Instant::now();
        let out = predict_checked(stage1, samples)?;
        *self.timings.stage1_s.entry(name.to_string()).or_default() += t0.elapsed().as_secs_f64();
        Ok(out)
    }

    /// Every arm and the occupancy-only network on one batch.
    fn batch(&mut self, samples: &[Sample]) -> Result<(), EvalError> {
        if samples.is_empty() {
            return Ok(());
        }
        let opgp = self.stage1("opgp", self.models.opgp, samples)?;
        let dim = self.stage1("dim", self.models.dim, samples)?;
        let cv = self.stage1("constant_velocity", &ConstantVelocity, samples)?;
        let t0 = Instant::now();
        let mut accepted: Option<Vec<usize>> = None;
        for (i, &arm) in ARMS.iter().enumerate() {
            let out = match arm {
                Arm::Dim => &dim,
                Arm::ConstantVelocity => &cv,
                _ => &opgp,
            };
            let refiner = if arm == Arm::NoSafety { self.no_safety } else { self.refiner };
            let a = &mut self.arms[i];
            let scored = refine_and_score(samples, out, &a.config, refiner, &mut a.acc)?;
            let these: Vec<usize> = scored.scenes.iter().map(|&(b, _)| b).collect();
            match &accepted {
                None => accepted = Some(these),
                Some(first) if *first != these => {
                    return Err(EvalError::Config(format!(
                        "--compare: stage 2 accepted {} scenes of a batch for {arm:?} but {} for OPGP; the rows would not be paired",
                        these.len(),
                        first.len()
                    )));
                }
                Some(_) => {}
            }
            for &(b, c) in &scored.scenes {
                a.collisions.insert(self.samples_seen + b as u64, c);
            }
        }
        self.samples_seen += samples.len() as u64;
        self.timings.stage2_s += t0.elapsed().as_secs_f64();
        // The occupancy-only network on the scenes the rows are scored on.
        let accepted = accepted.unwrap_or_default();
        if accepted.is_empty() {
            return Ok(());
        }
        let chosen: Vec<Sample>;
        let chosen: &[Sample] = if accepted.len() == samples.len() {
            samples
        } else {
            chosen = accepted.iter().map(|&b| samples[b].clone()).collect();
            &chosen
        };
        let t0 = Instant::now();
        let occ = predict_occupancy_checked(self.models.occupancy_only, chosen)?;
        *self.timings.stage1_s.entry("occupancy_only".into()).or_default() +=
            t0.elapsed().as_secs_f64();
        let n = occ.len() / chosen.len();
        for (j, s) in chosen.iter().enumerate() {
            self.occupancy_only.add(s, &occ[j * n..(j + 1) * n], self.mask_ego);
        }
        Ok(())
    }

    fn report(self, device: &str) -> CompareReport {
        let arm = |a: Arm| &self.arms[a as usize];
        let row = |a: Arm, p: Plan| {
            let acc = &arm(a).acc;
            match p {
                Plan::Stage1 => PlanningRow::of(&acc.vanilla_il),
                Plan::Refined => PlanningRow::of(&acc.opgp),
            }
        };
        let outcome = |a: Arm, p: Plan, key: &SceneKey| {
            arm(a).collisions.get(key).map(|c| match p {
                Plan::Stage1 => c.vanilla_il,
                Plan::Refined => c.opgp,
            })
        };
        let base = arm(Arm::Opgp);
        let mut paired = BTreeMap::new();
        for &(name, _, a, p) in ROWS.iter().skip(1) {
            let (mut grid, mut boxed) = (Discordance::default(), Discordance::default());
            for (key, il) in &base.collisions {
                if let Some(c) = outcome(a, p, key) {
                    grid.add(il.vanilla_il[0], c[0]);
                    boxed.add(il.vanilla_il[1], c[1]);
                }
            }
            let t = PairedTable {
                collision: PairedRow::of(&grid),
                collision_box: PairedRow::of(&boxed),
            };
            paired.insert(name.to_string(), t);
        }
        let planning = ComparePlanning {
            vanilla_il: PlanningRow {
                top1_min_fde_rate: base.acc.top1_min_fde.rate(),
                chosen_min_fde_rate: base.acc.chosen_min_fde.rate(),
                ..row(Arm::Opgp, Plan::Stage1)
            },
            dim: row(Arm::Dim, Plan::Stage1),
            dim_stage2: row(Arm::Dim, Plan::Refined),
            opgp: row(Arm::Opgp, Plan::Refined),
            opgp_no_warp: row(Arm::NoWarp, Plan::Refined),
            opgp_no_safety: row(Arm::NoSafety, Plan::Refined),
            opgp_oracle: row(Arm::Oracle, Plan::Refined),
            constant_velocity: row(Arm::ConstantVelocity, Plan::Stage1),
            constant_velocity_stage2: row(Arm::ConstantVelocity, Plan::Refined),
            log: LogRow::of(&base.acc.log),
        };
        let occupancy = CompareOccupancy {
            opgp: occupancy_rows(&base.acc.occupancy),
            occupancy_only: occupancy_rows(&self.occupancy_only),
            persistence: occupancy_rows(&arm(Arm::ConstantVelocity).acc.occupancy),
        };
        let mut skipped = self.inputs.skipped.clone();
        for (k, v) in &base.acc.skipped {
            *skipped.entry(k.clone()).or_default() += v;
        }
        let m = self.models;
        let models = [
            ("opgp", m.opgp.name()),
            ("dim", m.dim.name()),
            ("occupancy_only", m.occupancy_only.name()),
            ("constant_velocity", ConstantVelocity.name()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        CompareReport {
            compare: Comparison {
                planning,
                paired,
                occupancy,
                models,
                scenes: base.acc.scenes,
                skipped,
                repaired: self.inputs.repaired.clone(),
                device: device.to_string(),
                timings: self.timings,
            },
        }
    }
}

impl CompareReport {
    /// One-line JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }

    /// The planning row called `name` ([`ROWS`] names), if any.
    pub fn planning_row(&self, name: &str) -> Option<&PlanningRow> {
        let p = &self.compare.planning;
        Some(match name {
            "vanilla_il" => &p.vanilla_il,
            "dim" => &p.dim,
            "dim_stage2" => &p.dim_stage2,
            "opgp" => &p.opgp,
            "opgp_no_warp" => &p.opgp_no_warp,
            "opgp_no_safety" => &p.opgp_no_safety,
            "opgp_oracle" => &p.opgp_oracle,
            "constant_velocity" => &p.constant_velocity,
            "constant_velocity_stage2" => &p.constant_velocity_stage2,
            _ => return None,
        })
    }

    /// Both tables in Markdown, the paper's numbers beside ours where OPGP-REFERENCE.md §8
    /// has them (Vanilla-IL, OPGP; the paper's DIM-OPGP and STrajNet rows are not there).
    pub fn to_markdown(&self) -> String {
        let c = &self.compare;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Comparison on {} scenes (device: {}); every row on the same scenes. Models: {}.\n",
            c.scenes,
            c.device,
            c.models.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ")
        );
        let _ = writeln!(
            s,
            "Table I (rates in %, jerk m/s³, lat acc m/s², errors m; value ± half-width of the 95 % interval; paired: collisions (grid rule) Vanilla-IL has and the row not / the row has and Vanilla-IL not, McNemar's exact p)\n"
        );
        let _ = writeln!(
            s,
            "| method | collision % | collision % (box) | off-route % | jerk | lat acc | err 1 s | err 3 s | err 5 s | paired vs Vanilla-IL |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for (name, p) in PAPER_TABLE_I {
            let _ = writeln!(
                s,
                "| {name} (paper) | {} | | {} | {} | {} | {} | {} | {} | |",
                p[0], p[1], p[3], p[5], p[6], p[7], p[8]
            );
        }
        for (key, label, _, _) in ROWS {
            let Some(r) = self.planning_row(key) else { continue };
            let pct = |m: &str, v: Option<f64>| {
                with_ci(v.map(|v| 100.0 * v), r.ci(m).map(|c| c.map(|x| 100.0 * x)))
            };
            let val = |m: &str, v: Option<f64>| with_ci(v, r.ci(m));
            let paired = c.paired.get(key).map_or(String::new(), |t| {
                format!(
                    "{} / {}, p = {}",
                    t.collision.removed,
                    t.collision.added,
                    p_text(t.collision.p_value)
                )
            });
            let _ = writeln!(
                s,
                "| {label} | {} | {} | {} | {} | {} | {} | {} | {} | {paired} |",
                pct("collision_rate", r.collision_rate),
                pct("collision_rate_box", r.collision_rate_box),
                pct("off_route_rate", r.off_route_rate),
                val("jerk", r.jerk),
                val("lat_acc", r.lat_acc),
                val("l2_1s", r.l2_1s),
                val("l2_3s", r.l2_3s),
                val("l2_5s", r.l2_5s),
            );
        }
        let l = &c.planning.log;
        let _ = writeln!(
            s,
            "| log (paper: Vanilla-Test) | | | | {} | {} | | | | |",
            with_ci(l.jerk, l.ci95.get("jerk").copied()),
            with_ci(l.lat_acc, l.ci95.get("lat_acc").copied())
        );
        let _ = writeln!(
            s,
            "\nTable II (Waymo PR-AUC / soft-IoU, mean over t = 1..5 s frames with true occupancy; paper OPGP: observed {} / {}, occluded {} / {})\n",
            PAPER_TABLE_II[0], PAPER_TABLE_II[1], PAPER_TABLE_II[2], PAPER_TABLE_II[3]
        );
        let _ = writeln!(s, "| model | vehicle | pedestrian | cyclist | occluded |");
        let _ = writeln!(s, "|---|---|---|---|---|");
        let o = &c.occupancy;
        for (label, rows) in [
            ("OPGP", &o.opgp),
            ("occupancy only (STrajNet-style)", &o.occupancy_only),
            ("persistence", &o.persistence),
        ] {
            let cell = |class: &str| {
                rows.get(class).map_or("".into(), |r| {
                    format!("{} / {}", fixed(r.auc, 3), fixed(r.soft_iou, 3))
                })
            };
            let _ = writeln!(
                s,
                "| {label} | {} | {} | {} | {} |",
                cell("vehicle"),
                cell("pedestrian"),
                cell("cyclist"),
                cell("occluded")
            );
        }
        s
    }
}

/// A p-value: 3 decimals, or 2 significant digits in scientific notation below 0.001.
fn p_text(p: f64) -> String {
    if p < 1e-3 { format!("{p:.1e}") } else { format!("{p:.3}") }
}

/// Where [`compare`] writes its report in an output folder.
pub fn report_paths(out: &std::path::Path) -> (PathBuf, PathBuf) {
    (out.join("compare.json"), out.join("compare.md"))
}
