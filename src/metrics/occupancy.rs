//! Waymo's official occupancy-flow metrics, as mergeable accumulators.
//!
//! Rules (`WOMD-AND-METRICS.md` §3.3-3.4, `occupancy_flow_metrics.py` @ 62b97ad):
//! - **PR-AUC**: Keras `AUC(num_thresholds=100, curve='PR', summation_method='interpolation')`.
//!   Truth is binarised (≠ 0), predictions clipped to [0, 1] and bucketed as
//!   max(ceil(p·99) − 1, 0) in f32. We keep the bucket counts ([`PrAuc`]), so partial results
//!   of shards add up to exactly the single-run counts.
//! - **Soft IoU**: I = mean(t·p), IoU = I / (mean(t) + mean(p) − I), 0 when the denominator
//!   is 0; the truth is used as given (soft). Sums are kept in 2⁻⁴⁰ fixed point ([`SoftIou`]),
//!   so merging is exact and order independent.
//! - **Flow EPE**: mean ‖true − pred‖₂ over cells whose true flow is non-zero.
//! - **Flow-warped occupancy**: the flow-origin occupancy bilinearly sampled at
//!   (col + pred dx, row + pred dy) (zero outside), times clip(pred_obs + pred_occ, 0, 1),
//!   scored against clip(true_obs + true_occ, 0, 1) with AUC and soft IoU.
//! - **Which waypoints count**: observed metrics where the pooled true observed grid is
//!   non-empty, occluded likewise, flow metrics where (observed non-empty at k and k − 1) or
//!   (occluded non-empty at k and k − 1), k − 1 = −1 counting as non-empty. Reported values
//!   are means over counted waypoints (0 if none).
//!
//! Pooling: each waypoint's accumulator pools every grid added to it, like one official call
//! on a batch holding all of them. `opgp eval --shard` merges shard accumulators with
//! [`OccupancyAccumulator::merge`].

use serde::{Deserialize, Serialize};

/// Keras' number of thresholds.
pub const NUM_THRESHOLDS: usize = 100;

/// Keras bucket of a prediction: max(ceil(clip(p)·99) − 1, 0), computed in f32.
#[inline]
pub fn bucket(p: f32) -> usize {
    let p = if p.is_nan() { 0.0 } else { p.clamp(0.0, 1.0) };
    let b = (p * (NUM_THRESHOLDS - 1) as f32).ceil() as i64 - 1;
    b.max(0) as usize
}

/// Bucketed confusion counts behind the interpolated PR-AUC.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PrAuc {
    /// Positives per bucket.
    pub pos: Vec<u64>,
    /// Negatives per bucket.
    pub neg: Vec<u64>,
}

impl Default for PrAuc {
    fn default() -> Self {
        Self { pos: vec![0; NUM_THRESHOLDS], neg: vec![0; NUM_THRESHOLDS] }
    }
}

impl PrAuc {
    /// Adds one (truth, prediction) pair.
    #[inline]
    pub fn add_one(&mut self, truth: f32, pred: f32) {
        let b = bucket(pred);
        if truth != 0.0 {
            self.pos[b] += 1;
        } else {
            self.neg[b] += 1;
        }
    }

    /// Adds paired slices (the shorter length wins).
    pub fn add(&mut self, truth: &[f32], pred: &[f32]) {
        for (&t, &p) in truth.iter().zip(pred) {
            self.add_one(t, p);
        }
    }

    /// Adds another accumulator's counts.
    pub fn merge(&mut self, other: &Self) {
        for (a, b) in self.pos.iter_mut().zip(&other.pos) {
            *a += b;
        }
        for (a, b) in self.neg.iter_mut().zip(&other.neg) {
            *a += b;
        }
    }

    /// Number of positives.
    pub fn positives(&self) -> u64 {
        self.pos.iter().sum()
    }

    /// The interpolated PR-AUC (Keras `interpolate_pr_auc`).
    pub fn value(&self) -> f64 {
        let n = NUM_THRESHOLDS;
        // TP[i] / FP[i]: counts with bucket >= i; the top threshold (1 + 1e-7) counts nothing.
        let mut tp = vec![0f64; n + 1];
        let mut fp = vec![0f64; n + 1];
        for i in (0..n).rev() {
            tp[i] = tp[i + 1] + self.pos[i] as f64;
            fp[i] = fp[i + 1] + self.neg[i] as f64;
        }
        tp[n - 1] = 0.0;
        fp[n - 1] = 0.0;
        let npos = self.positives() as f64;
        if npos == 0.0 {
            return 0.0;
        }
        let mut auc = 0.0;
        for i in 0..n - 1 {
            let dtp = tp[i] - tp[i + 1];
            let p0 = tp[i] + fp[i];
            let p1 = tp[i + 1] + fp[i + 1];
            let dp = p0 - p1;
            let slope = if dp > 0.0 { dtp / dp } else { 0.0 };
            let intercept = tp[i + 1] - slope * p1;
            let ratio = if p0 > 0.0 && p1 > 0.0 { p0 / p1 } else { 1.0 };
            // TP[i+1] + FN[i+1] = all positives.
            auc += slope * (dtp + intercept * ratio.ln()) / npos;
        }
        auc
    }
}

/// Fixed-point scale of [`SoftIou`] and [`FlowEpe`] sums (2⁴⁰).
const FIX: f64 = (1u64 << 40) as f64;

#[inline]
fn fix(v: f64) -> i128 {
    (v * FIX).round() as i128
}

/// Sums behind the soft IoU, in exact fixed point.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SoftIou {
    /// Σ t·p · 2⁴⁰.
    pub tp: i128,
    /// Σ t · 2⁴⁰.
    pub t: i128,
    /// Σ p · 2⁴⁰.
    pub p: i128,
}

impl SoftIou {
    /// Adds one pair.
    #[inline]
    pub fn add_one(&mut self, truth: f32, pred: f32) {
        let (t, p) = (f64::from(truth), f64::from(pred));
        self.tp += fix(t * p);
        self.t += fix(t);
        self.p += fix(p);
    }

    /// Adds paired slices.
    pub fn add(&mut self, truth: &[f32], pred: &[f32]) {
        for (&t, &p) in truth.iter().zip(pred) {
            self.add_one(t, p);
        }
    }

    /// Adds another accumulator.
    pub fn merge(&mut self, o: &Self) {
        self.tp += o.tp;
        self.t += o.t;
        self.p += o.p;
    }

    /// I / (T + P − I), 0 when the denominator is 0 (the cell count cancels out of the means).
    pub fn value(&self) -> f64 {
        let d = self.t + self.p - self.tp;
        if d == 0 { 0.0 } else { self.tp as f64 / d as f64 }
    }
}

/// Sums behind the flow end-point error.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FlowEpe {
    /// Σ ‖true − pred‖ · 2⁴⁰ over masked cells.
    pub sum: i128,
    /// Masked cells (true flow non-zero).
    pub count: u64,
}

impl FlowEpe {
    /// Adds `[H·W][2]` flows.
    pub fn add(&mut self, truth: &[f32], pred: &[f32]) {
        for (t, p) in truth.chunks_exact(2).zip(pred.chunks_exact(2)) {
            if t[0] != 0.0 || t[1] != 0.0 {
                let dx = f64::from(t[0]) - f64::from(p[0]);
                let dy = f64::from(t[1]) - f64::from(p[1]);
                self.sum += fix(dx.hypot(dy));
                self.count += 1;
            }
        }
    }

    /// Adds another accumulator.
    pub fn merge(&mut self, o: &Self) {
        self.sum += o.sum;
        self.count += o.count;
    }

    /// Mean EPE, 0 when no cell has true flow.
    pub fn value(&self) -> f64 {
        if self.count == 0 { 0.0 } else { self.sum as f64 / FIX / self.count as f64 }
    }
}

/// Bilinear sample of `origin` ([H][W]) at (col + dx, row + dy) for every cell, zero outside,
/// reproducing `tensorflow_graphics` `sample` + `tfa.image.interpolate_bilinear` on the
/// twice zero-padded origin (floor clamped to [0, size − 2], weights clamped to [0, 1]).
pub fn flow_warp(origin: &[f32], flow: &[f32], h: usize, w: usize) -> Vec<f32> {
    (0..h * w)
        .map(|i| {
            // Missing flow (a short slice) counts as zero motion.
            let d = [
                flow.get(2 * i).copied().unwrap_or(0.0),
                flow.get(2 * i + 1).copied().unwrap_or(0.0),
            ];
            flow_warp_at(origin, h, w, i / w, i % w, d)
        })
        .collect()
}

/// [`flow_warp`] at one cell (`row`, `col`) with flow `d` = (dx, dy) in cells.
pub fn flow_warp_at(
    origin: &[f32],
    h: usize,
    w: usize,
    row: usize,
    col: usize,
    d: [f32; 2],
) -> f32 {
    let (ph, pw) = (h + 4, w + 4);
    let at = |r: usize, c: usize| -> f32 {
        if r < 2 || c < 2 || r >= h + 2 || c >= w + 2 {
            0.0
        } else {
            origin.get((r - 2) * w + (c - 2)).copied().unwrap_or(0.0)
        }
    };
    let qx = col as f32 + d[0] + 2.0;
    let qy = row as f32 + d[1] + 2.0;
    let fx = qx.floor().clamp(0.0, (pw - 2) as f32);
    let fy = qy.floor().clamp(0.0, (ph - 2) as f32);
    let ax = (qx - fx).clamp(0.0, 1.0);
    let ay = (qy - fy).clamp(0.0, 1.0);
    let (x0, y0) = (fx as usize, fy as usize);
    let top = at(y0, x0) + ax * (at(y0, x0 + 1) - at(y0, x0));
    let bot = at(y0 + 1, x0) + ax * (at(y0 + 1, x0 + 1) - at(y0 + 1, x0));
    top + ay * (bot - top)
}

/// One waypoint's grids (`[H][W]` occupancy, `[H][W][2]` flow). For predictions
/// `flow_origin` is ignored.
#[derive(Clone, Copy, Debug)]
pub struct WaypointGrids<'a> {
    /// Observed occupancy.
    pub observed: &'a [f32],
    /// Occluded occupancy.
    pub occluded: &'a [f32],
    /// Backward flow (dx, dy), cells.
    pub flow: &'a [f32],
    /// Occupancy at the waypoint's start (truth only), for the flow-warped metrics.
    pub flow_origin: &'a [f32],
}

/// Accumulators of one waypoint.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct WaypointAccumulator {
    /// Observed occupancy PR-AUC.
    pub observed_auc: PrAuc,
    /// Observed soft IoU.
    pub observed_iou: SoftIou,
    /// Occluded PR-AUC.
    pub occluded_auc: PrAuc,
    /// Occluded soft IoU.
    pub occluded_iou: SoftIou,
    /// Flow EPE.
    pub epe: FlowEpe,
    /// Flow-warped occupancy PR-AUC.
    pub warped_auc: PrAuc,
    /// Flow-warped occupancy soft IoU.
    pub warped_iou: SoftIou,
    /// Some true observed cell was non-zero.
    pub observed_nonempty: bool,
    /// Some true occluded cell was non-zero.
    pub occluded_nonempty: bool,
}

impl WaypointAccumulator {
    /// Adds occupancy only (no flow metrics).
    pub fn add_occupancy(
        &mut self,
        true_obs: &[f32],
        true_occ: &[f32],
        pred_obs: &[f32],
        pred_occ: &[f32],
    ) {
        self.observed_auc.add(true_obs, pred_obs);
        self.observed_iou.add(true_obs, pred_obs);
        self.occluded_auc.add(true_occ, pred_occ);
        self.occluded_iou.add(true_occ, pred_occ);
        self.observed_nonempty |= true_obs.iter().any(|&v| v > 0.0);
        self.occluded_nonempty |= true_occ.iter().any(|&v| v > 0.0);
    }

    /// Adds one scene's grids at this waypoint.
    pub fn add(&mut self, truth: &WaypointGrids, pred: &WaypointGrids, h: usize, w: usize) {
        self.add_occupancy(truth.observed, truth.occluded, pred.observed, pred.occluded);
        self.epe.add(truth.flow, pred.flow);
        let warped = flow_warp(truth.flow_origin, pred.flow, h, w);
        let cells = truth
            .observed
            .iter()
            .zip(truth.occluded)
            .zip(pred.observed.iter().zip(pred.occluded))
            .zip(&warped);
        for (((to, tc), (po, pc)), wv) in cells {
            let t_all = (to + tc).clamp(0.0, 1.0);
            let p_all = (po + pc).clamp(0.0, 1.0) * wv;
            self.warped_auc.add_one(t_all, p_all);
            self.warped_iou.add_one(t_all, p_all);
        }
    }

    /// Adds another accumulator of the same waypoint.
    pub fn merge(&mut self, o: &Self) {
        self.observed_auc.merge(&o.observed_auc);
        self.observed_iou.merge(&o.observed_iou);
        self.occluded_auc.merge(&o.occluded_auc);
        self.occluded_iou.merge(&o.occluded_iou);
        self.epe.merge(&o.epe);
        self.warped_auc.merge(&o.warped_auc);
        self.warped_iou.merge(&o.warped_iou);
        self.observed_nonempty |= o.observed_nonempty;
        self.occluded_nonempty |= o.occluded_nonempty;
    }
}

/// Final metrics (names as the official `OccupancyFlowMetrics` fields).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OccupancyMetrics {
    /// Mean observed PR-AUC over counted waypoints.
    pub observed_auc: f64,
    /// Mean observed soft IoU.
    pub observed_iou: f64,
    /// Mean occluded PR-AUC.
    pub occluded_auc: f64,
    /// Mean occluded soft IoU.
    pub occluded_iou: f64,
    /// Mean flow EPE.
    pub flow_epe: f64,
    /// Mean flow-warped occupancy PR-AUC.
    pub flow_warped_occupancy_auc: f64,
    /// Mean flow-warped occupancy soft IoU.
    pub flow_warped_occupancy_iou: f64,
    /// Waypoints with observed occupancy.
    pub num_waypoints_with_observed_occupancy: usize,
    /// Waypoints with occluded occupancy.
    pub num_waypoints_with_occluded_occupancy: usize,
    /// Waypoints counted for flow.
    pub num_waypoints_with_flow: usize,
}

/// Per-waypoint accumulators of one agent class.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct OccupancyAccumulator {
    /// One per waypoint.
    pub waypoints: Vec<WaypointAccumulator>,
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
}

impl OccupancyAccumulator {
    /// Empty accumulators for `num_waypoints`.
    pub fn new(num_waypoints: usize) -> Self {
        Self { waypoints: vec![WaypointAccumulator::default(); num_waypoints] }
    }

    /// Adds one scene: `truth[k]`, `pred[k]` for every waypoint k.
    pub fn add(&mut self, truth: &[WaypointGrids], pred: &[WaypointGrids], h: usize, w: usize) {
        for ((acc, t), p) in self.waypoints.iter_mut().zip(truth).zip(pred) {
            acc.add(t, p, h, w);
        }
    }

    /// Adds another shard's accumulator (same waypoint count): the result equals one run over
    /// both shards' scenes.
    pub fn merge(&mut self, o: &Self) {
        if self.waypoints.len() < o.waypoints.len() {
            self.waypoints.resize(o.waypoints.len(), WaypointAccumulator::default());
        }
        for (a, b) in self.waypoints.iter_mut().zip(&o.waypoints) {
            a.merge(b);
        }
    }

    /// The official rule for which waypoints count, then means.
    pub fn finish(&self) -> OccupancyMetrics {
        let (mut oa, mut oi, mut ca, mut ci, mut e, mut wa, mut wi) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for (k, w) in self.waypoints.iter().enumerate() {
            if w.observed_nonempty {
                oa.push(w.observed_auc.value());
                oi.push(w.observed_iou.value());
            }
            if w.occluded_nonempty {
                ca.push(w.occluded_auc.value());
                ci.push(w.occluded_iou.value());
            }
            let (prev_obs, prev_occ) = match k {
                0 => (true, true),
                _ => (
                    self.waypoints[k - 1].observed_nonempty,
                    self.waypoints[k - 1].occluded_nonempty,
                ),
            };
            if (w.observed_nonempty && prev_obs) || (w.occluded_nonempty && prev_occ) {
                e.push(w.epe.value());
                wa.push(w.warped_auc.value());
                wi.push(w.warped_iou.value());
            }
        }
        OccupancyMetrics {
            observed_auc: mean(&oa),
            observed_iou: mean(&oi),
            occluded_auc: mean(&ca),
            occluded_iou: mean(&ci),
            flow_epe: mean(&e),
            flow_warped_occupancy_auc: mean(&wa),
            flow_warped_occupancy_iou: mean(&wi),
            num_waypoints_with_observed_occupancy: oa.len(),
            num_waypoints_with_occluded_occupancy: ca.len(),
            num_waypoints_with_flow: e.len(),
        }
    }
}
