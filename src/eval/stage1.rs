//! Stage 1 as the evaluation sees it: the [`Stage1`] trait and the [`ConstantVelocity`]
//! baseline.
//!
//! The network (`model::Opgp`) implements [`Stage1`]: for a batch of [`Sample`]s it returns
//! occupancy probabilities `[4][5][H][W]` (vehicle, pedestrian, cyclist, occluded at
//! t = 1..5 s, on the sample's grid), k plans `[k][50][3]` ((x, y, heading) in the ego frame at
//! t = 0.1..5.0 s) and k scores per sample ([`Stage1Output`]).

use crate::features::Sample;
use crate::features::vectors::AGENT_FEATURES;
use crate::shapes::{N_CLASSES, N_PRED_FRAMES, N_STEPS, PLAN_DT_S};

use super::EvalError;
use super::selection::PlanSelection;

/// One plan: (x, y, heading) at t = 0.1..5.0 s in the ego frame (x forward, y left, rad).
pub type Plan = [[f32; 3]; N_STEPS];

/// Stage-1 predictions for a batch of B samples, flat and batch-major so the network can copy
/// its output tensors in one go and stage 2 can hand the occupancy to the refiner unchanged.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stage1Output {
    /// Plans per sample, k (the same for every sample of the batch).
    pub modes: usize,
    /// Grid rows H (the sample's grid; the refiner needs 128).
    pub height: usize,
    /// Grid columns W.
    pub width: usize,
    /// Occupancy probabilities in [0, 1], `[B][4][5][H][W]`: class-major (vehicle, pedestrian,
    /// cyclist, occluded), then frame (t = 1..5 s), row, column, in the sample's grid
    /// convention (SDC at row 96, col 64 facing row 0), after the sigmoid. Not flow-warped:
    /// stage 2 warps its own copy ([`super::stage2::flow_warped`]) and Table II scores this.
    pub occupancy: Vec<f32>,
    /// Plans, `[B][k]`.
    pub plans: Vec<Plan>,
    /// Scores, `[B][k]`: logits, higher is better. The plan [`PlanSelection`] chooses from
    /// them (`EvalConfig::plan_selection`) is "Vanilla-IL" and the refiner's initial plan.
    pub scores: Vec<f32>,
    /// Predicted backward flow, `[B][2][5][H][W]` in grid cells (dx along columns, dy along
    /// rows: where the occupant of a cell was one frame earlier), the class sum as the
    /// network is trained on it; empty when the model has no flow head, or when it stayed on
    /// the device ([`Self::device`]; [`Self::host_flow`] reads it).
    pub flow: Vec<f32>,
    /// The network's outputs still on the GPU (burn-wgpu), for stage 2 on the device
    /// ([`super::stage2_device`]); `None` on the CPU and for network-free stage 1s.
    pub device: Option<super::stage2_device::DeviceStage1>,
}

impl Stage1Output {
    /// From flat tensors as a network produces them: `occupancy` `[B][4][5][H][W]`
    /// probabilities, `plans` `[B][k][50][3]`, `scores` `[B][k]`. Errors on a length that
    /// is not a whole number of plans.
    pub fn from_flat(
        modes: usize,
        height: usize,
        width: usize,
        occupancy: Vec<f32>,
        plans: &[f32],
        scores: Vec<f32>,
    ) -> Result<Self, EvalError> {
        const PLAN: usize = N_STEPS * 3;
        if !plans.len().is_multiple_of(PLAN) {
            return Err(EvalError::Shape(format!(
                "{} plan values are not a whole number of 50 x 3 plans",
                plans.len()
            )));
        }
        let plans = plans
            .chunks_exact(PLAN)
            .map(|c| std::array::from_fn(|k| [c[3 * k], c[3 * k + 1], c[3 * k + 2]]))
            .collect();
        Ok(Self { modes, height, width, occupancy, plans, scores, flow: Vec::new(), device: None })
    }

    /// The outputs of consecutive parts of one batch as one output, in order (host outputs
    /// only: parts with device tensors are an error). Errors on parts with different grids
    /// or mode counts, or on none.
    pub fn concat(parts: Vec<Self>) -> Result<Self, EvalError> {
        let mut parts = parts.into_iter();
        let Some(mut all) = parts.next() else {
            return Err(EvalError::Shape("no stage-1 outputs to join".into()));
        };
        for p in parts {
            if (p.modes, p.height, p.width) != (all.modes, all.height, all.width) {
                return Err(EvalError::Shape(format!(
                    "joining stage-1 outputs of k = {} on {}x{} and k = {} on {}x{}",
                    all.modes, all.height, all.width, p.modes, p.height, p.width
                )));
            }
            if p.device.is_some() || all.device.is_some() {
                return Err(EvalError::Shape("device outputs cannot be joined".into()));
            }
            if p.flow.is_empty() != all.flow.is_empty() {
                return Err(EvalError::Shape("joining outputs with and without flow".into()));
            }
            all.occupancy.extend_from_slice(&p.occupancy);
            all.plans.extend_from_slice(&p.plans);
            all.scores.extend_from_slice(&p.scores);
            all.flow.extend_from_slice(&p.flow);
        }
        Ok(all)
    }

    /// The same output with its device tensors (see [`Self::device`]).
    pub fn with_device(self, device: super::stage2_device::DeviceStage1) -> Self {
        Self { device: Some(device), ..self }
    }

    /// The flow `[B][2][5][H][W]` on the host: [`Self::flow`], or read back from the device
    /// where the network left it there (empty without a flow head).
    pub fn host_flow(&self) -> Result<std::borrow::Cow<'_, [f32]>, EvalError> {
        match &self.device {
            Some(d) if self.flow.is_empty() && d.has_flow() => {
                Ok(std::borrow::Cow::Owned(d.read_flow()?))
            }
            _ => Ok(std::borrow::Cow::Borrowed(&self.flow)),
        }
    }

    /// The same output with predicted flow `[B][2][5][H][W]` (see [`Self::flow`]).
    pub fn with_flow(self, flow: Vec<f32>) -> Self {
        Self { flow, ..self }
    }

    /// Values of one sample's flow, `2·5·H·W`.
    pub fn flow_len(&self) -> usize {
        2 * N_PRED_FRAMES * self.height * self.width
    }

    /// Sample `b`'s flow `[2][5][H][W]`, if the model predicts flow.
    pub fn flow_of(&self, b: usize) -> Option<&[f32]> {
        let n = self.flow_len();
        self.flow.get(b * n..(b + 1) * n)
    }

    /// Values of one sample's occupancy, `4·5·H·W`.
    pub fn occupancy_len(&self) -> usize {
        N_CLASSES * N_PRED_FRAMES * self.height * self.width
    }

    /// Checks every length against `batch` samples and a grid of `height` × `width`.
    pub fn validate(&self, batch: usize, height: usize, width: usize) -> Result<(), EvalError> {
        let bad = |m: String| Err(EvalError::Shape(m));
        if self.height != height || self.width != width {
            return bad(format!(
                "grid {}x{}, the samples' grid is {height}x{width}",
                self.height, self.width
            ));
        }
        if self.modes == 0 {
            return bad("k = 0 plans per sample".into());
        }
        if self.occupancy.len() != batch * self.occupancy_len() {
            return bad(format!(
                "occupancy has {} values, expected {batch}·4·5·{height}·{width} = {}",
                self.occupancy.len(),
                batch * self.occupancy_len()
            ));
        }
        if !self.flow.is_empty() && self.flow.len() != batch * self.flow_len() {
            return bad(format!(
                "flow has {} values, expected none or {batch}·2·5·{height}·{width} = {}",
                self.flow.len(),
                batch * self.flow_len()
            ));
        }
        if self.plans.len() != batch * self.modes || self.scores.len() != batch * self.modes {
            return bad(format!(
                "{} plans and {} scores, expected {batch}·{} each",
                self.plans.len(),
                self.scores.len(),
                self.modes
            ));
        }
        Ok(())
    }

    /// Sample `b`'s occupancy, `[4][5][H][W]`.
    pub fn occupancy_of(&self, b: usize) -> &[f32] {
        let n = self.occupancy_len();
        &self.occupancy[b * n..(b + 1) * n]
    }

    /// Sample `b`'s plans.
    pub fn plans_of(&self, b: usize) -> &[Plan] {
        &self.plans[b * self.modes..(b + 1) * self.modes]
    }

    /// Sample `b`'s scores.
    pub fn scores_of(&self, b: usize) -> &[f32] {
        &self.scores[b * self.modes..(b + 1) * self.modes]
    }

    /// Index of sample `b`'s top-scoring plan: the first maximum; NaN scores never win.
    pub fn top_mode(&self, b: usize) -> usize {
        super::selection::top_score(self.scores_of(b))
    }

    /// Index of the plan `rule` chooses for sample `b` (Vanilla-IL's plan, stage 2's start).
    pub fn chosen_mode(&self, b: usize, rule: PlanSelection) -> usize {
        rule.choose(self.plans_of(b), self.scores_of(b))
    }

    /// The plan `rule` chooses for sample `b`.
    pub fn chosen_plan(&self, b: usize, rule: PlanSelection) -> &Plan {
        &self.plans_of(b)[self.chosen_mode(b, rule)]
    }
}

/// Stage 1 of OPGP: anything that predicts occupancy and scored plans for a batch of samples.
pub trait Stage1 {
    /// A short name for reports and errors (a checkpoint path, `cv-baseline`).
    fn name(&self) -> String;

    /// Predicts a batch. `samples` is never empty; the output must pass
    /// [`Stage1Output::validate`] for `samples.len()` and the samples' grid.
    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError>;

    /// Occupancy probabilities alone, `[B][4][5][H][W]` (as [`Stage1Output::occupancy`]).
    /// Also for a network without a planning head (the occupancy-only baseline of
    /// `opgp eval --compare`), whose [`Self::predict`] is an error.
    fn predict_occupancy(&self, samples: &[Sample]) -> Result<Vec<f32>, EvalError> {
        Ok(self.predict(samples)?.occupancy)
    }
}

/// `stage1`'s prediction for `samples`, checked against their count and grid.
pub fn predict_checked(stage1: &dyn Stage1, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
    let out = stage1.predict(samples)?;
    let (h, w) = samples.first().map_or((0, 0), |s| (s.history.height, s.history.width));
    out.validate(samples.len(), h, w)?;
    Ok(out)
}

/// `stage1`'s occupancy for `samples`, checked against their count and grid (as
/// [`predict_checked`] checks a whole prediction).
pub fn predict_occupancy_checked(
    stage1: &dyn Stage1,
    samples: &[Sample],
) -> Result<Vec<f32>, EvalError> {
    let occupancy = stage1.predict_occupancy(samples)?;
    let (h, w) = samples.first().map_or((0, 0), |s| (s.history.height, s.history.width));
    let want = samples.len() * N_CLASSES * N_PRED_FRAMES * h * w;
    if occupancy.len() != want {
        return Err(EvalError::Shape(format!(
            "{}: {} occupancy values for {} samples of {h}x{w}, expected {want}",
            stage1.name(),
            occupancy.len(),
            samples.len()
        )));
    }
    Ok(occupancy)
}

/// The ego's state at the anchor step from the agent vectors (agent 0 is the SDC):
/// velocity (vx, vy) in the ego frame and the acceleration along x from the last two history
/// steps (0 where one is missing), as the released code takes them.
pub fn ego_motion(sample: &Sample) -> ([f32; 2], f32) {
    let a = &sample.agents;
    let t_n = a.valid.len() / a.track.len().max(1);
    if t_n == 0 {
        return ([0.0, 0.0], 0.0);
    }
    let at = |t: usize| -> Option<[f32; 2]> {
        (a.valid.get(t) == Some(&1)).then(|| {
            let o = t * AGENT_FEATURES;
            [a.states[o + 2], a.states[o + 3]]
        })
    };
    let v = at(t_n - 1).unwrap_or([0.0, 0.0]);
    let accel = match (t_n >= 2).then(|| at(t_n - 2)).flatten() {
        Some(prev) if at(t_n - 1).is_some() => (v[0] - prev[0]) / PLAN_DT_S,
        _ => 0.0,
    };
    (v, accel)
}

/// Current observed occupancy of the other agents, `[3][H][W]` 0/1: the last history frame
/// with the SDC's own cells removed (what the network sees, and the refiner's frame 0).
pub fn current_occupancy(sample: &Sample) -> Vec<f32> {
    let n = sample.history.plane_len();
    let t_last = (sample.history.planes / 3).saturating_sub(1);
    let ego = if sample.history_ego.planes > t_last {
        sample.history_ego.plane_u8(t_last)
    } else {
        vec![0; n]
    };
    let mut out = vec![0.0; 3 * n];
    for c in 0..3 {
        let plane = sample.history.plane_u8(t_last * 3 + c);
        for ((o, &v), &e) in out[c * n..(c + 1) * n].iter_mut().zip(&plane).zip(&ego) {
            if v != 0 && e == 0 {
                *o = 1.0;
            }
        }
    }
    out
}

/// A network-free stage 1: the ego keeps its current velocity (one plan, score 1) and every
/// agent stays where it is now (observed classes = the current occupancy at all five frames,
/// occluded = 0). A floor any network must beat, and a deterministic stand-in for tests.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ConstantVelocity;

impl ConstantVelocity {
    /// Speed below which the plan keeps heading 0 (the velocity direction is noise), m/s.
    pub const MIN_HEADING_SPEED: f32 = 0.5;

    /// The constant-velocity plan of one sample.
    pub fn plan(sample: &Sample) -> Plan {
        let ([vx, vy], _) = ego_motion(sample);
        let heading = if vx.hypot(vy) >= Self::MIN_HEADING_SPEED { vy.atan2(vx) } else { 0.0 };
        let dt = PLAN_DT_S;
        std::array::from_fn(|k| {
            let t = (k + 1) as f32 * dt;
            [vx * t, vy * t, heading]
        })
    }
}

impl Stage1 for ConstantVelocity {
    fn name(&self) -> String {
        "cv-baseline".into()
    }

    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        let (h, w) = samples.first().map_or((0, 0), |s| (s.history.height, s.history.width));
        let n = h * w;
        let mut out = Stage1Output { modes: 1, height: h, width: w, ..Default::default() };
        out.occupancy.reserve(samples.len() * N_CLASSES * N_PRED_FRAMES * n);
        for s in samples {
            if (s.history.height, s.history.width) != (h, w) {
                return Err(EvalError::Shape("samples of one batch have different grids".into()));
            }
            let cur = current_occupancy(s);
            for c in 0..N_CLASSES {
                for _ in 0..N_PRED_FRAMES {
                    if c < 3 {
                        out.occupancy.extend_from_slice(&cur[c * n..(c + 1) * n]);
                    } else {
                        out.occupancy.extend(std::iter::repeat_n(0.0, n));
                    }
                }
            }
            out.plans.push(Self::plan(s));
            out.scores.push(1.0);
        }
        Ok(out)
    }
}
