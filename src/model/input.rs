//! The batch of network inputs ([`ModelInput`]) and training targets ([`ModelTargets`]),
//! their host-side flat twins ([`HostInput`], [`HostTargets`]) that the data loader fills and
//! that are checked against the config before they become tensors, and a seeded synthetic
//! batch for tests and benchmarks.
//!
//! Masks are f32 0/1 (1 = valid) so the loader writes one kind of buffer.

use burn::tensor::{Device, Tensor, TensorData};

use super::ModelError;
use super::config::OpgpConfig;
use crate::rng::SplitMix64;

/// Network inputs of a batch of B samples (ego frame: x forward, y left).
///
/// # Shapes
/// - `visual`: `[B, C_vis, H, W]` history occupancy (11 × 3 classes), road-graph planes
///   (+ history flow), H = W = `input.grid`
/// - `agents`: `[B, A, T, F_agent]`, A = 1 (ego, index 0) + neighbours, T = 11
/// - `agents_mask`: `[B, A, T]`
/// - `lanes`: `[B, L, P, F_lane]` (3 × 100 × 17), `lanes_mask`: `[B, L, P]`
/// - `crosswalks`: `[B, C, Q, F_cw]` (3 × 50 × 3), `crosswalks_mask`: `[B, C, Q]`
/// - `ego_state`: `[B, 5]` current (x, y, heading, vx, vy) of the ego
/// - `route`: `[B, R, 3]` (x, y, heading) of the reference route every `input.route_step_m`
///   from the SDC's own station, R = `input.route_points`; `route_offset`: `[B, 1]` the SDC's
///   signed lateral offset from it there, m (left positive). Read by `plan.frame = "route"`.
#[derive(Debug, Clone)]
pub struct ModelInput {
    /// `[B, C_vis, H, W]`
    pub visual: Tensor<4>,
    /// `[B, A, T, F_agent]`
    pub agents: Tensor<4>,
    /// `[B, A, T]`
    pub agents_mask: Tensor<3>,
    /// `[B, L, P, F_lane]`
    pub lanes: Tensor<4>,
    /// `[B, L, P]`
    pub lanes_mask: Tensor<3>,
    /// `[B, C, Q, F_cw]`
    pub crosswalks: Tensor<4>,
    /// `[B, C, Q]`
    pub crosswalks_mask: Tensor<3>,
    /// `[B, 5]`
    pub ego_state: Tensor<2>,
    /// `[B, R, 3]`
    pub route: Tensor<3>,
    /// `[B, 1]`
    pub route_offset: Tensor<2>,
}

/// Training targets of a batch.
///
/// # Shapes
/// - `occupancy`: `[B, K_cls, T_f, H, W]` in {0, 1} (vehicle, pedestrian, cyclist, occluded;
///   frames t = 1…5 s; H = W = `input.output_grid`)
/// - `ego_mask`: `[B, T_f, H, W]`, 1 on the ego's own cells
/// - `flow`: `[B, 2, T_f, H, W]` backward flow (dx, dy) in cells, optional
/// - `ego_future`: `[B, 50, 5]` (x, y, heading, vx, vy)
/// - `ego_future_valid`: `[B, 50]`, 1 where logged
#[derive(Debug, Clone)]
pub struct ModelTargets {
    /// `[B, K_cls, T_f, H, W]`
    pub occupancy: Tensor<5>,
    /// `[B, T_f, H, W]`
    pub ego_mask: Tensor<4>,
    /// `[B, 2, T_f, H, W]`
    pub flow: Option<Tensor<5>>,
    /// `[B, S, 5]`
    pub ego_future: Tensor<3>,
    /// `[B, S]`
    pub ego_future_valid: Tensor<2>,
}

/// Host-side inputs, row-major, same layouts as [`ModelInput`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HostInput {
    /// Batch size B.
    pub batch: usize,
    /// `[B, C_vis, H, W]`
    pub visual: Vec<f32>,
    /// `[B, A, T, F_agent]`
    pub agents: Vec<f32>,
    /// `[B, A, T]`
    pub agents_mask: Vec<f32>,
    /// `[B, L, P, F_lane]`
    pub lanes: Vec<f32>,
    /// `[B, L, P]`
    pub lanes_mask: Vec<f32>,
    /// `[B, C, Q, F_cw]`
    pub crosswalks: Vec<f32>,
    /// `[B, C, Q]`
    pub crosswalks_mask: Vec<f32>,
    /// `[B, 5]`
    pub ego_state: Vec<f32>,
    /// `[B, R, 3]`
    pub route: Vec<f32>,
    /// `[B]`
    pub route_offset: Vec<f32>,
}

/// Host-side targets, row-major, same layouts as [`ModelTargets`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HostTargets {
    /// Batch size B.
    pub batch: usize,
    /// `[B, K_cls, T_f, H, W]`
    pub occupancy: Vec<f32>,
    /// `[B, T_f, H, W]`
    pub ego_mask: Vec<f32>,
    /// `[B, 2, T_f, H, W]`, empty when there is no flow target
    pub flow: Vec<f32>,
    /// `[B, S, 5]`
    pub ego_future: Vec<f32>,
    /// `[B, S]`
    pub ego_future_valid: Vec<f32>,
}

/// Samples `range` of a flat batch buffer holding `batch` equal-sized samples (an empty
/// buffer, e.g. a missing flow target, stays empty).
fn part(v: &[f32], batch: usize, range: std::ops::Range<usize>) -> Vec<f32> {
    if v.is_empty() || batch == 0 {
        return Vec::new();
    }
    let per = v.len() / batch;
    v[range.start * per..range.end * per].to_vec()
}

impl HostInput {
    /// Samples `range` of the batch, as a batch of their own.
    pub fn slice(&self, range: std::ops::Range<usize>) -> HostInput {
        let b = self.batch;
        HostInput {
            batch: range.len(),
            visual: part(&self.visual, b, range.clone()),
            agents: part(&self.agents, b, range.clone()),
            agents_mask: part(&self.agents_mask, b, range.clone()),
            lanes: part(&self.lanes, b, range.clone()),
            lanes_mask: part(&self.lanes_mask, b, range.clone()),
            crosswalks: part(&self.crosswalks, b, range.clone()),
            crosswalks_mask: part(&self.crosswalks_mask, b, range.clone()),
            ego_state: part(&self.ego_state, b, range.clone()),
            route: part(&self.route, b, range.clone()),
            route_offset: part(&self.route_offset, b, range),
        }
    }
}

impl HostTargets {
    /// Samples `range` of the batch, as a batch of their own.
    pub fn slice(&self, range: std::ops::Range<usize>) -> HostTargets {
        let b = self.batch;
        HostTargets {
            batch: range.len(),
            occupancy: part(&self.occupancy, b, range.clone()),
            ego_mask: part(&self.ego_mask, b, range.clone()),
            flow: part(&self.flow, b, range.clone()),
            ego_future: part(&self.ego_future, b, range.clone()),
            ego_future_valid: part(&self.ego_future_valid, b, range),
        }
    }
}

/// Inputs and targets of one training batch on the host.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HostBatch {
    /// Network inputs.
    pub input: HostInput,
    /// Training targets.
    pub targets: HostTargets,
}

impl HostBatch {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.input.batch
    }

    /// True for a batch of no samples.
    pub fn is_empty(&self) -> bool {
        self.input.batch == 0
    }

    /// Samples `range` of the batch, as a batch of their own.
    pub fn slice(&self, range: std::ops::Range<usize>) -> HostBatch {
        HostBatch { input: self.input.slice(range.clone()), targets: self.targets.slice(range) }
    }
}

fn tensor<const D: usize>(
    name: &'static str,
    v: &[f32],
    shape: [usize; D],
    device: &Device,
) -> Result<Tensor<D>, ModelError> {
    let expected: usize = shape.iter().product();
    if v.len() != expected {
        return Err(ModelError::Shape {
            name,
            expected: format!("{shape:?} = {expected} values"),
            got: v.len(),
        });
    }
    Ok(Tensor::from_data(TensorData::new(v.to_vec(), shape), device))
}

/// Shapes of the ten input tensors, in [`input_shapes`]'s order.
type InputShapes = (
    [usize; 4],
    [usize; 4],
    [usize; 3],
    [usize; 4],
    [usize; 3],
    [usize; 4],
    [usize; 3],
    [usize; 2],
    [usize; 3],
    [usize; 2],
);

/// The input shapes of `cfg` for batch `b` (visual, agents, agent mask, lanes, lane mask,
/// crosswalks, crosswalk mask, ego state, route, route offset).
fn input_shapes(cfg: &OpgpConfig, b: usize) -> InputShapes {
    let i = &cfg.input;
    (
        [b, i.visual_channels, i.grid, i.grid],
        [b, i.agents, i.history_steps, i.agent_features],
        [b, i.agents, i.history_steps],
        [b, i.route_lanes, i.lane_points, i.lane_features],
        [b, i.route_lanes, i.lane_points],
        [b, i.crosswalks, i.crosswalk_points, i.crosswalk_features],
        [b, i.crosswalks, i.crosswalk_points],
        [b, 5],
        [b, i.route_points, 3],
        [b, 1],
    )
}

impl HostInput {
    /// Checks every buffer length against `cfg` and uploads the batch to `device`.
    pub fn to_tensors(&self, cfg: &OpgpConfig, device: &Device) -> Result<ModelInput, ModelError> {
        let (v, a, am, l, lm, c, cm, e, r, ro) = input_shapes(cfg, self.batch);
        Ok(ModelInput {
            visual: tensor("visual", &self.visual, v, device)?,
            agents: tensor("agents", &self.agents, a, device)?,
            agents_mask: tensor("agents_mask", &self.agents_mask, am, device)?,
            lanes: tensor("lanes", &self.lanes, l, device)?,
            lanes_mask: tensor("lanes_mask", &self.lanes_mask, lm, device)?,
            crosswalks: tensor("crosswalks", &self.crosswalks, c, device)?,
            crosswalks_mask: tensor("crosswalks_mask", &self.crosswalks_mask, cm, device)?,
            ego_state: tensor("ego_state", &self.ego_state, e, device)?,
            route: tensor("route", &self.route, r, device)?,
            route_offset: tensor("route_offset", &self.route_offset, ro, device)?,
        })
    }
}

impl HostTargets {
    /// Checks every buffer length against `cfg` and uploads the batch to `device`.
    pub fn to_tensors(
        &self,
        cfg: &OpgpConfig,
        device: &Device,
    ) -> Result<ModelTargets, ModelError> {
        let i = &cfg.input;
        let (b, t, g) = (self.batch, i.occupancy_frames, i.output_grid);
        let flow = if self.flow.is_empty() {
            None
        } else {
            Some(tensor("flow", &self.flow, [b, 2, t, g, g], device)?)
        };
        Ok(ModelTargets {
            occupancy: tensor(
                "occupancy",
                &self.occupancy,
                [b, i.occupancy_classes, t, g, g],
                device,
            )?,
            ego_mask: tensor("ego_mask", &self.ego_mask, [b, t, g, g], device)?,
            flow,
            ego_future: tensor("ego_future", &self.ego_future, [b, i.future_steps, 5], device)?,
            ego_future_valid: tensor(
                "ego_future_valid",
                &self.ego_future_valid,
                [b, i.future_steps],
                device,
            )?,
        })
    }
}

/// `n` draws of `f(unit)`.
fn fill(r: &mut SplitMix64, n: usize, f: impl Fn(f32) -> f32) -> Vec<f32> {
    (0..n).map(|_| f(r.unit())).collect()
}

/// A random but fixed (per `seed`) batch of inputs and targets with the shapes of `cfg`:
/// sparse 0/1 rasters, unit-scale vectors with ~90 % valid points, a smooth ego future
/// starting at the current state. For tests, benchmarks and smoke runs, not for learning.
pub fn synthetic_batch(cfg: &OpgpConfig, batch: usize, seed: u64) -> (HostInput, HostTargets) {
    let mut r = SplitMix64::new(seed);
    let (v, a, am, l, lm, c, cm, _, _, _) = input_shapes(cfg, batch);
    let n = |s: &[usize]| s.iter().product::<usize>();
    let bit = |p: f32| move |u: f32| if u < p { 1.0 } else { 0.0 };
    let i = &cfg.input;
    let steps = i.future_steps;
    let mut ego_state = Vec::with_capacity(batch * 5);
    let mut ego_future = Vec::with_capacity(batch * steps * 5);
    // A straight route along the ego's heading (the unicycle with yaw rate 0).
    let route_one: Vec<f32> =
        (0..i.route_points).flat_map(|j| [j as f32 * i.route_step_m, 0.0, 0.0]).collect();
    let route = route_one.repeat(batch);
    for _ in 0..batch {
        let (speed, yaw_rate) = (2.0 + 8.0 * r.unit(), 0.2 * (r.unit() - 0.5));
        ego_state.extend([0.0, 0.0, 0.0, speed, 0.0]);
        let (mut x, mut y, mut h) = (0f32, 0f32, 0f32);
        for _ in 0..steps {
            h += yaw_rate * 0.1;
            x += speed * h.cos() * 0.1;
            y += speed * h.sin() * 0.1;
            ego_future.extend([x, y, h, speed * h.cos(), speed * h.sin()]);
        }
    }
    let input = HostInput {
        batch,
        visual: fill(&mut r, n(&v), bit(0.05)),
        agents: fill(&mut r, n(&a), |u| 2.0 * u - 1.0),
        agents_mask: fill(&mut r, n(&am), bit(0.9)),
        lanes: fill(&mut r, n(&l), |u| 2.0 * u - 1.0),
        lanes_mask: fill(&mut r, n(&lm), bit(0.9)),
        crosswalks: fill(&mut r, n(&c), |u| 2.0 * u - 1.0),
        crosswalks_mask: fill(&mut r, n(&cm), bit(0.9)),
        ego_state,
        route,
        route_offset: vec![0.0; batch],
    };
    let (t, g) = (i.occupancy_frames, i.output_grid);
    let targets = HostTargets {
        batch,
        occupancy: fill(&mut r, batch * i.occupancy_classes * t * g * g, bit(0.05)),
        ego_mask: fill(&mut r, batch * t * g * g, bit(0.01)),
        flow: if cfg.occupancy.flow {
            fill(&mut r, batch * 2 * t * g * g, |u| if u < 0.05 { 40.0 * u - 1.0 } else { 0.0 })
        } else {
            Vec::new()
        },
        ego_future,
        ego_future_valid: vec![1.0; batch * steps],
    };
    (input, targets)
}
