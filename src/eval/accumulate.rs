//! [`EvalAccumulator`]: Table I and Table II sums, exact under merge.
//!
//! Every sum is an integer: counts are `u64`, metric values are added in 2⁻⁴⁰ fixed point
//! (`i128`, values clamped to ±10⁹ first), occupancy uses the bucketed PR-AUC counts and
//! fixed-point soft-IoU sums of [`crate::metrics::occupancy`]. Integer addition is associative
//! and commutative, so merging shard accumulators in any order gives exactly the accumulator
//! of one unsharded run, and the report JSON is bit-identical. (The quantisation, 10⁻¹² m, is
//! far below f32 precision of the per-sample metrics.)

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::features::Sample;
use crate::metrics::occupancy::{PrAuc, SoftIou, bucket};
use crate::metrics::planning::{self, GtOccupancy, PlanningMetrics, PlanningSample};
use crate::refine::{RefinedPlan, Termination};
use crate::shapes::{GRID_PIXELS, N_PRED_FRAMES, N_STEPS};

use super::stage1::{Plan, Stage1Output};
use super::stage2::{ego_size, route_polyline};
use super::{EvalConfig, EvalError};

/// Fixed-point scale of metric sums (2⁴⁰).
pub const FIX: f64 = (1u64 << 40) as f64;
/// Values are clamped to ±this before fixing, so no sum can overflow.
const CLAMP: f64 = 1e9;

/// A value in 2⁻⁴⁰ fixed point.
pub fn fix(v: f32) -> i128 {
    (f64::from(v).clamp(-CLAMP, CLAMP) * FIX).round() as i128
}

/// Sum / count as f64 (0 when the count is 0).
pub fn fixed_mean(sum: i128, n: u64) -> f64 {
    if n == 0 { 0.0 } else { sum as f64 / FIX / n as f64 }
}

/// Exact sums of [`PlanningMetrics`] for one method (Table I row).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExactPlanning {
    /// Scenes.
    pub n: u64,
    /// Σ L2 at 1/3/5 s (fixed point) over scenes whose ground truth is valid there.
    pub l2_sum: [i128; 3],
    /// Counts of `l2_sum`.
    pub l2_n: [u64; 3],
    /// Σ ADE (fixed point).
    pub ade_sum: i128,
    /// Count of `ade_sum`.
    pub ade_n: u64,
    /// Scenes with a collision.
    pub collisions: u64,
    /// Plans off route.
    pub off_route: u64,
    /// Plans off route whose ground truth is on route.
    pub off_route_gt_ok: u64,
    /// Ground truths on route.
    pub gt_on_route: u64,
    /// Plans through a red light.
    pub red_light: u64,
    /// Plans through a red light where the logged human does not run it.
    pub red_light_gt_ok: u64,
    /// Ground truths without a red-light violation.
    pub gt_no_red_light: u64,
    /// Σ |acc|, |jerk|, |lat acc| (fixed point).
    pub comfort_sum: [i128; 3],
    /// Scenes with finite comfort values.
    pub comfort_n: u64,
}

impl ExactPlanning {
    /// Adds one scene.
    pub fn add(&mut self, m: &PlanningMetrics) {
        self.n += 1;
        for i in 0..3 {
            if m.l2_m[i].is_finite() {
                self.l2_sum[i] += fix(m.l2_m[i]);
                self.l2_n[i] += 1;
            }
        }
        if m.ade_m.is_finite() {
            self.ade_sum += fix(m.ade_m);
            self.ade_n += 1;
        }
        self.collisions += u64::from(m.collision);
        self.off_route += u64::from(m.off_route);
        self.gt_on_route += u64::from(!m.gt_off_route);
        self.off_route_gt_ok += u64::from(m.off_route && !m.gt_off_route);
        self.red_light += u64::from(m.red_light);
        self.gt_no_red_light += u64::from(!m.gt_red_light);
        self.red_light_gt_ok += u64::from(m.red_light && !m.gt_red_light);
        let c = [m.accel, m.jerk, m.lat_accel];
        if c.iter().all(|v| v.is_finite()) {
            for (s, v) in self.comfort_sum.iter_mut().zip(c) {
                *s += fix(v);
            }
            self.comfort_n += 1;
        }
    }

    /// Adds another shard's sums.
    pub fn merge(&mut self, o: &Self) {
        self.n += o.n;
        for i in 0..3 {
            self.l2_sum[i] += o.l2_sum[i];
            self.l2_n[i] += o.l2_n[i];
            self.comfort_sum[i] += o.comfort_sum[i];
        }
        self.ade_sum += o.ade_sum;
        self.ade_n += o.ade_n;
        self.comfort_n += o.comfort_n;
        self.collisions += o.collisions;
        self.off_route += o.off_route;
        self.off_route_gt_ok += o.off_route_gt_ok;
        self.gt_on_route += o.gt_on_route;
        self.red_light += o.red_light;
        self.red_light_gt_ok += o.red_light_gt_ok;
        self.gt_no_red_light += o.gt_no_red_light;
    }
}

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
    /// The top-scoring network plan, unrefined.
    pub vanilla_il: ExactPlanning,
    /// The refined plan.
    pub opgp: ExactPlanning,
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

    /// Adds one scene: its stage-1 output (sample `b` of `out`) and its refined plan.
    pub fn add_scene(
        &mut self,
        sample: &Sample,
        out: &Stage1Output,
        b: usize,
        refined: &RefinedPlan,
        cfg: &EvalConfig,
    ) -> Result<(), EvalError> {
        let il = out.top_plan(b);
        let truth = SceneTruth::of(sample, cfg)?;
        let (m_il, m_op) = (truth.metrics(il), truth.metrics(&refined.plan));
        self.scenes += 1;
        self.vanilla_il.add(&m_il);
        self.opgp.add(&m_op);
        self.occupancy.add(sample, out.occupancy_of(b), cfg.mask_ego_occupancy);
        match refined.termination {
            Termination::Converged => self.refine.converged += 1,
            Termination::MaxIterations => self.refine.max_iterations += 1,
            Termination::NonFiniteInput => self.refine.rejected += 1,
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
        Ok(())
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
        self.occupancy.merge(&o.occupancy);
        self.refine.converged += o.refine.converged;
        self.refine.max_iterations += o.refine.max_iterations;
        self.refine.rejected += o.refine.rejected;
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

/// What Table I scores a plan against in one scene (built once, used for both methods).
pub struct SceneTruth {
    route: Vec<[f32; 2]>,
    gt: Plan,
    gt_valid: [bool; N_STEPS],
    grid: Vec<f32>,
    size: [f32; 2],
    red_light_station_m: Option<f32>,
    min_cells: usize,
}

impl SceneTruth {
    /// The scene's route, logged future, collision grid and collision box (SDC size plus the
    /// configured margins).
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
        let size = ego_size(sample);
        Ok(Self {
            route,
            gt,
            gt_valid,
            grid: collision_grid(sample),
            size: [size[0] + cfg.collision_margin_m[0], size[1] + cfg.collision_margin_m[1]],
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
            gt_occupancy: Some(GtOccupancy { grid: &self.grid, min_cells: self.min_cells }),
            gt_boxes: None,
        })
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
