//! The score-context head (`plan.score_context = true`, not in the paper): re-scores each
//! mode from what the plain score head cannot see, the mode's own plan against the scene.
//!
//! The plain score MLP reads only the mode query's features. On the dev split that leaves the
//! ranking near chance (score cross-entropy 1.45 against ln 6 = 1.79) although the head's
//! best mode is within 2 m at 5 s. This head adds, per mode ([`score_features`]):
//! - the query features and the plain score logit (and its log-softmax over modes);
//! - the plan's shape: positions at 1…5 s, headings, distance covered each second, and the
//!   ego's current speed;
//! - the ego's own recent past and what it follows: its speed at every history step (so its
//!   current acceleration), and the centre-to-centre gap to and closing speed of the nearest
//!   agent ahead in its lane corridor at the current step (the cue an IDM driver brakes on);
//! - the plan against the route: at 1…5 s the distance to each route lane's centre line and
//!   to the nearest stop point of a red signal (WOMD states 1, 4, 7: arrow stop, stop,
//!   flashing stop) on the route lanes, so a mode that runs a red light can be told from
//!   one that stops at it;
//! - the plan against the predicted occupancy: every 0.5 s the vehicle, pedestrian and
//!   cyclist probability under the plan (max over a 5 × 5-cell, 3 m window, the frame of the
//!   next full second), the signal a mode that drives into predicted traffic is unlikely.
//!
//! Plans and occupancy enter detached: the ranking must not move the plans or the occupancy.
//! The head can be trained alone on a trained network (`train.trainable = "score_context"`
//! with `opgp train --init RUN`), which costs a forward pass per sample and a backward pass
//! through this MLP only.
//!
//! Measured on the dev split (`docs/EVALUATION.md`). On the previous bundled model, without
//! the ego and leader features and trained on samples from every anchor step, it ranked no
//! better than the plain scores (Vanilla-IL 6.44 m at 5 s against 6.20 m). The plain score
//! head of today's bundled model is close to a scene-family classifier: in every parking
//! scene it picks the same braking mode (the min-FDE one in 1.8 % of them, 10.4 m at 5 s),
//! on every straight road the same cruising one, whatever the ego and its leader are doing.
//! With the ego's speeds and its leader as features, trained alone for 3 epochs on the
//! current step of 9,000 fresh scenes (the step the evaluation plans from; later anchor steps
//! show what happened after the scripted events, a different prior), it lowers Vanilla-IL's
//! error at 5 s from 5.22 to 3.55 m and raises top-1 = min-FDE from 36.8 to 50.9 %
//! (`assets/models/small-ranked`, its README).

use burn::module::Module;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{Dropout, DropoutConfig, Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{elu, log_softmax, sigmoid};
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::batching::{POSITION_SCALE, SPEED_SCALE};
use super::config::OpgpConfig;

/// Seconds of the plan the features look at (1…5 s).
const SECONDS: usize = 5;
/// Occupancy samples per second of plan (every 0.5 s).
const OCCUPANCY_SAMPLES_PER_SECOND: usize = 2;
/// Observed occupancy classes read under the plan: vehicle, pedestrian, cyclist.
const OBSERVED_CLASSES: usize = 3;
/// Side of the max-pooling window over the occupancy, cells (5 / 1.6 ≈ 3 m: a car's width
/// plus a margin, so a plan that grazes a predicted vehicle reads it).
const FOOTPRINT_CELLS: usize = 5;
/// Route-lane feature holding the signal state at the anchor step (`features::vectors`).
const SIGNAL_STATE_FEATURE: usize = 13;
/// Route-lane feature: 1 where a signal's stop point is within `stop_point_radius_m`.
const STOP_POINT_FEATURE: usize = 14;
/// WOMD signal states that stop traffic: arrow stop, stop, flashing stop.
const RED_SIGNAL_STATES: [f32; 3] = [1.0, 4.0, 7.0];
/// Route distances are clamped here, metres (a mode 20 m off every lane is off, however far).
const MAX_ROUTE_DISTANCE_M: f32 = 20.0;
/// Half-width of the corridor ahead of the ego in which an agent counts as its leader,
/// metres (half a 3.7 m lane plus a margin for the leader's offset in it).
const LEADER_CORRIDOR_HALF_WIDTH_M: f32 = 2.0;
/// Leader gaps are clamped here, metres (beyond it a leader does not slow an IDM driver
/// within 5 s at urban speeds); no leader reads as this gap.
const MAX_LEADER_GAP_M: f32 = 60.0;

/// Number of features per mode besides the query's `d_model`.
pub fn extra_features(route_lanes: usize, history_steps: usize) -> usize {
    2 // score logit, its log-softmax
        + history_steps // ego speed at each history step
        + 2 // leader gap, closing speed
        + 2 * SECONDS // positions
        + SECONDS // headings
        + SECONDS // distance covered each second
        + 1 // current speed
        + route_lanes * SECONDS
        + SECONDS // red stop points
        + OBSERVED_CLASSES * SECONDS * OCCUPANCY_SAMPLES_PER_SECOND
}

/// The BEV grid geometry the occupancy is read on (`shared/DESIGN.md`: row = sdc_row −
/// x·ppm, col = sdc_col − y·ppm in the ego frame, x forward, y left).
#[derive(Debug, Clone, Copy)]
pub struct GridGeometry {
    /// Cells per metre.
    pub pixels_per_meter: f32,
    /// Row of the SDC.
    pub sdc_row: f32,
    /// Column of the SDC.
    pub sdc_col: f32,
}

/// What [`score_features`] reads besides the plan head's own tensors.
pub struct ScoreContextInput<'a> {
    /// Query features `[B, K, d]`.
    pub query: Tensor<3>,
    /// The plain score logits `[B, K]`.
    pub scores: Tensor<2>,
    /// Plans `[B, K, S, 3]` (x, y, heading), ego frame, metres.
    pub plans: Tensor<4>,
    /// `[B, 5]` current (x, y, heading, vx, vy).
    pub ego_state: Tensor<2>,
    /// Agent histories `[B, A, T, F_agent]` (network units; agent 0 is the ego; features
    /// x, y, vx, vy first, as `model::batching` writes them).
    pub agents: &'a Tensor<4>,
    /// `[B, A, T]`, 1 = valid step.
    pub agents_mask: &'a Tensor<3>,
    /// Route lanes `[B, L, P, F]` (network units: positions × `POSITION_SCALE`).
    pub lanes: &'a Tensor<4>,
    /// `[B, L, P]`, 1 = valid point.
    pub lanes_mask: &'a Tensor<3>,
    /// Occupancy logits `[B, 4, 5, H, W]`.
    pub occupancy: &'a Tensor<5>,
    /// Steps per second of plan (10 at dt = 0.1 s).
    pub steps_per_second: usize,
}

/// The per-mode features `[B, K, d + extra_features(L, T)]` (module docs).
pub fn score_features(x: ScoreContextInput<'_>, grid: GridGeometry, pool: &MaxPool2d) -> Tensor<3> {
    let [b, k, s, _] = x.plans.dims();
    let device = x.plans.device();
    let plans = x.plans.detach();
    let sps = x.steps_per_second;
    // Positions and headings at 1…5 s: steps sps−1, 2·sps−1, …
    let seconds = (1..=SECONDS).map(|t| (t * sps - 1).min(s - 1));
    let at_seconds = plans.clone().select(2, index_tensor(seconds, &device)); // [B, K, 5, 3]
    let xy = at_seconds.clone().narrow(3, 0, 2); // [B, K, 5, 2]
    let heading = at_seconds.narrow(3, 2, 1).reshape([b, k, SECONDS]);
    let v = x.ego_state.clone().narrow(1, 3, 2).square().sum_dim(1).sqrt(); // [B, 1]
    let start = Tensor::<4>::zeros([b, k, 1, 2], &device);
    let previous = Tensor::cat(vec![start, xy.clone().narrow(2, 0, SECONDS - 1)], 2);
    let covered = (xy.clone() - previous).square().sum_dim(3).sqrt().reshape([b, k, SECONDS]);

    // Distance from the plan at 1…5 s to each route lane's centre line (valid points only).
    let [_, l, p, _] = x.lanes.dims();
    let lane_xy =
        x.lanes.clone().narrow(3, 0, 2).div_scalar(POSITION_SCALE).reshape([b, 1, l * p, 2]);
    let invalid = (x.lanes_mask.clone().neg() + 1.0).mul_scalar(1e6).reshape([b, 1, l * p]);
    let q = xy.clone().reshape([b, k * SECONDS, 1, 2]);
    let d2 = (q - lane_xy).square().sum_dim(3).reshape([b, k * SECONDS, l * p]);
    let code = |f: usize| x.lanes.clone().narrow(3, f, 1).reshape([b, l * p]);
    let signal = code(SIGNAL_STATE_FEATURE);
    let red = RED_SIGNAL_STATES
        .iter()
        .map(|&c| signal.clone().equal_elem(c).float())
        .reduce(|a, b| a + b)
        .expect("at least one red state")
        * code(STOP_POINT_FEATURE).equal_elem(1.0).float()
        * x.lanes_mask.clone().reshape([b, l * p]);
    let not_red = (red.neg() + 1.0).mul_scalar(1e6).reshape([b, 1, l * p]);
    let red_stop = (d2.clone() + not_red)
        .min_dim(2)
        .sqrt()
        .clamp_max(MAX_ROUTE_DISTANCE_M)
        .reshape([b, k, SECONDS])
        .div_scalar(MAX_ROUTE_DISTANCE_M);
    let route = (d2 + invalid)
        .reshape([b, k * SECONDS, l, p])
        .min_dim(3)
        .sqrt()
        .clamp_max(MAX_ROUTE_DISTANCE_M)
        .reshape([b, k, SECONDS * l])
        .div_scalar(MAX_ROUTE_DISTANCE_M);

    let occupancy = occupancy_under_plan(&plans, x.occupancy, grid, pool, sps);
    let (ego_speeds, leader) = ego_and_leader(x.agents, x.agents_mask);
    let t = ego_speeds.dims()[1];

    let scores = x.scores.reshape([b, k, 1]);
    let relative = log_softmax(scores.clone(), 1);
    Tensor::cat(
        vec![
            x.query,
            scores,
            relative,
            xy.reshape([b, k, 2 * SECONDS]).mul_scalar(POSITION_SCALE),
            heading,
            covered.mul_scalar(SPEED_SCALE),
            v.mul_scalar(SPEED_SCALE).reshape([b, 1, 1]).expand([b, k, 1]),
            ego_speeds.reshape([b, 1, t]).expand([b, k, t]),
            leader.reshape([b, 1, 2]).expand([b, k, 2]),
            route,
            red_stop,
            occupancy,
        ],
        2,
    )
}

/// The ego's speed at every history step `[B, T]` (network units, 0 where invalid) and its
/// leader at the current step `[B, 2]`: the gap from the ego's centre to the nearest valid
/// agent centre ahead (x > 0, |y| ≤ [`LEADER_CORRIDOR_HALF_WIDTH_M`] in the ego frame) over
/// [`MAX_LEADER_GAP_M`], clamped to 1 (also: no leader), and its closing speed (ego speed
/// minus the leader's speed along x, network units; 0 without a leader).
pub fn ego_and_leader(agents: &Tensor<4>, agents_mask: &Tensor<3>) -> (Tensor<2>, Tensor<2>) {
    let [b, a, t, f] = agents.dims();
    let agents = agents.clone().detach();
    let ego = agents.clone().narrow(1, 0, 1).narrow(3, 2, 2); // [B, 1, T, 2]
    let ego_mask = agents_mask.clone().narrow(1, 0, 1).reshape([b, t]);
    let ego_speeds = ego.square().sum_dim(3).sqrt().reshape([b, t]) * ego_mask;
    let now = agents.narrow(2, t - 1, 1).reshape([b, a, f]);
    let valid = agents_mask.clone().narrow(2, t - 1, 1).reshape([b, a]);
    let x = now.clone().narrow(2, 0, 1).reshape([b, a]).div_scalar(POSITION_SCALE);
    let y = now.clone().narrow(2, 1, 1).reshape([b, a]).div_scalar(POSITION_SCALE);
    let vx = now.narrow(2, 2, 1).reshape([b, a]);
    // Agent 0 is the ego itself: never its own leader.
    let not_ego = Tensor::<2>::ones([b, a], &x.device()).slice_fill([0..b, 0..1], 0.0);
    let ahead = x.clone().greater_elem(0.0).float()
        * y.abs().lower_equal_elem(LEADER_CORRIDOR_HALF_WIDTH_M).float()
        * valid
        * not_ego;
    let gap = x.clamp_max(MAX_LEADER_GAP_M) * ahead.clone()
        + (ahead.clone().neg() + 1.0).mul_scalar(MAX_LEADER_GAP_M);
    let nearest = gap.clone().argmin(1); // [B, 1]
    let found = ahead.gather(1, nearest.clone());
    let gap = gap.gather(1, nearest.clone()).div_scalar(MAX_LEADER_GAP_M);
    let ego_vx = ego_speeds.clone().narrow(1, t - 1, 1);
    let closing = (ego_vx - vx.gather(1, nearest)) * found;
    (ego_speeds, Tensor::cat(vec![gap, closing], 1))
}

/// A 1-D index tensor of `indices` (for `select`).
fn index_tensor(indices: impl Iterator<Item = usize>, device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = indices.map(|i| i as i64).collect();
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

/// The max-pooled vehicle, pedestrian and cyclist probabilities under the plan every
/// 0.5 s (0 off the grid), `[B, K, 3 · 10]`, from occupancy logits `[B, 4, 5, H, W]`.
fn occupancy_under_plan(
    plans: &Tensor<4>,
    occupancy: &Tensor<5>,
    grid: GridGeometry,
    pool: &MaxPool2d,
    steps_per_second: usize,
) -> Tensor<3> {
    let [b, k, s, _] = plans.dims();
    let [_, _, frames, h, w] = occupancy.dims();
    let device = plans.device();
    let n = SECONDS * OCCUPANCY_SAMPLES_PER_SECOND;
    let every = steps_per_second / OCCUPANCY_SAMPLES_PER_SECOND;
    let steps = (1..=n).map(|i| (i * every - 1).min(s - 1));
    let xy = plans.clone().select(2, index_tensor(steps, &device)).narrow(3, 0, 2); // [B, K, n, 2]
    let row = (xy.clone().narrow(3, 0, 1).mul_scalar(-grid.pixels_per_meter) + grid.sdc_row + 0.5)
        .floor()
        .reshape([b, k, n]);
    let col = (xy.narrow(3, 1, 1).mul_scalar(-grid.pixels_per_meter) + grid.sdc_col + 0.5)
        .floor()
        .reshape([b, k, n]);
    let inside = row
        .clone()
        .greater_equal_elem(0.0)
        .float()
        .mul(row.clone().lower_elem(h as f32).float())
        .mul(col.clone().greater_equal_elem(0.0).float())
        .mul(col.clone().lower_elem(w as f32).float());
    let cell = (row.clamp(0.0, (h - 1) as f32).mul_scalar(w as f32)
        + col.clamp(0.0, (w - 1) as f32))
    .int(); // [B, K, n]
    let probs = sigmoid(occupancy.clone().detach().narrow(1, 0, OBSERVED_CLASSES)).reshape([
        b,
        OBSERVED_CLASSES * frames,
        h,
        w,
    ]);
    let pooled = pool.forward(probs).reshape([b, OBSERVED_CLASSES, frames, h * w]);
    // Sample i at (i+1)·0.5 s reads the frame of the next full second: [B, 3, n, H·W], then
    // the cell under the plan.
    let frame_of = (1..=n).map(|i| (i.div_ceil(OCCUPANCY_SAMPLES_PER_SECOND) - 1).min(frames - 1));
    let maps = pooled.select(2, index_tensor(frame_of, &device)); // [B, 3, n, H·W]
    let cells = cell.swap_dims(1, 2).reshape([b, 1, n, k]).expand([b, OBSERVED_CLASSES, n, k]);
    let under = maps.gather(3, cells); // [B, 3, n, K]
    let inside = inside.swap_dims(1, 2).reshape([b, 1, n, k]);
    (under * inside).permute([0, 3, 1, 2]).reshape([b, k, OBSERVED_CLASSES * n])
}

/// The score-context MLP, a residual on the plain score: logit = plain logit + MLP(features)
/// (features → ELU → ELU → 1, per mode). The last layer starts at zero, so a fresh head
/// ranks exactly as the plain one and training only moves it where the context says more.
#[derive(Module, Debug)]
pub struct ScoreContext {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
    dropout: Dropout,
    pool: MaxPool2d,
    pixels_per_meter: f32,
    sdc_row: f32,
    sdc_col: f32,
}

impl ScoreContext {
    /// A freshly initialised head for `cfg` (width `plan.head_hidden`).
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Self {
        let (d, hidden) = (cfg.vector.d_model, cfg.plan.head_hidden);
        let n = d + extra_features(cfg.input.route_lanes, cfg.input.history_steps);
        Self {
            fc1: LinearConfig::new(n, hidden).init(device),
            fc2: LinearConfig::new(hidden, hidden).init(device),
            fc3: LinearConfig::new(hidden, 1).with_initializer(Initializer::Zeros).init(device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            pool: MaxPool2dConfig::new([FOOTPRINT_CELLS, FOOTPRINT_CELLS])
                .with_strides([1, 1])
                .with_padding(PaddingConfig2d::Same)
                .init(),
            pixels_per_meter: cfg.input.pixels_per_meter,
            sdc_row: cfg.input.sdc_row,
            sdc_col: cfg.input.sdc_col,
        }
    }

    /// The grid the occupancy is read on.
    pub fn grid(&self) -> GridGeometry {
        GridGeometry {
            pixels_per_meter: self.pixels_per_meter,
            sdc_row: self.sdc_row,
            sdc_col: self.sdc_col,
        }
    }

    /// Mode logits `[B, K]`.
    pub fn forward(&self, x: ScoreContextInput<'_>) -> Tensor<2> {
        let plain = x.scores.clone();
        let f = score_features(x, self.grid(), &self.pool);
        let [b, k, _] = f.dims();
        let h = self.dropout.forward(elu(self.fc1.forward(f), 1.0));
        let h = self.dropout.forward(elu(self.fc2.forward(h), 1.0));
        plain + self.fc3.forward(h).reshape([b, k])
    }
}
