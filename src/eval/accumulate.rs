//! [`EvalAccumulator`]: Table I and Table II sums, exact under merge.
//!
//! Every sum is an integer: counts are `u64`, planning metrics are fixed-point moments
//! ([`super::exact`]), occupancy uses the bucketed PR-AUC counts and fixed-point soft-IoU sums
//! of [`crate::metrics::occupancy`]. Integer addition is associative
//! and commutative, so merging shard accumulators in any order gives exactly the accumulator
//! of one unsharded run, and the report JSON is bit-identical. (The quantisation, 10⁻¹² m, is
//! far below f32 precision of the per-sample metrics.)

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::features::Sample;
use crate::metrics::occupancy::{PrAuc, SoftIou, bucket};
use crate::metrics::planning::{
    self, Box2, Comfort, GtOccupancy, PlanningMetrics, PlanningSample, displacement_errors,
};
use crate::refine::{RefinedPlan, Termination};
use crate::shapes::{GRID_PIXELS, N_PRED_FRAMES, N_STEPS};

pub use super::exact::{
    Count, Discordance, ExactComfort, ExactPlanning, FIX, Moments, fix, fixed_mean,
};
use super::stage1::{Plan, Stage1Output};
use super::stage2::{route_polyline, sdc_size};
use super::{EvalConfig, EvalError};

/// PR-AUC and soft-IoU sums of one occupancy frame.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameScore {
    /// Bucketed PR counts.
    pub auc: PrAuc,
    /// Soft-IoU sums.
    pub iou: SoftIou,
    /// Some true cell was occupied (the frame counts, as in Waymo's metrics).
    pub nonempty: bool,
}

impl FrameScore {
    /// Adds one frame: `truth` 0/1 cells, `pred` probabilities. Identical sums to
    /// `PrAuc::add` + `SoftIou::add` on the f32 truth (t·p = p or 0, t = 1 or 0), in one pass
    /// with one fixed-point conversion per non-zero prediction instead of three per cell.
    pub fn add(&mut self, truth: &[u8], pred: &[f32]) {
        let one = (1.0 * FIX) as i128;
        let (mut tp, mut t_sum, mut p_sum) = (0i128, 0i128, 0i128);
        for (&t, &p) in truth.iter().zip(pred) {
            let b = bucket(p);
            // NaN predictions count as 0, as `SoftIou` does (NaN as i128 is 0).
            let fp = if p != 0.0 && !p.is_nan() { (f64::from(p) * FIX).round() as i128 } else { 0 };
            p_sum += fp;
            if t != 0 {
                self.auc.pos[b] += 1;
                tp += fp;
                t_sum += one;
                self.nonempty = true;
            } else {
                self.auc.neg[b] += 1;
            }
        }
        self.iou.tp += tp;
        self.iou.t += t_sum;
        self.iou.p += p_sum;
    }

    fn merge(&mut self, o: &Self) {
        self.auc.merge(&o.auc);
        self.iou.merge(&o.iou);
        self.nonempty |= o.nonempty;
    }
}

/// Class names of [`OccupancyTable::classes`], in order.
pub const OCCUPANCY_CLASSES: [&str; 4] = ["vehicle", "pedestrian", "cyclist", "occluded"];

/// Table II sums: per class (observed vehicle, pedestrian, cyclist; occluded = union of the
/// classes' occluded targets vs the occluded channel), per frame t = 1..5 s, pooled over
/// every scene like one official call on a batch of all of them.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct OccupancyTable {
    /// `[4 classes][5 frames]`.
    pub classes: Vec<Vec<FrameScore>>,
}

impl Default for OccupancyTable {
    fn default() -> Self {
        Self { classes: vec![vec![FrameScore::default(); N_PRED_FRAMES]; OCCUPANCY_CLASSES.len()] }
    }
}

impl OccupancyTable {
    /// Adds one scene: `pred` is its `[4][5][H][W]` stage-1 occupancy.
    pub fn add(&mut self, sample: &Sample, pred: &[f32], mask_ego: bool) {
        let n = sample.observed.plane_len();
        let frames = N_PRED_FRAMES.min(sample.observed.planes / 3);
        for k in 0..frames {
            let ego = sample.ego_future_mask.plane_u8(k);
            for (c, class) in self.classes.iter_mut().enumerate() {
                let truth: Vec<u8> = if c < 3 {
                    let plane = sample.observed.plane_u8(k * 3 + c);
                    plane
                        .iter()
                        .zip(&ego)
                        .map(|(&v, &e)| u8::from(v != 0 && !(mask_ego && e != 0)))
                        .collect()
                } else {
                    // The union of the classes' occluded targets (OPGP's `gt_occ`).
                    let mut u = sample.occluded.plane_u8(k * 3);
                    for cc in 1..3 {
                        for (a, b) in u.iter_mut().zip(sample.occluded.plane_u8(k * 3 + cc)) {
                            *a |= b;
                        }
                    }
                    u
                };
                let p = &pred[(c * N_PRED_FRAMES + k) * n..(c * N_PRED_FRAMES + k + 1) * n];
                class[k].add(&truth, p);
            }
        }
    }

    /// Adds another shard's sums.
    pub fn merge(&mut self, o: &Self) {
        for (a, b) in self.classes.iter_mut().zip(&o.classes) {
            for (x, y) in a.iter_mut().zip(b) {
                x.merge(y);
            }
        }
    }
}

/// How the refiner ended, counted.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefineStats {
    /// Converged before the iteration limit.
    pub converged: u64,
    /// Hit the iteration limit (best iterate kept).
    pub max_iterations: u64,
    /// Rejected for non-finite input (the network plan is kept as the refined plan).
    pub rejected: u64,
    /// Stopped because the damping ran out (no descent left; best iterate kept).
    #[serde(default)]
    pub stalled: u64,
    /// Σ Gauss-Newton iterations.
    pub iterations: u64,
}

/// A scene where refinement moved the plan, for `--render-worst`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChangedScene {
    /// Scenario id.
    pub scenario_id: String,
    /// Anchor step.
    pub anchor_step: u32,
    /// Mean distance between the network and the refined plan, m.
    pub change_m: f32,
}

/// Table I sums of one group of scenes (a family, in `planning_by_family`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GroupPlanning {
    /// Scenes.
    pub scenes: u64,
    /// The chosen network plan (`EvalConfig::plan_selection`; the top-scoring one by default).
    pub vanilla_il: ExactPlanning,
    /// The refined plan.
    pub opgp: ExactPlanning,
}

impl GroupPlanning {
    fn merge(&mut self, o: &Self) {
        self.scenes += o.scenes;
        self.vanilla_il.merge(&o.vanilla_il);
        self.opgp.merge(&o.opgp);
    }
}

/// The family label of a scene for `planning_by_family`: the synthetic family its id names
/// ([`crate::synth::family_of`]), or `real` for any other (a WOMD scenario).
pub fn scene_family(scenario_id: &str) -> String {
    crate::synth::family_of(scenario_id).map_or_else(|| "real".to_string(), |f| f.to_string())
}

/// One scene's collisions (grid rule, box rule) for Vanilla-IL and OPGP.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SceneCollisions {
    /// The chosen network plan (`EvalConfig::plan_selection`; the top-scoring one by
    /// default): (grid rule, box rule).
    pub vanilla_il: [bool; 2],
    /// The refined plan: (grid rule, box rule).
    pub opgp: [bool; 2],
}

/// Everything an evaluation adds up; merge shards with [`EvalAccumulator::merge`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalAccumulator {
    /// Scenes evaluated (in both tables).
    pub scenes: u64,
    /// Scenes or records not evaluated, by reason (`corrupt_record`, `no_route`, …).
    pub skipped: BTreeMap<String, u64>,
    /// Repairs scenario validation made, by reason (`agent_non_finite`, …), counted per item
    /// (agents dropped, map points removed); `features::validation` lists them.
    #[serde(default)]
    pub repaired: BTreeMap<String, u64>,
    /// The chosen network plan (`EvalConfig::plan_selection`; the top-scoring one by
    /// default), unrefined.
    pub vanilla_il: ExactPlanning,
    /// The refined plan.
    pub opgp: ExactPlanning,
    /// Comfort of the logged future (the paper's "Vanilla-Test" row).
    pub log: ExactComfort,
    /// Collisions (grid rule), Vanilla-IL first and OPGP second.
    pub paired_collision: Discordance,
    /// Collisions (box rule), Vanilla-IL first and OPGP second.
    pub paired_collision_box: Discordance,
    /// Scenes whose top-scoring mode is the min-FDE mode (of those with a valid 5 s log).
    pub top1_min_fde: Count,
    /// Scenes whose chosen mode (`EvalConfig::plan_selection`, Vanilla-IL's plan) is the
    /// min-FDE mode; the same as `top1_min_fde` under `top_score`.
    #[serde(default)]
    pub chosen_min_fde: Count,
    /// Scenes whose logged SDC size was missing, zero or negative, so the collision rules
    /// used [`EvalConfig::default_sdc_size_m`].
    pub sdc_size_defaulted: u64,
    /// Table I per family (`real` for WOMD scenes).
    pub by_family: BTreeMap<String, GroupPlanning>,
    /// Table II.
    pub occupancy: OccupancyTable,
    /// Refiner outcomes.
    pub refine: RefineStats,
    /// The scenes refinement changed most, most first (ties by id).
    pub most_changed: Vec<ChangedScene>,
    /// How many `most_changed` keeps.
    pub keep_most_changed: usize,
}

impl EvalAccumulator {
    /// Empty, keeping `cfg.keep_most_changed` changed scenes.
    pub fn new(cfg: &EvalConfig) -> Self {
        Self {
            scenes: 0,
            skipped: BTreeMap::new(),
            repaired: BTreeMap::new(),
            vanilla_il: ExactPlanning::default(),
            opgp: ExactPlanning::default(),
            log: ExactComfort::default(),
            paired_collision: Discordance::default(),
            paired_collision_box: Discordance::default(),
            top1_min_fde: Count::default(),
            chosen_min_fde: Count::default(),
            sdc_size_defaulted: 0,
            by_family: BTreeMap::new(),
            occupancy: OccupancyTable::default(),
            refine: RefineStats::default(),
            most_changed: Vec::new(),
            keep_most_changed: cfg.keep_most_changed,
        }
    }

    /// Counts `n` skips for `reason`.
    pub fn skip(&mut self, reason: &str, n: u64) {
        if n > 0 {
            *self.skipped.entry(reason.to_string()).or_default() += n;
        }
    }

    /// Counts `n` repairs for `reason`.
    pub fn repair(&mut self, reason: &str, n: u64) {
        if n > 0 {
            *self.repaired.entry(reason.to_string()).or_default() += n;
        }
    }

    /// Adds one scene: its stage-1 output (sample `b` of `out`) and its refined plan. Returns
    /// the scene's collisions, for comparisons paired across runs (`super::compare`).
    pub fn add_scene(
        &mut self,
        sample: &Sample,
        out: &Stage1Output,
        b: usize,
        refined: &RefinedPlan,
        cfg: &EvalConfig,
    ) -> Result<SceneCollisions, EvalError> {
        let chosen = out.chosen_mode(b, cfg.plan_selection);
        let il = &out.plans_of(b)[chosen];
        let truth = SceneTruth::of(sample, cfg)?;
        let (m_il, m_op) = (truth.metrics(il), truth.metrics(&refined.plan));
        self.scenes += 1;
        self.vanilla_il.add(&m_il);
        self.opgp.add(&m_op);
        self.log.add(truth.log_comfort());
        self.paired_collision.add(m_il.collision, m_op.collision);
        self.paired_collision_box.add(m_il.collision_box, m_op.collision_box);
        if let Some(best) = truth.min_fde_mode(out.plans_of(b)) {
            self.top1_min_fde.add(best == out.top_mode(b));
            self.chosen_min_fde.add(best == chosen);
        }
        self.sdc_size_defaulted += u64::from(truth.size_defaulted);
        let g = self.by_family.entry(scene_family(&sample.scenario_id)).or_default();
        g.scenes += 1;
        g.vanilla_il.add(&m_il);
        g.opgp.add(&m_op);
        self.occupancy.add(sample, out.occupancy_of(b), cfg.mask_ego_occupancy);
        match refined.termination {
            Termination::Converged => self.refine.converged += 1,
            Termination::MaxIterations => self.refine.max_iterations += 1,
            Termination::NonFiniteInput => self.refine.rejected += 1,
            Termination::Stalled => self.refine.stalled += 1,
        }
        self.refine.iterations += u64::from(refined.iterations);
        let change = il
            .iter()
            .zip(&refined.plan)
            .map(|(a, r)| (a[0] - r[0]).hypot(a[1] - r[1]))
            .sum::<f32>()
            / N_STEPS as f32;
        self.push_changed(ChangedScene {
            scenario_id: sample.scenario_id.clone(),
            anchor_step: sample.anchor_step,
            change_m: change,
        });
        Ok(SceneCollisions {
            vanilla_il: [m_il.collision, m_il.collision_box],
            opgp: [m_op.collision, m_op.collision_box],
        })
    }

    fn push_changed(&mut self, c: ChangedScene) {
        if self.keep_most_changed == 0 {
            return;
        }
        self.most_changed.push(c);
        self.most_changed.sort_by(|a, b| {
            b.change_m
                .total_cmp(&a.change_m)
                .then_with(|| a.scenario_id.cmp(&b.scenario_id))
                .then(a.anchor_step.cmp(&b.anchor_step))
        });
        self.most_changed.truncate(self.keep_most_changed);
    }

    /// Adds another shard's accumulator: the result equals one run over both shards' scenes.
    pub fn merge(&mut self, o: &Self) {
        self.scenes += o.scenes;
        for (k, v) in &o.skipped {
            *self.skipped.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &o.repaired {
            *self.repaired.entry(k.clone()).or_default() += v;
        }
        self.vanilla_il.merge(&o.vanilla_il);
        self.opgp.merge(&o.opgp);
        self.log.merge(&o.log);
        self.paired_collision.merge(&o.paired_collision);
        self.paired_collision_box.merge(&o.paired_collision_box);
        self.top1_min_fde.merge(&o.top1_min_fde);
        self.chosen_min_fde.merge(&o.chosen_min_fde);
        self.sdc_size_defaulted += o.sdc_size_defaulted;
        for (k, g) in &o.by_family {
            self.by_family.entry(k.clone()).or_default().merge(g);
        }
        self.occupancy.merge(&o.occupancy);
        self.refine.converged += o.refine.converged;
        self.refine.max_iterations += o.refine.max_iterations;
        self.refine.rejected += o.refine.rejected;
        self.refine.stalled += o.refine.stalled;
        self.refine.iterations += o.refine.iterations;
        self.keep_most_changed = self.keep_most_changed.max(o.keep_most_changed);
        for c in &o.most_changed {
            self.push_changed(c.clone());
        }
    }
}

/// Ground-truth occupancy for the collision check, `[5][H][W]`: all classes, observed and
/// occluded, with the SDC's own cells removed, clamped to 1.
pub fn collision_grid(sample: &Sample) -> Vec<f32> {
    let n = sample.observed.plane_len();
    let frames = N_PRED_FRAMES.min(sample.observed.planes / 3);
    let mut out = vec![0.0; N_PRED_FRAMES * n];
    for k in 0..frames {
        let ego = sample.ego_future_mask.plane_u8(k);
        let dst = &mut out[k * n..(k + 1) * n];
        for c in 0..3 {
            for planes in [&sample.observed, &sample.occluded] {
                for ((d, v), e) in dst.iter_mut().zip(planes.plane_u8(k * 3 + c)).zip(&ego) {
                    if v != 0 && *e == 0 {
                        *d = 1.0;
                    }
                }
            }
        }
    }
    out
}

/// What Table I scores a plan against in one scene (built once, used for every method).
pub struct SceneTruth {
    route: Vec<[f32; 2]>,
    gt: Plan,
    gt_valid: [bool; N_STEPS],
    grid: Vec<f32>,
    boxes: Vec<Vec<Box2>>,
    size: [f32; 2],
    grid_box: [f32; 2],
    /// The SDC's logged size was unusable and [`EvalConfig::default_sdc_size_m`] was used.
    pub size_defaulted: bool,
    red_light_station_m: Option<f32>,
    min_cells: usize,
}

impl SceneTruth {
    /// The scene's route, logged future, collision grid, other agents' logged boxes per step,
    /// and the SDC's size (its logged size; the documented default where that is missing,
    /// zero or negative).
    pub fn of(sample: &Sample, cfg: &EvalConfig) -> Result<Self, EvalError> {
        if sample.observed.plane_len() != GRID_PIXELS {
            return Err(EvalError::Config(
                "planning metrics need the network's 128x128 grid".into(),
            ));
        }
        let route = route_polyline(sample).map_err(|r| {
            EvalError::Config(format!("scene metrics on a scene without a route ({r})"))
        })?;
        let (gt, gt_valid) = ground_truth(sample);
        let (size, size_defaulted) = sdc_size(sample, cfg);
        let fb = &sample.future_boxes;
        let boxes = (0..N_STEPS.min(fb.steps))
            .map(|k| {
                (0..fb.len())
                    .filter_map(|a| fb.at(a, k).map(|p| Box2::at_pose(p, fb.size[a])))
                    .collect()
            })
            .collect();
        Ok(Self {
            route,
            gt,
            gt_valid,
            grid: collision_grid(sample),
            boxes,
            size,
            grid_box: [size[0] + cfg.collision_margin_m[0], size[1] + cfg.collision_margin_m[1]],
            size_defaulted,
            red_light_station_m: sample.route.red_light_s(),
            min_cells: cfg.collision_min_cells,
        })
    }

    /// Table I metrics of `plan` (metrics::planning with the eval protocol).
    pub fn metrics(&self, plan: &Plan) -> PlanningMetrics {
        planning::evaluate(&PlanningSample {
            plan,
            gt: &self.gt,
            gt_valid: &self.gt_valid,
            route: &self.route,
            red_light_station_m: self.red_light_station_m,
            ego_size_m: self.size,
            collision_box_m: self.grid_box,
            gt_occupancy: Some(GtOccupancy { grid: &self.grid, min_cells: self.min_cells }),
            gt_boxes: Some(&self.boxes),
        })
    }

    /// Comfort of the logged future, where all of its steps are valid.
    pub fn log_comfort(&self) -> Option<Comfort> {
        self.gt_valid.iter().all(|&v| v).then(|| planning::comfort(&self.gt))
    }

    /// The mode of `plans` with the smallest L2 error at 5 s (the first minimum); `None` where
    /// the log is invalid at 5 s or no plan is finite there.
    pub fn min_fde_mode(&self, plans: &[Plan]) -> Option<usize> {
        let fde = |p: &Plan| displacement_errors(p, &self.gt, &self.gt_valid).0[2];
        let mut best: Option<(usize, f32)> = None;
        for (i, p) in plans.iter().enumerate() {
            let e = fde(p);
            if e.is_finite() && best.is_none_or(|(_, b)| e < b) {
                best = Some((i, e));
            }
        }
        best.map(|(i, _)| i)
    }
}

/// Table I metrics of `plan` in `sample` (one-off; [`SceneTruth`] shares the work).
pub fn scene_metrics(
    sample: &Sample,
    plan: &Plan,
    cfg: &EvalConfig,
) -> Result<PlanningMetrics, EvalError> {
    Ok(SceneTruth::of(sample, cfg)?.metrics(plan))
}

/// The logged future as a plan, with validity (steps past the sample's future are invalid).
pub fn ground_truth(sample: &Sample) -> (Plan, [bool; N_STEPS]) {
    let mut gt = [[0.0; 3]; N_STEPS];
    let mut valid = [false; N_STEPS];
    for k in 0..N_STEPS {
        if let (Some(f), Some(&v)) =
            (sample.ego_future.get(k * 5..k * 5 + 3), sample.ego_future_valid.get(k))
        {
            gt[k] = [f[0], f[1], f[2]];
            valid[k] = v != 0;
        }
    }
    (gt, valid)
}
