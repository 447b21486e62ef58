//! The evaluation report: JSON for machines ([`EvalReport`]) and Markdown tables for people,
//! next to the paper's published numbers (OPGP-REFERENCE.md §8).
//!
//! Rates are fractions in JSON and percentages in Markdown. Off-route and red-light rates are
//! relative to the logged human, as the paper reports them: #(plan violates ∧ log does not) /
//! #(log does not); the plain rates are kept as `*_all`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::accumulate::{
    EvalAccumulator, ExactPlanning, FrameScore, OCCUPANCY_CLASSES, fixed_mean,
};

/// One row of Table I.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanningRow {
    /// Scenes with a collision / scenes.
    pub collision_rate: f64,
    /// Off route where the log is on route / log on route.
    pub off_route_rate: f64,
    /// Through a red light where the log is not / log not through a red light.
    pub red_light_rate: f64,
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: f64,
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: f64,
    /// Mean |lateral acceleration|, m/s².
    pub lat_acc: f64,
    /// Mean L2 error at 1 s, m.
    pub l2_1s: f64,
    /// Mean L2 error at 3 s, m.
    pub l2_3s: f64,
    /// Mean L2 error at 5 s, m.
    pub l2_5s: f64,
    /// Mean displacement error over the valid steps, m.
    pub ade: f64,
    /// Off route / scenes.
    pub off_route_rate_all: f64,
    /// Through a red light / scenes.
    pub red_light_rate_all: f64,
    /// Scenes.
    pub scenes: u64,
    /// Scenes with a collision.
    pub collisions: u64,
}

impl PlanningRow {
    /// Means and rates of exact sums (0 where a denominator is 0).
    pub fn of(p: &ExactPlanning) -> Self {
        let rate = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        Self {
            collision_rate: rate(p.collisions, p.n),
            off_route_rate: rate(p.off_route_gt_ok, p.gt_on_route),
            red_light_rate: rate(p.red_light_gt_ok, p.gt_no_red_light),
            jerk: fixed_mean(p.comfort_sum[1], p.comfort_n),
            acc: fixed_mean(p.comfort_sum[0], p.comfort_n),
            lat_acc: fixed_mean(p.comfort_sum[2], p.comfort_n),
            l2_1s: fixed_mean(p.l2_sum[0], p.l2_n[0]),
            l2_3s: fixed_mean(p.l2_sum[1], p.l2_n[1]),
            l2_5s: fixed_mean(p.l2_sum[2], p.l2_n[2]),
            ade: fixed_mean(p.ade_sum, p.ade_n),
            off_route_rate_all: rate(p.off_route, p.n),
            red_light_rate_all: rate(p.red_light, p.n),
            scenes: p.n,
            collisions: p.collisions,
        }
    }
}

/// Table I: the two methods.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanningTable {
    /// The top-scoring network plan, unrefined.
    pub vanilla_il: PlanningRow,
    /// The refined plan.
    pub opgp: PlanningRow,
}

/// One class of Table II.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OccupancyRow {
    /// Mean PR-AUC over the frames with true occupancy (Waymo's rule).
    pub auc: f64,
    /// Mean soft-IoU over the same frames.
    pub soft_iou: f64,
    /// PR-AUC per frame t = 1..5 s (0 where the frame has no true occupancy).
    pub auc_per_frame: Vec<f64>,
    /// Soft-IoU per frame.
    pub soft_iou_per_frame: Vec<f64>,
    /// Frames counted in the means.
    pub frames_counted: usize,
}

impl OccupancyRow {
    /// Values of one class's per-frame sums.
    pub fn of(frames: &[FrameScore]) -> Self {
        let auc_per_frame: Vec<f64> =
            frames.iter().map(|f| if f.nonempty { f.auc.value() } else { 0.0 }).collect();
        let soft_iou_per_frame: Vec<f64> =
            frames.iter().map(|f| if f.nonempty { f.iou.value() } else { 0.0 }).collect();
        let counted: Vec<usize> = (0..frames.len()).filter(|&k| frames[k].nonempty).collect();
        let mean = |v: &[f64]| {
            if counted.is_empty() {
                0.0
            } else {
                counted.iter().map(|&k| v[k]).sum::<f64>() / counted.len() as f64
            }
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

/// Refiner outcomes in the report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefineSummary {
    /// Converged before the limit.
    pub converged: u64,
    /// Hit the iteration limit.
    pub max_iterations: u64,
    /// Rejected (non-finite input; the network plan was kept).
    pub rejected: u64,
    /// Mean Gauss-Newton iterations per scene.
    pub mean_iterations: f64,
}

/// What `opgp eval --json` and `opgp merge --json` print: a pure function of the accumulator
/// and the run's labels, so merged shards print the same bytes as one run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Table I.
    pub planning: PlanningTable,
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
    /// Refiner outcomes.
    pub refine: RefineSummary,
    /// The scenes refinement changed most: (scenario id, anchor step, mean change m).
    pub most_changed: Vec<(String, u32, f32)>,
    /// Closed-loop evaluation (`--closed-loop` runs only; set by the caller from the
    /// partial's closed-loop section).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<super::closed_loop::ClosedLoopReport>,
}

impl EvalReport {
    /// The report of an accumulator.
    pub fn new(acc: &EvalAccumulator, device: &str, stage1: &str) -> Self {
        let occupancy = OCCUPANCY_CLASSES
            .iter()
            .zip(&acc.occupancy.classes)
            .map(|(n, f)| (n.to_string(), OccupancyRow::of(f)))
            .collect();
        let r = &acc.refine;
        Self {
            planning: PlanningTable {
                vanilla_il: PlanningRow::of(&acc.vanilla_il),
                opgp: PlanningRow::of(&acc.opgp),
            },
            occupancy,
            device: device.to_string(),
            stage1: stage1.to_string(),
            scenes: acc.scenes,
            skipped: acc.skipped.clone(),
            refine: RefineSummary {
                converged: r.converged,
                max_iterations: r.max_iterations,
                rejected: r.rejected,
                mean_iterations: if acc.scenes == 0 {
                    0.0
                } else {
                    r.iterations as f64 / acc.scenes as f64
                },
            },
            most_changed: acc
                .most_changed
                .iter()
                .map(|c| (c.scenario_id.clone(), c.anchor_step, c.change_m))
                .collect(),
            closed_loop: None,
        }
    }

    /// One-line JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }

    /// Table I and Table II in Markdown, with the paper's rows.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Stage 1: {}; device: {}; {} scenes evaluated{}.\n",
            self.stage1,
            self.device,
            self.scenes,
            skipped_text(&self.skipped)
        );
        let _ = writeln!(
            s,
            "Table I: open-loop planning (rates in %, comfort in m/s² and m/s³, errors in m)\n"
        );
        let _ = writeln!(
            s,
            "| method | collision % | off-route % | red-light % | jerk | acc | lat acc | err 1 s | err 3 s | err 5 s |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for (name, p) in PAPER_TABLE_I {
            let _ = writeln!(
                s,
                "| {name} (paper) | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]
            );
        }
        for (name, r) in [("Vanilla-IL", &self.planning.vanilla_il), ("OPGP", &self.planning.opgp)]
        {
            let _ = writeln!(
                s,
                "| {name} (this run) | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                100.0 * r.collision_rate,
                100.0 * r.off_route_rate,
                100.0 * r.red_light_rate,
                r.jerk,
                r.acc,
                r.lat_acc,
                r.l2_1s,
                r.l2_3s,
                r.l2_5s
            );
        }
        let _ = writeln!(
            s,
            "\nOff-route and red-light rates count only scenes where the logged human does not violate (as the paper); collisions are against ground-truth occupancy under the SDC box at t = 1..5 s (the code's rule: more than `collision_min_cells` cells)."
        );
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
                    "| {name} (this run) | {:.3} | {:.3} | {} |",
                    r.auc, r.soft_iou, r.frames_counted
                );
            }
        }
        if let Some(c) = &self.closed_loop {
            s.push_str(&c.to_markdown());
        }
        s
    }
}

fn skipped_text(skipped: &BTreeMap<String, u64>) -> String {
    if skipped.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = skipped.iter().map(|(k, v)| format!("{v} {k}")).collect();
    format!(", skipped: {}", parts.join(", "))
}

/// The paper's Table I (OPGP-REFERENCE.md §8): collision %, off-route %, red-light %, jerk,
/// acc, lat acc, error at 1 / 3 / 5 s (m); WOMD validation, interactive subset.
pub const PAPER_TABLE_I: [(&str, [f64; 9]); 2] = [
    ("Vanilla-IL", [7.575, 2.76, 1.671, 4.323, 0.676, 0.129, 0.195, 1.076, 2.759]),
    ("OPGP", [3.018, 1.809, 0.501, 3.869, 0.551, 0.156, 0.226, 1.21, 3.184]),
];

/// The paper's Table II for OPGP: Vec-AUC, Vec-sIoU, Occ-AUC, Occ-sIoU.
pub const PAPER_TABLE_II: [f64; 4] = [0.854, 0.679, 0.128, 0.02];
