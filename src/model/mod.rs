//! Stage 1: the OPGP network ([`Opgp`]) on burn 0.22 (modules carry no backend type; the
//! [`Device`] decides: `Device::flex()` or `Device::ndarray()` on the CPU, wgpu on a GPU,
//! `.autodiff()` to train).
//!
//! ```text
//! raster [B,C_vis,H,W] ──► VisualEncoder (pixel MLP, patch embed, Swin-V2 stages) ──► maps s=0..S-1
//! agents/lanes/crosswalks ─► VectorEncoder (LSTMs, polyline MLPs, fusion transformer) ─► scene tokens
//! maps + tokens (+ pixel features) ──► OccupancyDecoder ──► logits [B,4,5,128,128], flow [B,2,5,128,128]
//! coarsest map + tokens + ego state ──► PlanHead ──► plans [B,k,50,3], scores [B,k]
//! ```
//!
//! Sizes: [`OpgpConfig`] (`assets/configs/paper.toml`, `tiny.toml`). Losses: [`loss`].
//! Checkpoints: [`Opgp::save`] / [`Opgp::load`] write and read burn's burnpack record of the
//! weights only; store the config that made them beside it ([`OpgpConfig::to_toml_string`]).
//!
//! Paper config: 19,978,897 parameters (`Opgp::num_params`, equal to a count from the layer
//! shapes; the released code has ≈ 21.2 M: its 9 modes, embeddings, flow Swin stage and
//! temporal Conv3d weights, see the submodule docs for each difference).

pub mod batching;
pub mod config;
pub mod input;
pub mod layers;
pub mod loss;
pub mod occupancy_head;
pub mod plan_head;
pub mod score_context;
pub mod vector;
pub mod visual;

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

pub use config::{
    InputConfig, LossConfig, OccupancyConfig, OccupancyNormalisation, OpgpConfig, PlanConfig,
    PlanFrame, PlanHeadKind, ScoreTarget, TrainConfig, Trainable, VectorConfig, VisualConfig,
};
pub use input::{HostBatch, HostInput, HostTargets, ModelInput, ModelTargets, synthetic_batch};
pub use loss::{
    LossDenominators, LossTerms, focal_loss, gaussian_nll, min_fde_mode, opgp_loss, opgp_loss_with,
    smooth_l1, winner_take_all, wrap_angle,
};
pub use plan_head::{PlanOutput, PlanStart, integrate_route, integrate_unicycle};

use occupancy_head::OccupancyDecoder;
use plan_head::{PlanHead, SceneForScores};
use vector::VectorEncoder;
use visual::VisualEncoder;

/// Errors of the model layer: bad configs, wrongly sized input buffers, checkpoint I/O.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The config is inconsistent or unreadable.
    #[error("model config: {0}")]
    Config(String),
    /// An input or target buffer has the wrong number of values.
    #[error("{name}: expected {expected}, got {got} values")]
    Shape {
        /// Which buffer.
        name: &'static str,
        /// The shape the config asks for.
        expected: String,
        /// What was given.
        got: usize,
    },
    /// A file could not be read or written.
    #[error("{path}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A checkpoint could not be saved or does not fit this model.
    #[error("checkpoint {path}: {msg}")]
    Record {
        /// The checkpoint file.
        path: String,
        /// What went wrong.
        msg: String,
    },
}

/// Network outputs.
///
/// # Shapes
/// - `occupancy`: `[B, 4, 5, H, W]` logits (vehicle, pedestrian, cyclist, occluded; t = 1…5 s)
/// - `flow`: `[B, 2, 5, H, W]` backward flow (dx, dy) in cells, `None` without a flow head
/// - `plan`: plans `[B, k, 50, 3]` (x, y, heading, ego frame) and scores `[B, k]` (mode
///   logits); `None` for an occupancy-only network (`plan.head = "none"`)
#[derive(Debug, Clone)]
pub struct OpgpOutput {
    /// `[B, 4, 5, H, W]`
    pub occupancy: Tensor<5>,
    /// `[B, 2, 5, H, W]`
    pub flow: Option<Tensor<5>>,
    /// Plans, scores (and the DIM head's scales); `None` without a planning head.
    pub plan: Option<PlanOutput>,
}

impl OpgpOutput {
    /// The plans `[B, k, 50, 3]`; `None` without a planning head.
    pub fn plans(&self) -> Option<Tensor<4>> {
        self.plan.as_ref().map(|p| p.plans.clone())
    }

    /// The mode logits `[B, k]`; `None` without a planning head.
    pub fn scores(&self) -> Option<Tensor<2>> {
        self.plan.as_ref().map(|p| p.scores.clone())
    }
}

/// The OPGP stage-1 network.
#[derive(Module, Debug)]
pub struct Opgp {
    visual: VisualEncoder,
    vector: VectorEncoder,
    occupancy: OccupancyDecoder,
    plan: Option<PlanHead>,
    // Plan integration constants (dt, clamps); copied so `forward` needs no config.
    dt: f32,
    max_accel: f32,
    max_yaw_rate: f32,
    // `plan.frame = "route"`, its lateral-speed clamp and the route's station spacing.
    route_frame: bool,
    max_lateral_speed: f32,
    route_step_m: f32,
}

impl Opgp {
    /// Builds a freshly initialised network. Parameter init draws from burn's RNG: call
    /// `device.seed(s)` first for reproducible weights.
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Result<Self, ModelError> {
        cfg.validate()?;
        Ok(Self {
            visual: VisualEncoder::new(cfg, device),
            vector: VectorEncoder::new(cfg, device),
            occupancy: OccupancyDecoder::new(cfg, device),
            plan: (cfg.plan.head != PlanHeadKind::None).then(|| PlanHead::new(cfg, device)),
            dt: cfg.plan.dt,
            max_accel: cfg.plan.max_accel,
            max_yaw_rate: cfg.plan.max_yaw_rate,
            route_frame: cfg.plan.frame == PlanFrame::Route,
            max_lateral_speed: cfg.plan.max_lateral_speed,
            route_step_m: cfg.input.route_step_m,
        })
    }

    /// Forward pass. Dropout is active only on an autodiff device (use `model.valid()` for
    /// inference on a training model).
    ///
    /// # Shapes
    /// See [`ModelInput`] and [`OpgpOutput`].
    pub fn forward(&self, input: &ModelInput) -> OpgpOutput {
        let (pixels, maps) = self.visual.forward_with_pixels(input.visual.clone());
        let scene = self.vector.forward(input);
        let occ = self.occupancy.forward(&maps, &scene, pixels);
        let plan_cfg = PlanConfig {
            dt: self.dt,
            max_accel: self.max_accel,
            max_yaw_rate: self.max_yaw_rate,
            frame: if self.route_frame { PlanFrame::Route } else { PlanFrame::Unicycle },
            max_lateral_speed: self.max_lateral_speed,
            ..PlanConfig::default()
        };
        let plan = self.plan.as_ref().map(|head| {
            let bev = maps[maps.len() - 1].clone();
            let for_scores = SceneForScores {
                lanes: &input.lanes,
                lanes_mask: &input.lanes_mask,
                occupancy: &occ.logits,
                agents: &input.agents,
                agents_mask: &input.agents_mask,
            };
            let start = PlanStart {
                ego_state: &input.ego_state,
                route: &input.route,
                route_offset: &input.route_offset,
                route_step_m: self.route_step_m,
            };
            head.forward(&scene, bev, start, for_scores, &plan_cfg)
        });
        OpgpOutput { occupancy: occ.logits, flow: occ.flow, plan }
    }

    /// This network with a freshly initialised score-context head (`plan.score_context`),
    /// for a network loaded from a checkpoint trained without one. Errors without a
    /// scored-modes planning head.
    pub fn with_fresh_score_context(
        mut self,
        cfg: &OpgpConfig,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let head = self.plan.take().filter(|_| cfg.plan.head == PlanHeadKind::Modes);
        let Some(head) = head else {
            return Err(ModelError::Config(
                "a score-context head re-scores the modes of plan.head = \"modes\"".into(),
            ));
        };
        self.plan = Some(head.with_fresh_score_context(cfg, device));
        Ok(self)
    }

    /// This network with every parameter frozen but the score-context head's
    /// (`train.trainable = "score_context"`). Errors when it has no score-context head.
    pub fn train_only_score_context(mut self) -> Result<Self, ModelError> {
        match self.plan.take() {
            Some(head) if head.has_score_context() => {
                let mut frozen = self.no_grad();
                frozen.plan = Some(head.train_only_score_context());
                Ok(frozen)
            }
            _ => Err(ModelError::Config(
                "train.trainable = \"score_context\" needs a network with plan.score_context"
                    .into(),
            )),
        }
    }

    /// This network with every parameter frozen but the planning head's
    /// (`train.trainable = "plan_head"`). Errors when it has no planning head.
    pub fn train_only_plan_head(mut self) -> Result<Self, ModelError> {
        let Some(head) = self.plan.take() else {
            return Err(ModelError::Config(
                "train.trainable = \"plan_head\" needs a network with a planning head".into(),
            ));
        };
        let mut frozen = self.no_grad();
        frozen.plan = Some(head);
        Ok(frozen)
    }

    /// Number of scalar parameters.
    pub fn num_params(&self) -> usize {
        Module::num_params(self)
    }

    /// Writes the weights as a burnpack record to `path`.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ModelError> {
        let path = path.as_ref();
        self.clone().save_file(path).map_err(|e| ModelError::Record {
            path: path.display().to_string(),
            msg: e.to_string(),
        })
    }

    /// Loads weights written by [`Opgp::save`] into this (same-config) network.
    pub fn load(self, path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let record = burn::store::ModuleRecord::load(path).map_err(|e| ModelError::Record {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
        self.try_load_record(record).map_err(|e| ModelError::Record {
            path: path.display().to_string(),
            msg: e.to_string(),
        })
    }
}

/// The contiguous parts a batch of `n` samples is cut into for `parts` workers: equal
/// lengths `⌈n / parts⌉` but the last, fewer parts where `n` is small, none for `n = 0`.
/// One split for inference in parts ([`forward_parts`], `eval::NetworkStage1::in_parts`) and
/// data-parallel training (`train::batch_gradients`).
pub fn part_ranges(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let per = n.div_ceil(parts.clamp(1, n.max(1)));
    (0..n).step_by(per.max(1)).map(|a| a..(a + per).min(n)).collect()
}

/// The forward pass of `model` over consecutive parts of one batch, each in a thread of its
/// own (one part runs in this thread). burn-flex runs its elementwise kernels on one core,
/// so on the CPU a batch in parts keeps every core busy; each sample's outputs do not depend
/// on the rest of its batch.
pub fn forward_parts(model: &Opgp, parts: &[ModelInput]) -> Vec<OpgpOutput> {
    if let [one] = parts {
        return vec![model.forward(one)];
    }
    std::thread::scope(|scope| {
        let handles: Vec<_> = parts.iter().map(|p| scope.spawn(|| model.forward(p))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    })
}
