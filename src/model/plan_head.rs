//! Planning head: k learned mode queries, self-attention among them, separate
//! cross-attention to the fused scene tokens and to the coarsest BEV tokens, a feed-forward
//! block, then per mode an action sequence (acceleration, yaw rate) and a score. The actions
//! are integrated by a unicycle model from the ego's true current speed and heading (the
//! released code reads θ0 and v0 from the wrong columns, OPGP-REFERENCE.md §13 #7), or, with
//! `plan.frame = "route"`, along the reference route as (acceleration, lateral speed)
//! ([`integrate_route`]): every mode then follows the route's branch and lane changes, and
//! the modes differ in speed and small lateral offsets.
//!
//! With `plan.head = "dim"` the head has one mode and a third MLP that predicts the log scale
//! of a Gaussian around the integrated plan at each step (DIM-OPGP, trained by
//! [`super::loss::gaussian_nll`]).
//!
//! Mode queries start from N(0, 1) (the code: Kaiming-uniform, ≈ ±0.05): at that scale the
//! k queries are almost equal and winner-take-all needs many steps to pull the modes apart.

use burn::module::{Module, Param};
use burn::nn::attention::{MhaInput, MultiHeadAttention};
use burn::nn::{
    Dropout, DropoutConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
};
use burn::tensor::activation::{elu, gelu};
use burn::tensor::{Device, Tensor};

use super::config::{OpgpConfig, PlanConfig, PlanFrame, PlanHeadKind};
use super::layers::{FeedForward, mha};
use super::score_context::{ScoreContext, ScoreContextInput};
use super::vector::SceneEncoding;

/// Linear → ELU → Dropout → Linear.
#[derive(Module, Debug)]
pub struct EluMlp {
    fc1: Linear,
    fc2: Linear,
    dropout: Dropout,
}

impl EluMlp {
    fn new(d: usize, hidden: usize, out: usize, dropout: f64, device: &Device) -> Self {
        Self {
            fc1: LinearConfig::new(d, hidden).init(device),
            fc2: LinearConfig::new(hidden, out).init(device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(self.dropout.forward(elu(self.fc1.forward(x), 1.0)))
    }
}

/// Integrates actions with a unicycle model (semi-implicit Euler, as the released code):
/// `a = clamp(a, ±max_accel)`, `ω = clamp(ω, ±max_yaw_rate)`,
/// `v_i = max(v0 + Σ_{j≤i} a_j dt, 0)`, `θ_i = θ0 + Σ_{j≤i} ω_j dt`,
/// `x_i = x0 + Σ_{j≤i} v_j cos θ_j dt`, `y_i = y0 + Σ_{j≤i} v_j sin θ_j dt`.
/// v0 = ‖(vx, vy)‖ and θ0 = heading of the current ego state. The heading is not wrapped
/// (the code's `fmod` would make it jump by 2π inside a plan).
///
/// # Shapes
/// - actions: `[B, K, S, 2]` (accel m/s², yaw rate rad/s)
/// - ego_state: `[B, 5]` (x, y, heading, vx, vy)
/// - output: `[B, K, S, 3]` (x, y, heading)
pub fn integrate_unicycle(actions: Tensor<4>, ego_state: Tensor<2>, cfg: &PlanConfig) -> Tensor<4> {
    let [b, k, s, _] = actions.dims();
    let dt = cfg.dt;
    let col = |i: usize| ego_state.clone().narrow(1, i, 1).reshape([b, 1, 1]);
    let (x0, y0, h0) = (col(0), col(1), col(2));
    let v0 = (col(3).square() + col(4).square()).sqrt();
    let accel =
        actions.clone().narrow(3, 0, 1).reshape([b, k, s]).clamp(-cfg.max_accel, cfg.max_accel);
    let yaw = actions.narrow(3, 1, 1).reshape([b, k, s]).clamp(-cfg.max_yaw_rate, cfg.max_yaw_rate);
    let v = (accel.mul_scalar(dt).cumsum(2) + v0).clamp_min(0.0);
    let heading = yaw.mul_scalar(dt).cumsum(2) + h0;
    let x = (v.clone() * heading.clone().cos()).mul_scalar(dt).cumsum(2) + x0;
    let y = (v * heading.clone().sin()).mul_scalar(dt).cumsum(2) + y0;
    Tensor::stack(vec![x, y, heading], 3)
}

/// Integrates actions along the reference route (`plan.frame = "route"`, DIPP's Frenet
/// frame): `a = clamp(a, ±max_accel)`, `ḋ = clamp(ḋ, ±max_lateral_speed)`,
/// `v_i = max(v0 + Σ_{j≤i} a_j dt, 0)`, progress `s_i = Σ_{j≤i} v_j dt`, lateral offset
/// `d_i = d0 + Σ_{j≤i} ḋ_j dt`; the pose is the route's point and heading at `s_i`
/// (linear between stations) moved `d_i` along its left normal. `s` is clamped to the last
/// station. Progress is continuous in the actions: between stations the position moves with
/// the fraction of the way, so the gradient reaches the accelerations.
///
/// # Shapes
/// - actions: `[B, K, S, 2]` (accel m/s², lateral speed m/s)
/// - ego_state: `[B, 5]` (x, y, heading, vx, vy); only the speed is read
/// - route: `[B, R, 3]` (x, y, heading) every `step_m` from the SDC's station; offset `[B, 1]`
/// - output: `[B, K, S, 3]` (x, y, heading)
pub fn integrate_route(
    actions: Tensor<4>,
    ego_state: Tensor<2>,
    route: Tensor<3>,
    route_offset: Tensor<2>,
    step_m: f32,
    cfg: &PlanConfig,
) -> Tensor<4> {
    let [b, k, s, _] = actions.dims();
    let r = route.dims()[1];
    let dt = cfg.dt;
    let col = |i: usize| ego_state.clone().narrow(1, i, 1).reshape([b, 1, 1]);
    let v0 = (col(3).square() + col(4).square()).sqrt();
    let accel =
        actions.clone().narrow(3, 0, 1).reshape([b, k, s]).clamp(-cfg.max_accel, cfg.max_accel);
    let lateral = actions
        .narrow(3, 1, 1)
        .reshape([b, k, s])
        .clamp(-cfg.max_lateral_speed, cfg.max_lateral_speed);
    let v = (accel.mul_scalar(dt).cumsum(2) + v0).clamp_min(0.0);
    // Station coordinate u = s / step, at most the last segment's end.
    let u = v.mul_scalar(dt / step_m).cumsum(2).clamp(0.0, (r - 1) as f32 - 1e-3);
    let i0 = u.clone().detach().floor();
    let frac = (u - i0.clone()).reshape([b, k * s, 1]);
    let i0 = i0.int().reshape([b, k * s, 1]).expand([b, k * s, 3]);
    let p0 = route.clone().gather(1, i0.clone());
    let p1 = route.gather(1, i0.add_scalar(1));
    let delta = p1 - p0.clone();
    // Heading: the shorter way round between the two stations.
    let turn = super::loss::wrap_angle(delta.clone().narrow(2, 2, 1));
    let delta = Tensor::cat(vec![delta.narrow(2, 0, 2), turn], 2);
    let pose = (p0 + delta * frac).reshape([b, k, s, 3]);
    let offset = lateral.mul_scalar(dt).cumsum(2) + route_offset.reshape([b, 1, 1]);
    let heading = pose.clone().narrow(3, 2, 1).reshape([b, k, s]);
    let x =
        pose.clone().narrow(3, 0, 1).reshape([b, k, s]) - heading.clone().sin() * offset.clone();
    let y = pose.narrow(3, 1, 1).reshape([b, k, s]) + heading.clone().cos() * offset;
    Tensor::stack(vec![x, y, heading], 3)
}

/// Where a mode's actions start: the ego's current state and, for `plan.frame = "route"`,
/// the reference route it is integrated along (see [`super::ModelInput`]).
pub struct PlanStart<'a> {
    /// `[B, 5]` (x, y, heading, vx, vy).
    pub ego_state: &'a Tensor<2>,
    /// `[B, R, 3]`.
    pub route: &'a Tensor<3>,
    /// `[B, 1]`.
    pub route_offset: &'a Tensor<2>,
    /// Station spacing of `route`, m.
    pub route_step_m: f32,
}

impl PlanStart<'_> {
    /// The poses `[B, K, S, 3]` of `actions` `[B, K, S, 2]` in `cfg.frame`.
    pub fn integrate(&self, actions: Tensor<4>, cfg: &PlanConfig) -> Tensor<4> {
        match cfg.frame {
            PlanFrame::Unicycle => integrate_unicycle(actions, self.ego_state.clone(), cfg),
            PlanFrame::Route => integrate_route(
                actions,
                self.ego_state.clone(),
                self.route.clone(),
                self.route_offset.clone(),
                self.route_step_m,
                cfg,
            ),
        }
    }
}

/// Plans and scores of all modes.
#[derive(Debug, Clone)]
pub struct PlanOutput {
    /// `[B, K, S, 3]` (x, y, heading).
    pub plans: Tensor<4>,
    /// `[B, K]` mode logits.
    pub scores: Tensor<2>,
    /// `[B, K, S, 3]` log standard deviation of (x, y, heading) per step: the DIM head's
    /// Gaussian around `plans` (`None` for the scored-modes head).
    pub log_scale: Option<Tensor<4>>,
}

/// The planning head.
#[derive(Module, Debug)]
pub struct PlanHead {
    queries: Param<Tensor<2>>,
    self_attn: MultiHeadAttention,
    scene_attn: MultiHeadAttention,
    bev_proj: Linear,
    bev_attn: MultiHeadAttention,
    norm1: LayerNorm,
    ffn: FeedForward,
    norm2: LayerNorm,
    actions: EluMlp,
    score: EluMlp,
    // DIM head only: the per-step log scale of (x, y, heading).
    log_scale: Option<EluMlp>,
    // `plan.score_context` only: re-scores the modes (a residual on `score`'s logits).
    score_context: Option<ScoreContext>,
    steps: usize,
}

/// What the score-context head reads beside the plan head's own tensors (see
/// [`ScoreContextInput`]).
pub struct SceneForScores<'a> {
    /// Route lanes `[B, L, P, F]`.
    pub lanes: &'a Tensor<4>,
    /// `[B, L, P]`.
    pub lanes_mask: &'a Tensor<3>,
    /// Occupancy logits `[B, 4, 5, H, W]`.
    pub occupancy: &'a Tensor<5>,
    /// Agent histories `[B, A, T, F_agent]`.
    pub agents: &'a Tensor<4>,
    /// `[B, A, T]`.
    pub agents_mask: &'a Tensor<3>,
}

impl PlanHead {
    /// Builds the head; its width is `vector.d_model`.
    pub fn new(cfg: &OpgpConfig, device: &Device) -> Self {
        let (p, d) = (&cfg.plan, cfg.vector.d_model);
        let bev_c = cfg.stage_channels(cfg.visual.depths.len() - 1);
        let steps = cfg.input.future_steps;
        Self {
            queries: Initializer::Normal { mean: 0.0, std: 1.0 }.init([p.modes, d], device),
            self_attn: mha(d, p.heads, cfg.dropout, device),
            scene_attn: mha(d, p.heads, cfg.dropout, device),
            bev_proj: LinearConfig::new(bev_c, d).init(device),
            bev_attn: mha(d, p.heads, cfg.dropout, device),
            norm1: LayerNormConfig::new(d).init(device),
            ffn: FeedForward::new(d, p.ff_dim, cfg.dropout, device),
            norm2: LayerNormConfig::new(d).init(device),
            actions: EluMlp::new(d, p.head_hidden, 2 * steps, cfg.dropout, device),
            score: EluMlp::new(d, p.head_hidden, 1, cfg.dropout, device),
            log_scale: (p.head == PlanHeadKind::Dim)
                .then(|| EluMlp::new(d, p.head_hidden, 3 * steps, cfg.dropout, device)),
            score_context: p.score_context.then(|| ScoreContext::new(cfg, device)),
            steps,
        }
    }

    /// This head with a freshly initialised score-context head (for `opgp train --init`
    /// from a network trained without one).
    pub fn with_fresh_score_context(mut self, cfg: &OpgpConfig, device: &Device) -> Self {
        self.score_context = Some(ScoreContext::new(cfg, device));
        self
    }

    /// This head with only the score-context head's parameters requiring gradients.
    pub fn train_only_score_context(self) -> Self {
        let mut head = self.no_grad();
        head.score_context = head.score_context.map(|s| s.set_require_grad(true));
        head
    }

    /// Whether the head carries a score-context head.
    pub fn has_score_context(&self) -> bool {
        self.score_context.is_some()
    }

    /// # Shapes
    /// - scene: tokens `[B, N, d]` + padding `[B, N]`; bev: `[B, r, r, C_last]`
    /// - start: see [`PlanStart`]
    /// - output: plans `[B, K, S, 3]`, scores `[B, K]`
    pub fn forward(
        &self,
        scene: &SceneEncoding,
        bev: Tensor<4>,
        start: PlanStart<'_>,
        for_scores: SceneForScores<'_>,
        cfg: &PlanConfig,
    ) -> PlanOutput {
        let [b, _, d] = scene.tokens.dims();
        let [_, r, _, c] = bev.dims();
        let k = self.queries.dims()[0];
        let q: Tensor<3> = self.queries.val().unsqueeze_dim::<3>(0).expand([b, k, d]);
        let sa = self.self_attn.forward(MhaInput::self_attn(q.clone())).context;
        let scene_in = MhaInput::new(sa.clone(), scene.tokens.clone(), scene.tokens.clone())
            .mask_pad(scene.pad.clone());
        let cross = self.scene_attn.forward(scene_in).context;
        let bev = gelu(self.bev_proj.forward(bev.reshape([b, r * r, c])));
        let bev = self.bev_attn.forward(MhaInput::new(sa, bev.clone(), bev)).context;
        let h = self.norm1.forward(cross + bev + q);
        let h = self.norm2.forward(h.clone() + self.ffn.forward(h));
        let actions = self.actions.forward(h.clone()).reshape([b, k, self.steps, 2]);
        let log_scale =
            self.log_scale.as_ref().map(|m| m.forward(h.clone()).reshape([b, k, self.steps, 3]));
        let scores = self.score.forward(h.clone()).reshape([b, k]);
        let plans = start.integrate(actions, cfg);
        let scores = match &self.score_context {
            None => scores,
            Some(head) => head.forward(ScoreContextInput {
                query: h,
                scores,
                plans: plans.clone(),
                ego_state: start.ego_state.clone(),
                lanes: for_scores.lanes,
                lanes_mask: for_scores.lanes_mask,
                occupancy: for_scores.occupancy,
                agents: for_scores.agents,
                agents_mask: for_scores.agents_mask,
                steps_per_second: (1.0 / cfg.dt).round() as usize,
            }),
        };
        PlanOutput { plans, scores, log_scale }
    }
}
