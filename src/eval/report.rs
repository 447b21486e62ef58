//! The evaluation report: JSON for machines ([`EvalReport`]) and Markdown tables for people,
//! next to the paper's published numbers (OPGP-REFERENCE.md §8).
//!
//! Rates are fractions in JSON and percentages in Markdown. Off-route and red-light rates are
//! relative to the logged human, as the paper reports them: #(plan violates ∧ log does not) /
//! #(log does not); the plain rates are kept as `*_all`. Every rate and mean has its 95 %
//! interval in `ci95` (Wilson for rates, Student's t for means; [`crate::metrics::stats`]),
//! and Markdown shows `value ± half-width`. `planning.paired` compares OPGP with Vanilla-IL
//! scene by scene (McNemar's exact test), `planning.log` is the logged future's comfort, and
//! `planning_by_family` breaks Table I down by scene family.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::accumulate::{EvalAccumulator, FrameScore, OCCUPANCY_CLASSES, OccupancyTable};
use super::exact::{Count, Discordance, ExactComfort, ExactPlanning, unscored};

/// One row of Table I. Rates are fractions, `None` (JSON `null`, Markdown `–`) over zero
/// scenes, and so is a mean over zero values; `ci95` holds the 95 % interval of every rate
/// (Wilson) and mean (Student's t, from Σx and Σx²) under the metric's own name; `unscored`
/// counts, per metric and reason, the scenes that have no value for it (they are not in that
/// metric's denominator).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanningRow {
    /// Scenes with a collision (grid rule, paper-comparable) / scenes.
    pub collision_rate: Option<f64>,
    /// Scenes with a collision (box rule: the ego box against every logged agent box at
    /// every 0.1 s step) / scenes.
    pub collision_rate_box: Option<f64>,
    /// Box-rule collisions whose first contact is *not* a follower driving into the ego's rear
    /// (`metrics::planning::BoxContact`) / scenes: the collisions the plan drove into. In
    /// open loop the logged followers do not react, so a plan slower than the log is run
    /// into from behind; this rate leaves those out.
    #[serde(default)]
    pub collision_rate_box_at_fault: Option<f64>,
    /// Off route where the log is on route / log on route.
    pub off_route_rate: Option<f64>,
    /// Through a red light where the log is not / log not through a red light.
    pub red_light_rate: Option<f64>,
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: Option<f64>,
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: Option<f64>,
    /// Mean |lateral acceleration|, DIPP's definition, m/s².
    pub lat_acc: Option<f64>,
    /// Mean |acceleration · normal| (with the centripetal part), m/s².
    pub lat_acc_normal: Option<f64>,
    /// Mean L2 error at 1 s, m.
    pub l2_1s: Option<f64>,
    /// Mean L2 error at 3 s, m.
    pub l2_3s: Option<f64>,
    /// Mean L2 error at 5 s, m.
    pub l2_5s: Option<f64>,
    /// Mean displacement error over the valid steps, m.
    pub ade: Option<f64>,
    /// Off route / scenes.
    pub off_route_rate_all: Option<f64>,
    /// Through a red light / scenes.
    pub red_light_rate_all: Option<f64>,
    /// Scenes.
    pub scenes: u64,
    /// Scenes with a collision (grid rule).
    pub collisions: u64,
    /// Scenes with a collision (box rule).
    pub collisions_box: u64,
    /// Of those, scenes whose first contact is a follower driving into the ego's rear.
    #[serde(default)]
    pub collisions_box_rear_end: u64,
    /// Plans with a non-finite value (counted as collisions and off route).
    pub invalid_plans: u64,
    /// Fraction of scenes whose top-scoring mode is the min-FDE mode (Vanilla-IL only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top1_min_fde_rate: Option<f64>,
    /// Fraction of scenes whose chosen mode (`EvalConfig::plan_selection`) is the min-FDE
    /// mode (Vanilla-IL only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chosen_min_fde_rate: Option<f64>,
    /// 95 % intervals, by metric name.
    pub ci95: BTreeMap<String, [f64; 2]>,
    /// Scenes without a value, by metric and reason.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub unscored: BTreeMap<String, BTreeMap<String, u64>>,
}

/// Names of the comfort metrics in [`ExactPlanning::comfort`] order.
const COMFORT: [&str; 4] = ["acc", "jerk", "lat_acc", "lat_acc_normal"];
/// Names of the L2 metrics in [`ExactPlanning::l2`] order.
const L2: [&str; 3] = ["l2_1s", "l2_3s", "l2_5s"];

fn add_unscored(
    out: &mut BTreeMap<String, BTreeMap<String, u64>>,
    metric: &str,
    why: &str,
    n: u64,
) {
    if n > 0 {
        out.entry(metric.to_string()).or_default().insert(why.to_string(), n);
    }
}

impl PlanningRow {
    /// Means, rates and intervals of exact sums (`None`, and no interval, where a
    /// denominator is 0).
    pub fn of(p: &ExactPlanning) -> Self {
        let all = |k: u64| Count { k, n: p.n };
        let rates = [
            ("collision_rate", all(p.collisions)),
            ("collision_rate_box", all(p.collisions_box)),
            ("off_route_rate", p.off_route_rel),
            ("red_light_rate", p.red_light_rel),
            ("off_route_rate_all", all(p.off_route)),
            ("red_light_rate_all", all(p.red_light)),
            (
                "collision_rate_box_at_fault",
                all(p.collisions_box.saturating_sub(p.collisions_box_rear_end)),
            ),
        ];
        let means = L2
            .iter()
            .zip(&p.l2)
            .chain(std::iter::once((&"ade", &p.ade)))
            .chain(COMFORT.iter().zip(&p.comfort));
        let mut ci95 = BTreeMap::new();
        for (name, c) in rates.iter().filter(|(_, c)| c.n > 0) {
            ci95.insert(name.to_string(), c.ci95());
        }
        for (name, m) in means.filter(|(_, m)| m.n > 0) {
            ci95.insert(name.to_string(), m.ci95());
        }
        let mut unscored = BTreeMap::new();
        for (i, name) in L2.iter().enumerate() {
            add_unscored(&mut unscored, name, unscored::INVALID_PLAN, p.invalid_plans);
            add_unscored(&mut unscored, name, unscored::GT_INVALID, p.l2_gt_invalid[i]);
        }
        add_unscored(&mut unscored, "ade", unscored::INVALID_PLAN, p.invalid_plans);
        add_unscored(&mut unscored, "ade", unscored::GT_INVALID, p.ade_gt_invalid);
        for name in COMFORT {
            add_unscored(&mut unscored, name, unscored::INVALID_PLAN, p.invalid_plans);
        }
        Self {
            collision_rate: rates[0].1.rate(),
            collision_rate_box: rates[1].1.rate(),
            off_route_rate: rates[2].1.rate(),
            red_light_rate: rates[3].1.rate(),
            acc: p.comfort[0].mean(),
            jerk: p.comfort[1].mean(),
            lat_acc: p.comfort[2].mean(),
            lat_acc_normal: p.comfort[3].mean(),
            l2_1s: p.l2[0].mean(),
            l2_3s: p.l2[1].mean(),
            l2_5s: p.l2[2].mean(),
            ade: p.ade.mean(),
            off_route_rate_all: rates[4].1.rate(),
            red_light_rate_all: rates[5].1.rate(),
            collision_rate_box_at_fault: rates[6].1.rate(),
            scenes: p.n,
            collisions: p.collisions,
            collisions_box: p.collisions_box,
            collisions_box_rear_end: p.collisions_box_rear_end,
            invalid_plans: p.invalid_plans,
            top1_min_fde_rate: None,
            chosen_min_fde_rate: None,
            ci95,
            unscored,
        }
    }

    /// The interval of `metric`, if the row has one.
    pub fn ci(&self, metric: &str) -> Option<[f64; 2]> {
        self.ci95.get(metric).copied()
    }
}

/// The comfort of the logged future (the paper's "Vanilla-Test" row): a human reference for
/// the plans' comfort numbers.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: Option<f64>,
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: Option<f64>,
    /// Mean |lateral acceleration|, DIPP's definition, m/s².
    pub lat_acc: Option<f64>,
    /// Mean |acceleration · normal|, m/s².
    pub lat_acc_normal: Option<f64>,
    /// Scenes scored (logged future valid at all 50 steps).
    pub scenes: u64,
    /// 95 % intervals (Student's t).
    pub ci95: BTreeMap<String, [f64; 2]>,
    /// Scenes not scored, by metric and reason.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub unscored: BTreeMap<String, BTreeMap<String, u64>>,
}

impl LogRow {
    /// The row of exact sums.
    pub fn of(c: &ExactComfort) -> Self {
        let mut unscored = BTreeMap::new();
        for name in COMFORT {
            add_unscored(&mut unscored, name, unscored::LOG_INCOMPLETE, c.incomplete);
        }
        Self {
            acc: c.comfort[0].mean(),
            jerk: c.comfort[1].mean(),
            lat_acc: c.comfort[2].mean(),
            lat_acc_normal: c.comfort[3].mean(),
            scenes: c.comfort[0].n,
            ci95: COMFORT
                .iter()
                .zip(&c.comfort)
                .filter(|(_, m)| m.n > 0)
                .map(|(n, m)| (n.to_string(), m.ci95()))
                .collect(),
            unscored,
        }
    }
}

/// The scene-paired comparison of OPGP against Vanilla-IL for one event.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PairedRow {
    /// Scenes where Vanilla-IL has the event and OPGP not.
    pub removed: u64,
    /// Scenes where OPGP has it and Vanilla-IL not.
    pub added: u64,
    /// McNemar's exact two-sided p-value of `removed` against `added`.
    pub p_value: f64,
}

impl PairedRow {
    /// The row of discordant counts (Vanilla-IL first).
    pub fn of(d: &Discordance) -> Self {
        Self { removed: d.first_only, added: d.second_only, p_value: d.p_value() }
    }
}

/// Paired comparisons, OPGP against Vanilla-IL.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PairedTable {
    /// Collisions, grid rule.
    pub collision: PairedRow,
    /// Collisions, box rule.
    pub collision_box: PairedRow,
}

/// Table I: the two methods, the log's comfort and the paired comparison.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanningTable {
    /// The chosen network plan (`EvalConfig::plan_selection`; the top-scoring one by
    /// default), unrefined.
    pub vanilla_il: PlanningRow,
    /// The refined plan.
    pub opgp: PlanningRow,
    /// The logged future's comfort.
    pub log: LogRow,
    /// OPGP against Vanilla-IL, scene by scene.
    pub paired: PairedTable,
}

/// Table I of one family of scenes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FamilyRow {
    /// Scenes of the family.
    pub scenes: u64,
    /// The chosen network plan (`EvalConfig::plan_selection`; the top-scoring one by default).
    pub vanilla_il: PlanningRow,
    /// The refined plan.
    pub opgp: PlanningRow,
}

/// One class of Table II.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OccupancyRow {
    /// Mean PR-AUC over the frames with true occupancy (Waymo's rule); `None` when no frame
    /// has any.
    pub auc: Option<f64>,
    /// Mean soft-IoU over the same frames.
    pub soft_iou: Option<f64>,
    /// PR-AUC per frame t = 1..5 s (`None` where the frame has no true occupancy).
    pub auc_per_frame: Vec<Option<f64>>,
    /// Soft-IoU per frame.
    pub soft_iou_per_frame: Vec<Option<f64>>,
    /// Frames counted in the means.
    pub frames_counted: usize,
}

impl OccupancyRow {
    /// Values of one class's per-frame sums.
    pub fn of(frames: &[FrameScore]) -> Self {
        let auc_per_frame: Vec<Option<f64>> =
            frames.iter().map(|f| f.nonempty.then(|| f.auc.value())).collect();
        let soft_iou_per_frame: Vec<Option<f64>> =
            frames.iter().map(|f| f.nonempty.then(|| f.iou.value())).collect();
        let counted: Vec<usize> = (0..frames.len()).filter(|&k| frames[k].nonempty).collect();
        let mean = |v: &[Option<f64>]| {
            (!counted.is_empty())
                .then(|| counted.iter().filter_map(|&k| v[k]).sum::<f64>() / counted.len() as f64)
        };
        Self {
            auc: mean(&auc_per_frame),
            soft_iou: mean(&soft_iou_per_frame),
            auc_per_frame,
            soft_iou_per_frame,
            frames_counted: counted.len(),
        }
    }
}

/// Table II of an occupancy table, by class name (`vehicle`, `pedestrian`, `cyclist`,
/// `occluded`).
pub fn occupancy_rows(t: &OccupancyTable) -> BTreeMap<String, OccupancyRow> {
    OCCUPANCY_CLASSES
        .iter()
        .zip(&t.classes)
        .map(|(n, f)| (n.to_string(), OccupancyRow::of(f)))
        .collect()
}

/// Refiner outcomes in the report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefineSummary {
    /// Converged before the limit.
    pub converged: u64,
    /// Hit the iteration limit.
    pub max_iterations: u64,
    /// Rejected (non-finite input; the network plan was kept).
    pub rejected: u64,
    /// Stopped because the damping ran out (best iterate kept).
    pub stalled: u64,
    /// Mean Gauss-Newton iterations per scene (`None` without scenes).
    pub mean_iterations: Option<f64>,
}

/// What `opgp eval --json` and `opgp merge --json` print: a pure function of the accumulator
/// and the run's labels, so merged shards print the same bytes as one run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Table I.
    pub planning: PlanningTable,
    /// Table I by scene family (synthetic families by name, `real` for WOMD scenes).
    pub planning_by_family: BTreeMap<String, FamilyRow>,
    /// Scenes whose SDC size was missing, zero or negative (the default size was used).
    pub sdc_size_defaulted: u64,
    /// Table II, by class: `vehicle`, `pedestrian`, `cyclist`, `occluded`.
    pub occupancy: BTreeMap<String, OccupancyRow>,
    /// Which device ran stage 2 (and stage 1).
    pub device: String,
    /// Which stage 1 ran ([`super::Stage1::name`]).
    pub stage1: String,
    /// Scenes evaluated.
    pub scenes: u64,
    /// Not evaluated, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// Repaired by scenario validation, by reason (items: agents, map points, states).
    #[serde(default)]
    pub repaired: BTreeMap<String, u64>,
    /// Refiner outcomes.
    pub refine: RefineSummary,
    /// The scenes refinement changed most: (scenario id, anchor step, mean change m).
    pub most_changed: Vec<(String, u32, f32)>,
    /// Closed-loop evaluation (`--closed-loop` runs only; set by the caller from the
    /// partial's closed-loop section).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<super::closed_loop::ClosedLoopReport>,
    /// Host ↔ device traffic of a GPU run (set by the caller from the partial's transfers).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gpu: Option<GpuReport>,
}

/// `VmHWM` (peak resident set) of this process from `/proc/self/status`, KiB.
pub fn vm_hwm_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Measurements of the process that made a report: where an evaluation's wall-clock time
/// went and its peak memory (`timings` in `opgp eval --json` and its report.json). Not part of
/// [`EvalReport`], which is a pure function of the results (merged shards and resumed runs
/// give the same bytes as one run); the eval command adds it beside them
/// ([`EvalReport::to_json_with_timings`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TimingsReport {
    /// The whole run: reading, features, both stages, metrics, partial-result writes (and the
    /// closed loop with `--closed-loop`), summed over resumed runs.
    pub total_s: f64,
    /// Reading and featurising (or decoding cached samples).
    pub features_s: f64,
    /// Stage 1, from samples to host outputs (batch building, the network, readback).
    pub stage1_s: f64,
    /// Samples through stage 1 per second of `stage1_s`, as `opgp bench forward` reports
    /// its `samples_per_s` (null when none went through).
    pub stage1_samples_per_s: Option<f64>,
    /// Stage 2 (building the refine batch and refining).
    pub stage2_s: f64,
    /// Metrics.
    pub metrics_s: f64,
    /// Scenes per batch (`--batch`).
    pub batch: usize,
    /// Closed loop (`--closed-loop` only): simulated scene-steps per second of its own time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_steps_per_s: Option<f64>,
    /// Closed loop (`--closed-loop` only): its own seconds, within `total_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop_s: Option<f64>,
    /// Peak resident memory of the process so far, KiB (`VmHWM` of `/proc/self/status`;
    /// `None` where there is no such file). Flat in the number of scenes: the input is
    /// streamed and every accumulator is bounded (the soak benchmark, `scripts/soak.sh`).
    pub vm_hwm_kib: Option<u64>,
}

impl TimingsReport {
    /// From a run's timings, its batch size and, for `--closed-loop`, the closed loop's.
    pub fn new(
        t: &super::partial::Timings,
        batch: usize,
        closed_loop: Option<&super::closed_loop::ClosedLoopTimings>,
    ) -> Self {
        let rate = |n: u64, s: f64| (n > 0 && s > 0.0).then(|| n as f64 / s);
        Self {
            total_s: t.total_s,
            features_s: t.features_s,
            stage1_s: t.stage1_s,
            stage1_samples_per_s: rate(t.stage1_samples, t.stage1_s),
            stage2_s: t.stage2_s,
            metrics_s: t.metrics_s,
            batch,
            scene_steps_per_s: closed_loop.and_then(|c| rate(c.scene_steps, c.total_s)),
            closed_loop_s: closed_loop.map(|c| c.total_s),
            vm_hwm_kib: vm_hwm_kib(),
        }
    }
}

/// Host ↔ device bytes of a GPU run per evaluated scene, counted where buffers are written
/// and read (`gpu::TransferCounter`; see [`super::partial::Transfers`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GpuReport {
    /// Everything written to the device per scene: stage 1's inputs and stage 2.
    pub bytes_to_device_per_scene: Option<f64>,
    /// Everything read back per scene: stage 1's outputs and stage 2's results.
    pub bytes_from_device_per_scene: Option<f64>,
    /// Stage 2's share of `bytes_to_device_per_scene`.
    pub stage2_bytes_to_device_per_scene: Option<f64>,
    /// Stage 2's share of `bytes_from_device_per_scene`.
    pub stage2_bytes_from_device_per_scene: Option<f64>,
    /// The totals the means come from.
    pub totals: super::partial::Transfers,
}

impl GpuReport {
    /// Per-scene means of `t` over `scenes` evaluated scenes (`None` when there are none).
    pub fn new(t: &super::partial::Transfers, scenes: u64) -> Self {
        let per = |b: u64| (scenes > 0).then(|| b as f64 / scenes as f64);
        Self {
            bytes_to_device_per_scene: per(t.stage1.to_device + t.stage2.to_device),
            bytes_from_device_per_scene: per(t.stage1.from_device + t.stage2.from_device),
            stage2_bytes_to_device_per_scene: per(t.stage2.to_device),
            stage2_bytes_from_device_per_scene: per(t.stage2.from_device),
            totals: *t,
        }
    }
}

impl EvalReport {
    /// The report of an accumulator.
    pub fn new(acc: &EvalAccumulator, device: &str, stage1: &str) -> Self {
        let occupancy = occupancy_rows(&acc.occupancy);
        let r = &acc.refine;
        Self {
            planning: PlanningTable {
                vanilla_il: PlanningRow {
                    top1_min_fde_rate: acc.top1_min_fde.rate(),
                    chosen_min_fde_rate: acc.chosen_min_fde.rate(),
                    ..PlanningRow::of(&acc.vanilla_il)
                },
                opgp: PlanningRow::of(&acc.opgp),
                log: LogRow::of(&acc.log),
                paired: PairedTable {
                    collision: PairedRow::of(&acc.paired_collision),
                    collision_box: PairedRow::of(&acc.paired_collision_box),
                },
            },
            planning_by_family: acc
                .by_family
                .iter()
                .map(|(name, g)| {
                    let row = FamilyRow {
                        scenes: g.scenes,
                        vanilla_il: PlanningRow::of(&g.vanilla_il),
                        opgp: PlanningRow::of(&g.opgp),
                    };
                    (name.clone(), row)
                })
                .collect(),
            sdc_size_defaulted: acc.sdc_size_defaulted,
            occupancy,
            device: device.to_string(),
            stage1: stage1.to_string(),
            scenes: acc.scenes,
            skipped: acc.skipped.clone(),
            repaired: acc.repaired.clone(),
            refine: RefineSummary {
                converged: r.converged,
                max_iterations: r.max_iterations,
                rejected: r.rejected,
                stalled: r.stalled,
                mean_iterations: (acc.scenes > 0).then(|| r.iterations as f64 / acc.scenes as f64),
            },
            most_changed: acc
                .most_changed
                .iter()
                .map(|c| (c.scenario_id.clone(), c.anchor_step, c.change_m))
                .collect(),
            closed_loop: None,
            gpu: None,
        }
    }

    /// The report with its GPU traffic section from a partial's transfers (GPU runs).
    pub fn with_transfers(mut self, transfers: Option<&super::partial::Transfers>) -> Self {
        self.gpu = transfers.map(|t| GpuReport::new(t, self.scenes));
        self
    }

    /// One-line JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }

    /// One-line JSON with the run's `timings` beside the results.
    pub fn to_json_with_timings(
        &self,
        timings: &TimingsReport,
    ) -> Result<String, serde_json::Error> {
        let mut v = serde_json::to_value(self)?;
        if let serde_json::Value::Object(m) = &mut v {
            m.insert("timings".into(), serde_json::to_value(timings)?);
        }
        serde_json::to_string(&v)
    }

    /// Table I and Table II in Markdown, with the paper's rows.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Stage 1: {}; device: {}; {} scenes evaluated{}{}.\n",
            self.stage1,
            self.device,
            self.scenes,
            counts_text("skipped", &self.skipped),
            counts_text("repaired", &self.repaired)
        );
        self.table_i_markdown(&mut s);
        let _ = writeln!(
            s,
            "\nTable II: occupancy (Waymo PR-AUC and soft-IoU, mean over t = 1..5 s frames with true occupancy)\n"
        );
        let _ = writeln!(s, "| class | PR-AUC | soft-IoU | frames |");
        let _ = writeln!(s, "|---|---|---|---|");
        let _ = writeln!(
            s,
            "| observed, Vec- (paper) | {} | {} | |",
            PAPER_TABLE_II[0], PAPER_TABLE_II[1]
        );
        let _ = writeln!(
            s,
            "| occluded, Occ- (paper) | {} | {} | |",
            PAPER_TABLE_II[2], PAPER_TABLE_II[3]
        );
        for name in OCCUPANCY_CLASSES {
            if let Some(r) = self.occupancy.get(name) {
                let _ = writeln!(
                    s,
                    "| {name} (this run) | {} | {} | {} |",
                    fixed(r.auc, 3),
                    fixed(r.soft_iou, 3),
                    r.frames_counted
                );
            }
        }
        if let Some(c) = &self.closed_loop {
            s.push_str(&c.to_markdown());
        }
        if let Some(g) = &self.gpu {
            let _ = writeln!(
                s,
                "\nGPU transfers per scene: {} B to the device, {} B back (stage 2: {} B up, {} B down; stage-2 occupancy made on the device in {} of {} batches).",
                fixed(g.bytes_to_device_per_scene, 0),
                fixed(g.bytes_from_device_per_scene, 0),
                fixed(g.stage2_bytes_to_device_per_scene, 0),
                fixed(g.stage2_bytes_from_device_per_scene, 0),
                g.totals.stage2_device_batches,
                g.totals.stage2_device_batches + g.totals.stage2_host_batches
            );
        }
        s
    }
}

impl EvalReport {
    /// Table I, the log row, the paired comparison and the per-family table in Markdown.
    fn table_i_markdown(&self, s: &mut String) {
        let _ = writeln!(
            s,
            "Table I: open-loop planning (rates in %, comfort in m/s² and m/s³, errors in m; this run: value ± half-width of the 95 % interval)\n"
        );
        let _ = writeln!(
            s,
            "| method | collision % | collision % (box) | off-route % | red-light % | jerk | acc | lat acc | err 1 s | err 3 s | err 5 s |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
        for (name, p) in PAPER_TABLE_I {
            let _ = writeln!(
                s,
                "| {name} (paper) | {} | | {} | {} | {} | {} | {} | {} | {} | {} |",
                p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]
            );
        }
        let p = &self.planning;
        for (name, r) in [("Vanilla-IL", &p.vanilla_il), ("OPGP", &p.opgp)] {
            let pct = |m: &str, v: Option<f64>| {
                with_ci(v.map(|v| 100.0 * v), r.ci(m).map(|c| c.map(|x| 100.0 * x)))
            };
            let val = |m: &str, v: Option<f64>| with_ci(v, r.ci(m));
            let _ = writeln!(
                s,
                "| {name} (this run) | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                pct("collision_rate", r.collision_rate),
                pct("collision_rate_box", r.collision_rate_box),
                pct("off_route_rate", r.off_route_rate),
                pct("red_light_rate", r.red_light_rate),
                val("jerk", r.jerk),
                val("acc", r.acc),
                val("lat_acc", r.lat_acc),
                val("l2_1s", r.l2_1s),
                val("l2_3s", r.l2_3s),
                val("l2_5s", r.l2_5s)
            );
        }
        let l = &p.log;
        let ci = |m: &str| l.ci95.get(m).copied();
        let _ = writeln!(
            s,
            "| Log (the logged future; paper: Vanilla-Test) | | | | | {} | {} | {} | | | |",
            with_ci(l.jerk, ci("jerk")),
            with_ci(l.acc, ci("acc")),
            with_ci(l.lat_acc, ci("lat_acc"))
        );
        let _ = writeln!(
            s,
            "\nOff-route and red-light rates count only scenes where the logged human does not violate (as the paper). Collisions: the published grid rule (ground-truth occupancy under the SDC box plus margins at t = 1..5 s, more than `collision_min_cells` cells) and the box rule (the SDC box against every logged agent box at every 0.1 s step). Lateral acceleration is DIPP's (lateral speed against the plan's heading)."
        );
        let _ = writeln!(
            s,
            "Box-rule collisions whose first contact is a follower driving into the ego's rear (the logged followers do not react to a plan slower than the log): Vanilla-IL {} of {}, OPGP {} of {}; at fault (the rest): Vanilla-IL {} %, OPGP {} %.",
            p.vanilla_il.collisions_box_rear_end,
            p.vanilla_il.collisions_box,
            p.opgp.collisions_box_rear_end,
            p.opgp.collisions_box,
            percent(p.vanilla_il.collision_rate_box_at_fault, 1),
            percent(p.opgp.collision_rate_box_at_fault, 1)
        );
        let (c, b) = (&p.paired.collision, &p.paired.collision_box);
        let _ = writeln!(
            s,
            "\nOPGP vs Vanilla-IL, scene by scene (McNemar's exact test): grid rule {} collisions removed, {} added, p = {:.3}; box rule {} removed, {} added, p = {:.3}.",
            c.removed, c.added, c.p_value, b.removed, b.added, b.p_value
        );
        if let Some(t) = p.vanilla_il.top1_min_fde_rate {
            let _ = writeln!(
                s,
                "The top-scoring mode is the min-FDE mode in {:.1} % of scenes.",
                100.0 * t
            );
        }
        // Under `top_score` the chosen mode is the top-scoring one: say it once.
        if let Some(t) =
            p.vanilla_il.chosen_min_fde_rate.filter(|&t| Some(t) != p.vanilla_il.top1_min_fde_rate)
        {
            let _ = writeln!(
                s,
                "The chosen mode (Vanilla-IL's plan) is the min-FDE mode in {:.1} % of scenes.",
                100.0 * t
            );
        }
        if self.sdc_size_defaulted > 0 {
            let _ = writeln!(
                s,
                "{} scenes had no usable SDC size; the collision rules used the default size.",
                self.sdc_size_defaulted
            );
        }
        if !self.planning_by_family.is_empty() {
            let _ = writeln!(s, "\nTable I by family (rates in %, errors in m)\n");
            let _ = writeln!(
                s,
                "| family | scenes | collision % IL / OPGP | collision % (box) IL / OPGP | err 5 s IL / OPGP |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|");
            for (name, f) in &self.planning_by_family {
                let (i, o) = (&f.vanilla_il, &f.opgp);
                let _ = writeln!(
                    s,
                    "| {name} | {} | {} / {} | {} / {} | {} / {} |",
                    f.scenes,
                    percent(i.collision_rate, 1),
                    percent(o.collision_rate, 1),
                    percent(i.collision_rate_box, 1),
                    percent(o.collision_rate_box, 1),
                    fixed(i.l2_5s, 2),
                    fixed(o.l2_5s, 2)
                );
            }
        }
    }
}

/// What Markdown prints for a rate or mean over zero items (JSON has `null`).
pub const NO_VALUE: &str = "–";

/// `value ± half-width` of a 95 % interval (3 decimals), or the value alone; [`NO_VALUE`]
/// without a value.
pub(crate) fn with_ci(v: Option<f64>, ci: Option<[f64; 2]>) -> String {
    match (v, ci) {
        (None, _) => NO_VALUE.to_string(),
        (Some(v), Some([lo, hi])) => format!("{v:.3} ± {:.3}", 0.5 * (hi - lo)),
        (Some(v), None) => format!("{v:.3}"),
    }
}

/// `v` with `decimals` decimals, or [`NO_VALUE`].
pub(crate) fn fixed(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| NO_VALUE.to_string(), |v| format!("{v:.decimals$}"))
}

/// A fraction as a percentage with `decimals` decimals, or [`NO_VALUE`].
pub(crate) fn percent(v: Option<f64>, decimals: usize) -> String {
    fixed(v.map(|v| 100.0 * v), decimals)
}

fn counts_text(label: &str, counts: &BTreeMap<String, u64>) -> String {
    if counts.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = counts.iter().map(|(k, v)| format!("{v} {k}")).collect();
    format!(", {label}: {}", parts.join(", "))
}

/// The paper's Table I (OPGP-REFERENCE.md §8): collision %, off-route %, red-light %, jerk,
/// acc, lat acc, error at 1 / 3 / 5 s (m); WOMD validation, interactive subset.
pub const PAPER_TABLE_I: [(&str, [f64; 9]); 2] = [
    ("Vanilla-IL", [7.575, 2.76, 1.671, 4.323, 0.676, 0.129, 0.195, 1.076, 2.759]),
    ("OPGP", [3.018, 1.809, 0.501, 3.869, 0.551, 0.156, 0.226, 1.21, 3.184]),
];

/// The paper's Table II for OPGP: Vec-AUC, Vec-sIoU, Occ-AUC, Occ-sIoU.
pub const PAPER_TABLE_II: [f64; 4] = [0.854, 0.679, 0.128, 0.02];
