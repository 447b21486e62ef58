//! [`OpgpConfig`]: every size and loss weight of the stage-1 network in one serde struct.
//!
//! The defaults are the published OPGP network (paper sizes, 128 × 128 input grid, k = 6
//! modes); `assets/configs/paper.toml` spells them out and `assets/configs/tiny.toml` shrinks
//! them to train on a 2-core CPU in minutes. Where we differ from the paper or the released
//! code the field's doc comment says so and why (see `OPGP-REFERENCE.md` §4-§5, §13).

use serde::{Deserialize, Serialize};

use super::ModelError;
use crate::features::roadgraph::NUM_ROADGRAPH_PLANES;
use crate::features::vectors::LANE_FEATURES;
use crate::shapes::N_CURRENT_CLASSES;

/// Visual channels of the history flow: (dx, dy) for each of the 3 observed classes.
pub const HISTORY_FLOW_CHANNELS: usize = 2 * N_CURRENT_CLASSES;

/// Shapes of the input and output tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InputConfig {
    /// Visual raster side, cells (H = W). Paper: 128 (the released code uses 256 with a crop).
    pub grid: usize,
    /// Occupancy output side, cells. Paper: 128. When smaller than `grid` the visual features
    /// are centre-cropped to it (the released 256 → 128 layout).
    pub output_grid: usize,
    /// Visual raster channels: `history_steps` frames × 3 classes + 9 road-graph planes
    /// (+ 6 history-flow channels with `history_flow`). Default 33 + 9 + 6 = 48; checked by
    /// [`OpgpConfig::validate`] against [`OpgpConfig::expected_visual_channels`].
    pub visual_channels: usize,
    /// Feed the cached history flow (backward flow drawn at the current step from 1 s before,
    /// per class vehicle / pedestrian / cyclist × (dx, dy), cells) as 6 more visual channels
    /// after the road graph. Paper: yes (DESIGN.md "visual input … (+ history flow)"); the
    /// released code encodes it with its own patch embedding and Swin stage added to stage 0,
    /// we feed it to the per-pixel MLP with the other channels (`visual` module docs).
    pub history_flow: bool,
    /// Cells per metre of the grids. Paper: 1.6. Used for the coordinate channels.
    pub pixels_per_meter: f32,
    /// Row of the SDC in the input grid (it faces row 0). Paper: 96 on the 128 grid.
    pub sdc_row: f32,
    /// Column of the SDC in the input grid. Paper: 64 on the 128 grid.
    pub sdc_col: f32,
    /// History steps T (10 past + current). Paper: 11.
    pub history_steps: usize,
    /// Agents A: the ego (index 0) + up to 31 neighbours. Paper: 32 (code: 33).
    pub agents: usize,
    /// Features per agent step (x, y, vx, vy, heading, type one-hot, size…), set by the features.
    pub agent_features: usize,
    /// Route lanes L. Paper: 3.
    pub route_lanes: usize,
    /// Points per route lane. Paper: 100.
    pub lane_points: usize,
    /// Features per lane point. Paper: 17.
    pub lane_features: usize,
    /// Crosswalks. Paper: 3.
    pub crosswalks: usize,
    /// Points per crosswalk. Paper: 50.
    pub crosswalk_points: usize,
    /// Features per crosswalk point (x, y, heading). Paper: 3.
    pub crosswalk_features: usize,
    /// Occupancy classes: vehicle, pedestrian, cyclist, occluded. Paper: 4.
    pub occupancy_classes: usize,
    /// Occupancy frames (t = 1…5 s). Paper: 5.
    pub occupancy_frames: usize,
    /// Planned steps at `plan.dt`. Paper: 50.
    pub future_steps: usize,
    /// Stations of the reference route handed to the network for `plan.frame = "route"`
    /// (not in the paper): from the SDC's own station ahead, every `route_step_m`. Default 256,
    /// which at 1 m covers 255 m, more than 5 s at 30 m/s plus the acceleration clamp's
    /// 62.5 m.
    pub route_points: usize,
    /// Spacing of those stations, m. Default 1.
    pub route_step_m: f32,
}

impl Default for InputConfig {
    fn default() -> Self {
        Self {
            grid: 128,
            output_grid: 128,
            visual_channels: 48,
            history_flow: true,
            pixels_per_meter: 1.6,
            sdc_row: 96.0,
            sdc_col: 64.0,
            history_steps: 11,
            agents: 32,
            agent_features: 11,
            route_lanes: 3,
            lane_points: 100,
            lane_features: 17,
            crosswalks: 3,
            crosswalk_points: 50,
            crosswalk_features: 3,
            occupancy_classes: 4,
            occupancy_frames: 5,
            future_steps: 50,
            route_points: 256,
            route_step_m: 1.0,
        }
    }
}

/// Visual encoder: per-pixel MLP, patch embedding, Swin-V2 stages with patch merging.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisualConfig {
    /// Hidden width of the per-pixel MLP. Paper: 192.
    pub pixel_hidden: usize,
    /// Embedding width of stage 0; stage s has `embed_dim · 2^s` channels. Paper: 96.
    pub embed_dim: usize,
    /// Patch size of the patch embedding. Paper: 2.
    pub patch_size: usize,
    /// Blocks per stage. Paper: [2, 2, 2].
    pub depths: Vec<usize>,
    /// Heads per stage. Paper: [6, 12, 24].
    pub heads: Vec<usize>,
    /// Attention window side (clamped to the stage resolution). Paper: 8.
    pub window: usize,
    /// MLP expansion of the Swin blocks. Paper: 4.
    pub mlp_ratio: usize,
    /// Hidden width of the continuous relative-position-bias meta-MLP. Paper: 256.
    pub cpb_hidden: usize,
}

impl Default for VisualConfig {
    fn default() -> Self {
        Self {
            pixel_hidden: 192,
            embed_dim: 96,
            patch_size: 2,
            depths: vec![2, 2, 2],
            heads: vec![6, 12, 24],
            window: 8,
            mlp_ratio: 4,
            cpb_hidden: 256,
        }
    }
}

/// Vector encoder: agent LSTMs, lane and crosswalk MLPs, transformer fusion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VectorConfig {
    /// Token width (also the planning head width). Paper: 256.
    pub d_model: usize,
    /// Stacked LSTM layers of the agent encoders. Paper: 2.
    pub lstm_layers: usize,
    /// Hidden width of the lane encoder: a linear layer on the 10 numbers of a lane point plus
    /// seven embeddings of its codes, summed (the `vector` module docs). Paper: 384 (after the
    /// code's 512-wide concat of per-part layers and embeddings, which this sum folds in).
    pub lane_hidden: usize,
    /// Hidden widths of the crosswalk MLP. Paper: [64, 128].
    pub crosswalk_hidden: Vec<usize>,
    /// Points max-pooled into one map token. Paper: 10.
    pub segment_points: usize,
    /// Fusion transformer layers. Paper: 2.
    pub fusion_layers: usize,
    /// Fusion heads. Paper: 8.
    pub heads: usize,
    /// Fusion feed-forward width. Paper: 1024.
    pub ff_dim: usize,
}

impl Default for VectorConfig {
    fn default() -> Self {
        Self {
            d_model: 256,
            lstm_layers: 2,
            lane_hidden: 384,
            crosswalk_hidden: vec![64, 128],
            segment_points: 10,
            fusion_layers: 2,
            heads: 8,
            ff_dim: 1024,
        }
    }
}

/// Occupancy decoder: per-frame cross-attention, FPN upsampling, logit and flow heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OccupancyConfig {
    /// Heads of the per-frame cross-attention (width = the last visual stage). Paper: 8.
    pub heads: usize,
    /// Feed-forward expansion of the cross-attention blocks. Paper: 4 (384 → 1536).
    pub ff_ratio: usize,
    /// Predict the 2 backward-flow channels. Paper: true.
    pub flow: bool,
    /// Kernel side of the per-frame pyramid convolutions and of the output head (odd). Code:
    /// 3. A 1 makes them per-cell linear maps (the bilinear upsampling and the Swin windows
    /// still mix neighbours): on burn-ndarray a 3 × 3 convolution's backward pass costs 9
    /// full-size zero fills and slice writes, which dominate training at patch 2.
    pub kernel: usize,
    /// Initial probability of every class logit: the head's class biases start at
    /// log(π / (1 − π)) (RetinaNet's prior initialisation). None (code): the default bias
    /// init, p ≈ 1/2 everywhere, whose loss on the ~10⁵ negative cells of a sample swamps
    /// the first steps when the loss is normalised by positives.
    pub prior_probability: Option<f32>,
    /// A full-resolution skip: a per-pixel linear map from the visual encoder's pixel MLP
    /// features to every frame's logits and flow, added to the decoder's output. Not in the
    /// paper or the code (false there). Why: behind a patch embedding of p × p cells the
    /// decoder must rebuild each cell from a token of `embed_dim` numbers, and one-cell
    /// pedestrians and cyclists are lost on the way (issue 18: their PR-AUC stayed under
    /// "the current occupancy stays"); the skip hands the head the cell-exact history, the
    /// decoder adds the motion.
    pub pixel_skip: bool,
}

impl Default for OccupancyConfig {
    fn default() -> Self {
        Self {
            heads: 8,
            ff_ratio: 4,
            flow: true,
            kernel: 3,
            prior_probability: None,
            pixel_skip: false,
        }
    }
}

/// Planning head: learned mode queries, attention, action MLP, unicycle integration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanConfig {
    /// Which planning head the network carries. Paper: `modes` (OPGP); `dim` and `none` are
    /// the paper's Table I / Table II baselines (`opgp eval --compare`).
    pub head: PlanHeadKind,
    /// Number of modes k. Paper: 6 (the released code: 9). Must be 1 for `head = "dim"`.
    pub modes: usize,
    /// Attention heads. Paper: 8.
    pub heads: usize,
    /// Feed-forward width. Paper: 1024.
    pub ff_dim: usize,
    /// Hidden width of the action and score MLPs. Paper: 128.
    pub head_hidden: usize,
    /// Integration step, s. Paper: 0.1.
    pub dt: f32,
    /// Acceleration clamp, m/s². Code: 5.
    pub max_accel: f32,
    /// Yaw-rate clamp, rad/s. Code: 1.
    pub max_yaw_rate: f32,
    /// The frame the action sequence is integrated in. Paper: `unicycle` (acceleration and
    /// yaw rate from the current state); `route` integrates acceleration along the reference
    /// route and reads the second action as a lateral speed off it
    /// ([`super::plan_head::integrate_route`]).
    pub frame: PlanFrame,
    /// Lateral-speed clamp of `frame = "route"`, m/s. Default 2 (a lane change in 2 s).
    pub max_lateral_speed: f32,
    /// Re-score the modes with the score-context head (not in the paper, see
    /// `model::score_context`): the mode's plan against the route and the predicted
    /// occupancy, beside the query features the plain score head reads. Default false.
    pub score_context: bool,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            head: PlanHeadKind::Modes,
            modes: 6,
            heads: 8,
            ff_dim: 1024,
            head_hidden: 128,
            dt: 0.1,
            max_accel: 5.0,
            max_yaw_rate: 1.0,
            frame: PlanFrame::Unicycle,
            max_lateral_speed: 2.0,
            score_context: false,
        }
    }
}

/// The frame a mode's actions are integrated in (`plan.frame`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanFrame {
    /// (acceleration, yaw rate) through a unicycle from the current speed and heading (the
    /// paper and the released code).
    #[default]
    Unicycle,
    /// (acceleration, lateral speed) along the SDC's reference route (DIPP's Frenet frame;
    /// not in the paper): the progress integrates the speed from the current one, the lateral
    /// offset starts at the SDC's own, the heading is the route's. The route is privileged
    /// information the network already reads (its route lanes, stage 2's route term).
    Route,
}

/// The planning head of the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanHeadKind {
    /// k scored modes trained by winner-take-all and a score cross-entropy (OPGP, the paper).
    #[default]
    Modes,
    /// One Gaussian trajectory, mean and per-step scale, trained by negative log-likelihood on
    /// the logged plan (DIM-OPGP of the paper's Table I, after Rhinehart et al.'s Deep
    /// Imitative Models, on OPGP's encoders); its plan is the mean. Needs `modes = 1`.
    Dim,
    /// No planning head: an occupancy-only network (STrajNet-style, the paper's Table II).
    None,
}

impl PlanHeadKind {
    /// The name in config files (`plan.head = "…"`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Modes => "modes",
            Self::Dim => "dim",
            Self::None => "none",
        }
    }
}

/// How each class's focal loss is reduced to one number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OccupancyNormalisation {
    /// The mean over every cell of the batch (torchvision `reduction = 'mean'`, the released
    /// code). A class's loss then scales with its positive rate: pedestrians and cyclists (a
    /// few cells in 10⁴) contribute almost nothing next to vehicles and the plan loss.
    Mean,
    /// The sum over the batch's cells divided by that class's positive cells in the batch
    /// (at least 1), the RetinaNet normalisation applied per class: every class weighs the
    /// same per positive cell however rare it is. Only the weight of a class against the
    /// others changes, not the probability its loss is minimised at (that is α's job).
    Positives,
}

/// Which mode the score cross-entropy names as the right one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreTarget {
    /// The plan loss's winner, argmin of ADE + `fde_select_weight` · FDE (the released code).
    Winner,
    /// The mode with the smallest final displacement error: what stage 2 needs (it refines
    /// the top-scoring plan) and what the top-1 rate (`val_score_accuracy`,
    /// `top1_min_fde_rate`) counts.
    MinFde,
    /// Every mode in proportion to `exp(−FDE / score_temperature_m)` (not in the paper): a
    /// mode 0.1 m behind the best is nearly as right as the best, one 10 m off is wrong, so
    /// the scores learn to rank by how far each plan ends from the log.
    SoftMinFde,
}

/// Loss weights and focal-loss parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// Focal γ. Paper and code: 1.
    pub focal_gamma: f32,
    /// Focal α per class (vehicle, pedestrian, cyclist, occluded), torchvision semantics
    /// (positives weighted α, negatives 1 − α). Paper and code: [0.1, 0.01, 0.01, 0.05]. With
    /// α = 0.01 a cell's loss is smallest at p ≈ 0.01 · r / (1 − r) even where the class is
    /// there with frequency r, so pedestrian and cyclist probabilities stay under 1/99, the
    /// lowest threshold bucket of Waymo's PR-AUC, and their ranking is not visible
    /// (issue 18); `assets/configs/small.toml` chooses other values on the dev split.
    pub focal_alpha: Vec<f32>,
    /// Weight of (mean focal loss of the observed classes + focal loss of the occluded
    /// class). Paper and code: 100 (with `Mean`).
    pub occupancy_weight: f32,
    /// Reduction of each class's focal loss. Paper and code: `mean`.
    pub occupancy_normalisation: OccupancyNormalisation,
    /// Ego cells: false (code) sets their target to 0 and keeps them in the mean; true leaves
    /// them out of the loss altogether.
    pub exclude_ego_cells: bool,
    /// Weight of the flow smooth-L1 (ignored when the model has no flow head). Code: 1.
    pub flow_weight: f32,
    /// Weight of the winner-take-all smooth-L1 on (x, y, heading). Code: 1. The heading
    /// difference is wrapped to (−π, π] (the code compares raw angles, and its loader fed vy
    /// as the heading target, OPGP-REFERENCE.md §13 #6).
    pub plan_weight: f32,
    /// Extra smooth-L1 weight at `keypoint_steps`. Code: 0.5.
    pub keypoint_weight: f32,
    /// Steps of the extra smooth-L1 (1, 3, 5 s). Code: [9, 29, 49].
    pub keypoint_steps: Vec<usize>,
    /// Winner selection: argmin of ADE + `fde_select_weight` · FDE on xy. Code: 0.5.
    pub fde_select_weight: f32,
    /// Weight of the mode-score cross-entropy. Code: 2.
    pub score_weight: f32,
    /// The mode the score cross-entropy teaches. Code: `winner`.
    pub score_target: ScoreTarget,
    /// Label smoothing of that cross-entropy. Code: 0.2 (with k = 6 its target gives the
    /// right mode 0.83 and every other 0.03, which caps how sharply the scores can rank).
    pub label_smoothing: f32,
    /// Temperature of `score_target = "soft_min_fde"`, metres. Default 2 (ours).
    pub score_temperature_m: f32,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            focal_gamma: 1.0,
            focal_alpha: vec![0.1, 0.01, 0.01, 0.05],
            occupancy_weight: 100.0,
            occupancy_normalisation: OccupancyNormalisation::Mean,
            exclude_ego_cells: false,
            flow_weight: 1.0,
            plan_weight: 1.0,
            keypoint_weight: 0.5,
            keypoint_steps: vec![9, 29, 49],
            fde_select_weight: 0.5,
            score_weight: 2.0,
            score_target: ScoreTarget::Winner,
            label_smoothing: 0.2,
            score_temperature_m: 2.0,
        }
    }
}

/// The whole stage-1 network. Defaults = the published sizes (≈ `assets/configs/paper.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpgpConfig {
    /// Tensor shapes.
    pub input: InputConfig,
    /// Visual encoder.
    pub visual: VisualConfig,
    /// Vector encoder.
    pub vector: VectorConfig,
    /// Occupancy decoder.
    pub occupancy: OccupancyConfig,
    /// Planning head.
    pub plan: PlanConfig,
    /// Losses.
    pub loss: LossConfig,
    /// Dropout of every attention/FFN/MLP layer. Paper: 0.1 (0 in the Swin stages, as published).
    pub dropout: f64,
    /// Training schedule (`opgp train`).
    pub train: TrainConfig,
}

/// Training schedule and optimiser of `opgp train`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Peak learning rate of AdamW. Paper and code: 1e-4.
    pub lr: f64,
    /// Floor of the cosine schedule. Code: 1e-6 (`eta_min`).
    pub lr_min: f64,
    /// Epochs of one cosine cycle before a warm restart. Code: 2 (`T_0`, `T_mult` 1).
    pub restart_epochs: f64,
    /// AdamW decoupled weight decay. Code: 0.01 (torch's AdamW default).
    pub weight_decay: f64,
    /// Gradient clip: one L2 norm over every parameter's gradient; when it exceeds this, all
    /// gradients are scaled by `grad_clip_norm / (norm + 1e-6)` (torch's `clip_grad_norm_`,
    /// as the code calls it; burn's own `GradientClippingConfig::Norm` clips each parameter
    /// separately). Code: 5. 0 turns clipping off.
    pub grad_clip_norm: f32,
    /// Epochs. Paper: 30.
    pub epochs: usize,
    /// Samples per optimiser step on one device. Code: 8 per process (paper: 64 in total).
    pub batch_size: usize,
    /// Seed of initial weights, shuffling and dropout (`--seed` overrides).
    pub seed: u64,
    /// Fraction of cache samples held out for validation, chosen by a hash of the scenario id
    /// (so the split does not depend on file order). Default 0.1. Ours: the code validates on
    /// WOMD's validation split; pass `--val-cache` to do the same.
    pub val_fraction: f64,
    /// Worker threads that decode cached samples into batches ahead of the optimiser
    /// (the code: 16 DataLoader workers). Does not change any result.
    pub loader_threads: usize,
    /// Batches decoded ahead per worker thread. Does not change any result.
    pub prefetch_batches: usize,
    /// Which parameters the optimiser steps. Default `all`.
    pub trainable: Trainable,
}

/// Which parameters `opgp train` updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// Every parameter (the paper).
    #[default]
    All,
    /// Only the score-context head (`plan.score_context`), on a trained network given by
    /// `opgp train --init RUN`: the rest is frozen, so a step costs a forward pass and a
    /// backward pass through the head only, and the plans and occupancy stay exactly those
    /// of the `--init` run.
    ScoreContext,
    /// Only the planning head (queries, attention, action, score and score-context MLPs), on
    /// a trained network given by `opgp train --init RUN`: the encoders and the occupancy
    /// decoder stay exactly those of the `--init` run, and a step's backward pass stops at the
    /// head (for changing `plan.frame` or the plan losses of a trained network).
    PlanHead,
}

impl Trainable {
    /// The name in config files (`train.trainable = "…"`).
    pub fn name(self) -> &'static str {
        match self {
            Self::All => "all",
            Self::ScoreContext => "score_context",
            Self::PlanHead => "plan_head",
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            lr_min: 1e-6,
            restart_epochs: 2.0,
            weight_decay: 0.01,
            grad_clip_norm: 5.0,
            epochs: 30,
            batch_size: 8,
            seed: 0,
            val_fraction: 0.1,
            loader_threads: 2,
            prefetch_batches: 2,
            trainable: Trainable::All,
        }
    }
}

impl Default for OpgpConfig {
    fn default() -> Self {
        Self {
            input: InputConfig::default(),
            visual: VisualConfig::default(),
            vector: VectorConfig::default(),
            occupancy: OccupancyConfig::default(),
            plan: PlanConfig::default(),
            loss: LossConfig::default(),
            dropout: 0.1,
            train: TrainConfig::default(),
        }
    }
}

impl OpgpConfig {
    /// The published configuration (= `Default`).
    pub fn paper() -> Self {
        Self::default()
    }

    /// Parses a TOML document (missing fields take the paper defaults) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ModelError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ModelError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and validates a TOML config file.
    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|source| ModelError::Io { path: path.display().to_string(), source })?;
        let cfg: Self = toml::from_str(&text)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        cfg.validate().map_err(|e| match e {
            ModelError::Config(m) => ModelError::Config(format!("{}: {m}", path.display())),
            other => other,
        })?;
        Ok(cfg)
    }

    /// Serialises to TOML (for checkpoints: the config that made them).
    pub fn to_toml_string(&self) -> Result<String, ModelError> {
        toml::to_string(self).map_err(|e| ModelError::Config(e.to_string()))
    }

    /// Channels of visual stage `s`.
    pub fn stage_channels(&self, s: usize) -> usize {
        self.visual.embed_dim << s
    }

    /// Resolution (side, tokens) of visual stage `s` before the output crop.
    pub fn stage_resolution(&self, s: usize) -> usize {
        self.input.grid / self.visual.patch_size / (1 << s)
    }

    /// Resolution of visual stage `s` after the centre crop to the output area.
    pub fn cropped_resolution(&self, s: usize) -> usize {
        self.stage_resolution(s) * self.input.output_grid / self.input.grid
    }

    /// Number of scene tokens after fusion: agents + lane segments + crosswalk segments.
    pub fn scene_tokens(&self) -> usize {
        let i = &self.input;
        let sp = self.vector.segment_points;
        i.agents + i.route_lanes * i.lane_points / sp + i.crosswalks * i.crosswalk_points / sp
    }

    /// Visual raster channels the features give this config: `history_steps` × 3 occupancy
    /// classes, the road-graph planes, and 6 history-flow channels with `input.history_flow`.
    pub fn expected_visual_channels(&self) -> usize {
        let i = &self.input;
        i.history_steps * N_CURRENT_CLASSES
            + NUM_ROADGRAPH_PLANES
            + if i.history_flow { HISTORY_FLOW_CHANNELS } else { 0 }
    }

    /// The visual channels of the current step's occupancy classes (vehicle, pedestrian,
    /// cyclist; SDC removed): the history planes come first, step by step
    /// (`Sample::history_without_ego`, channel = t·3 + class), so the current step's three are
    /// the last of them. Stage 2 reads them as the current occupancy.
    pub fn current_class_channels(&self) -> std::ops::Range<usize> {
        let end = self.input.history_steps * N_CURRENT_CLASSES;
        end.saturating_sub(N_CURRENT_CLASSES)..end
    }

    /// Checks that the sizes fit together (divisibility, one entry per stage/class…).
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Config(m));
        let (i, v) = (&self.input, &self.visual);
        if i.visual_channels != self.expected_visual_channels() {
            return bad(format!(
                "input.visual_channels = {} but {} history steps x 3 classes + {} road-graph planes{} make {}",
                i.visual_channels,
                i.history_steps,
                NUM_ROADGRAPH_PLANES,
                if i.history_flow { " + 6 history-flow channels" } else { "" },
                self.expected_visual_channels()
            ));
        }
        let stages = v.depths.len();
        if stages == 0 || v.heads.len() != stages {
            return bad(format!(
                "visual.depths ({}) and visual.heads ({}) need one entry per stage",
                stages,
                v.heads.len()
            ));
        }
        if i.output_grid == 0 || i.grid < i.output_grid || i.grid % i.output_grid != 0 {
            return bad(format!(
                "input.grid {} must be a multiple of input.output_grid {}",
                i.grid, i.output_grid
            ));
        }
        let down = v.patch_size << (stages - 1);
        if v.patch_size == 0 || i.output_grid % down != 0 {
            return bad(format!(
                "input.output_grid {} must be divisible by patch_size · 2^(stages-1) = {down}",
                i.output_grid
            ));
        }
        for s in 0..stages {
            let (c, h) = (self.stage_channels(s), v.heads[s]);
            if h == 0 || c % h != 0 {
                return bad(format!("stage {s}: {c} channels not divisible by {h} heads"));
            }
            let r = self.stage_resolution(s);
            let w = v.window.min(r);
            if w == 0 || !r.is_multiple_of(w) {
                return bad(format!("stage {s}: resolution {r} not divisible by window {w}"));
            }
        }
        let d = self.vector.d_model;
        let last = self.stage_channels(stages - 1);
        for (name, heads, dim) in [
            ("vector.heads", self.vector.heads, d),
            ("plan.heads", self.plan.heads, d),
            ("occupancy.heads", self.occupancy.heads, last),
        ] {
            if heads == 0 || dim % heads != 0 {
                return bad(format!("{name} = {heads} does not divide the width {dim}"));
            }
        }
        if i.lane_features != LANE_FEATURES {
            return bad(format!(
                "input.lane_features = {} but the features write {LANE_FEATURES} per lane point",
                i.lane_features
            ));
        }
        let sp = self.vector.segment_points;
        if sp == 0 || i.lane_points % sp != 0 || i.crosswalk_points % sp != 0 {
            return bad(format!(
                "vector.segment_points {sp} must divide lane_points and crosswalk_points"
            ));
        }
        if i.agents == 0 || i.history_steps == 0 || self.vector.lstm_layers == 0 {
            return bad("agents, history_steps and vector.lstm_layers must be > 0".into());
        }
        if i.occupancy_classes < 2 || self.loss.focal_alpha.len() != i.occupancy_classes {
            return bad(format!(
                "loss.focal_alpha has {} entries for {} occupancy classes (≥ 2: observed…, occluded)",
                self.loss.focal_alpha.len(),
                i.occupancy_classes
            ));
        }
        if i.route_points < 2 || !(i.route_step_m.is_finite() && i.route_step_m > 0.0) {
            return bad(format!(
                "input.route_points = {} (≥ 2) and input.route_step_m = {} (> 0) describe the route the plan head reads",
                i.route_points, i.route_step_m
            ));
        }
        if !(self.plan.max_lateral_speed.is_finite() && self.plan.max_lateral_speed >= 0.0) {
            return bad(format!(
                "plan.max_lateral_speed = {} must be a finite speed ≥ 0",
                self.plan.max_lateral_speed
            ));
        }
        if let Some(&k) = self.loss.keypoint_steps.iter().find(|&&k| k >= i.future_steps) {
            return bad(format!("loss.keypoint_steps entry {k} ≥ future_steps {}", i.future_steps));
        }
        if self.occupancy.prior_probability.is_some_and(|p| !(p > 0.0 && p < 1.0)) {
            return bad("occupancy.prior_probability must be in (0, 1)".into());
        }
        if self.occupancy.kernel.is_multiple_of(2) {
            return bad(format!("occupancy.kernel = {} must be odd", self.occupancy.kernel));
        }
        if self.plan.modes == 0 || !(0.0..1.0).contains(&self.dropout) {
            return bad("plan.modes must be > 0 and dropout in [0, 1)".into());
        }
        if self.plan.head == PlanHeadKind::Dim && self.plan.modes != 1 {
            return bad(format!(
                "plan.head = \"dim\" is one Gaussian trajectory: set plan.modes = 1 (got {})",
                self.plan.modes
            ));
        }
        if self.loss.score_temperature_m.is_nan() || self.loss.score_temperature_m <= 0.0 {
            return bad("loss.score_temperature_m must be > 0".into());
        }
        if self.plan.score_context && self.plan.head != PlanHeadKind::Modes {
            return bad(format!(
                "plan.score_context re-scores the modes of plan.head = \"modes\" (got \"{}\")",
                self.plan.head.name()
            ));
        }
        if self.train.trainable == Trainable::PlanHead && self.plan.head == PlanHeadKind::None {
            return bad(
                "train.trainable = \"plan_head\" trains the planning head: plan.head = \"none\" has none"
                    .into(),
            );
        }
        if self.train.trainable == Trainable::ScoreContext && !self.plan.score_context {
            return bad(
                "train.trainable = \"score_context\" needs plan.score_context = true".into()
            );
        }
        Ok(())
    }
}
