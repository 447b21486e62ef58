//! Training losses (OPGP-REFERENCE.md §5): per-class sigmoid focal loss on the occupancy
//! logits (torchvision semantics), smooth-L1 on the backward flow where it exists, and the
//! imitation loss — winner-take-all smooth-L1 on (x, y, heading) plus a label-smoothed
//! cross-entropy that teaches the scores which mode won.
//!
//! Fixed relative to the released code: the heading target is the heading (the loader fed
//! vy, §13 #6) and the heading error is wrapped to (−π, π] ([`wrap_angle`]), invalid future
//! steps are left out, and the flow normaliser is never zero. The DIM baseline's head is
//! trained by a Gaussian negative log-likelihood instead ([`gaussian_nll`]). Configurable beyond it
//! ([`LossConfig`]): each class's focal loss normalised by its positive cells instead of all
//! cells, and the score cross-entropy taught the min-FDE mode instead of the plan winner.

use burn::tensor::activation::{log_sigmoid, log_softmax, sigmoid, softmax};
use burn::tensor::{Int, Tensor};

use super::OpgpOutput;
use super::config::{LossConfig, OccupancyNormalisation, ScoreTarget};
use super::input::ModelTargets;

/// Smooth-L1 (Huber, β = 1) elementwise: `0.5 d²` for |d| < 1, `|d| − 0.5` otherwise.
pub fn smooth_l1<const D: usize>(diff: Tensor<D>) -> Tensor<D> {
    let a = diff.abs();
    let quad = a.clone().lower_elem(1.0);
    let lin = a.clone().sub_scalar(0.5);
    lin.mask_where(quad, a.square().mul_scalar(0.5))
}

/// Sigmoid focal loss elementwise (torchvision `sigmoid_focal_loss`, no reduction):
/// `α_t · (1 − p_t)^γ · BCE(x, t)` with `p_t = p t + (1 − p)(1 − t)` and
/// `α_t = α t + (1 − α)(1 − t)`; α < 0 disables the α weighting.
pub fn focal_loss<const D: usize>(
    logits: Tensor<D>,
    targets: Tensor<D>,
    alpha: f32,
    gamma: f32,
) -> Tensor<D> {
    let p = sigmoid(logits.clone());
    // BCE with logits, stable: −t·log σ(x) − (1 − t)·log σ(−x).
    let ce = (targets.clone() * log_sigmoid(logits.clone())
        + targets.clone().neg().add_scalar(1.0) * log_sigmoid(logits.neg()))
    .neg();
    let p_t = p.clone() * targets.clone()
        + (p.neg().add_scalar(1.0)) * (targets.clone().neg().add_scalar(1.0));
    let one_minus = (p_t.neg().add_scalar(1.0)).clamp_min(0.0);
    let modulator = if gamma == 1.0 { one_minus } else { one_minus.powf_scalar(gamma) };
    let loss = ce * modulator;
    if alpha < 0.0 {
        return loss;
    }
    let alpha_t =
        targets.clone().mul_scalar(alpha) + (targets.neg().add_scalar(1.0)).mul_scalar(1.0 - alpha);
    loss * alpha_t
}

/// Index of the winning mode per sample: argmin over modes of
/// `ADE + fde_weight · FDE` on (x, y) (valid steps only; FDE at the last step).
///
/// # Shapes
/// - plans: `[B, K, S, 3]`, gt: `[B, S, 5]`, valid: `[B, S]`
/// - output: `[B]`
pub fn winner_take_all(
    plans: Tensor<4>,
    gt: Tensor<3>,
    valid: Tensor<2>,
    fde_weight: f32,
) -> Tensor<1, Int> {
    let [b, k, s, _] = plans.dims();
    let gt_xy = gt.narrow(2, 0, 2).unsqueeze_dim::<4>(1);
    let d = (plans.detach().narrow(3, 0, 2) - gt_xy).square().sum_dim(3).sqrt().reshape([b, k, s]);
    let v = valid.unsqueeze_dim::<3>(1);
    let ade = (d.clone() * v.clone()).sum_dim(2).reshape([b, k])
        / v.clone().sum_dim(2).clamp_min(1.0).reshape([b, 1]);
    let fde = (d * v).narrow(2, s - 1, 1).reshape([b, k]);
    (ade + fde.mul_scalar(fde_weight)).argmin(1).reshape([b])
}

/// An angle difference wrapped to (−π, π]: `d − 2π·⌈(d − π) / 2π⌉`. The multiple of 2π is a
/// constant of the graph (it is piecewise constant), so the gradient is 1 everywhere.
pub fn wrap_angle<const D: usize>(d: Tensor<D>) -> Tensor<D> {
    let two_pi = std::f32::consts::TAU;
    let turns = d.clone().sub_scalar(std::f32::consts::PI).div_scalar(two_pi).ceil().detach();
    d - turns.mul_scalar(two_pi)
}

/// A (x, y, heading) difference `[B, S, 3]` with its heading wrapped ([`wrap_angle`]).
fn wrap_heading(diff: Tensor<3>) -> Tensor<3> {
    Tensor::cat(vec![diff.clone().narrow(2, 0, 2), wrap_angle(diff.narrow(2, 2, 1))], 2)
}

/// The final displacement error on (x, y) of every mode: the error at the last valid future
/// step (step 0 when none is valid), detached.
///
/// # Shapes
/// - plans: `[B, K, S, 3]`, gt: `[B, S, 5]`, valid: `[B, S]`
/// - output: `[B, K]`
pub fn final_displacement(plans: Tensor<4>, gt: Tensor<3>, valid: Tensor<2>) -> Tensor<2> {
    let [b, k, s, _] = plans.dims();
    let device = plans.device();
    let steps = Tensor::<1, Int>::arange(1..s as i64 + 1, &device).float().reshape([1, s]);
    let last = (valid * steps).argmax(1).reshape([b, 1, 1]).expand([b, k, 1]);
    let gt_xy = gt.narrow(2, 0, 2).unsqueeze_dim::<4>(1);
    let d = (plans.detach().narrow(3, 0, 2) - gt_xy).square().sum_dim(3).reshape([b, k, s]);
    d.gather(2, last).reshape([b, k]).sqrt()
}

/// Index of the mode with the smallest final displacement error per sample
/// ([`final_displacement`]).
///
/// # Shapes
/// - plans: `[B, K, S, 3]`, gt: `[B, S, 5]`, valid: `[B, S]`
/// - output: `[B]`
pub fn min_fde_mode(plans: Tensor<4>, gt: Tensor<3>, valid: Tensor<2>) -> Tensor<1, Int> {
    let b = plans.dims()[0];
    final_displacement(plans, gt, valid).argmin(1).reshape([b])
}

/// The individual loss terms (weighted) and their sum.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// Sum of all terms; what training back-propagates. `[1]`
    pub total: Tensor<1>,
    /// `occupancy_weight · (mean focal of the observed classes + focal of the occluded class)`.
    pub occupancy: Tensor<1>,
    /// `flow_weight · flow smooth-L1` (zero without flow head or target).
    pub flow: Tensor<1>,
    /// `plan_weight · (smooth-L1 over all steps + keypoint_weight · smooth-L1 at the keypoints)`.
    pub plan: Tensor<1>,
    /// `score_weight · cross-entropy(scores, winner)`.
    pub score: Tensor<1>,
}

impl LossTerms {
    /// (total, occupancy, flow, plan, score) as one `[5]` tensor, detached from the graph,
    /// so that they travel to the host in one readback (with more scalars if the caller
    /// concatenates them).
    pub fn stacked(&self) -> Tensor<1> {
        let terms = [&self.total, &self.occupancy, &self.flow, &self.plan, &self.score];
        Tensor::cat(terms.iter().map(|t| (*t).clone().detach()).collect(), 0)
    }

    /// (total, occupancy, flow, plan, score) read back as f32, in one readback (NaN where
    /// they cannot be read as f32).
    pub fn values(&self) -> [f32; 5] {
        let v = self.stacked().into_data().try_to_vec::<f32>().unwrap_or_default();
        std::array::from_fn(|i| v.get(i).copied().unwrap_or(f32::NAN))
    }
}

/// Sum over all elements, reducing one axis at a time (whole-tensor reductions over
/// > 65,536 elements are wrong on lavapipe, docs/DEVELOPMENT.md "GPU facts").
fn sum_5d(x: Tensor<5>) -> Tensor<1> {
    let [a, b, c, d, e] = x.dims();
    x.reshape([a * b * c, d * e]).sum_dim(1).sum_dim(0).reshape([1])
}

/// Occupancy focal loss, weighted: per class reduced as `cfg.occupancy_normalisation` says
/// (each class's sum over `den`, [`LossDenominators::occupancy`]), then
/// `occupancy_weight · (mean of the observed classes + the occluded class)`.
fn occupancy_loss(
    logits: Tensor<5>,
    targets: &ModelTargets,
    cfg: &LossConfig,
    den: &Tensor<1>,
) -> Tensor<1> {
    let k = logits.dims()[1];
    let not_ego = not_ego(targets);
    let target = targets.occupancy.clone() * not_ego.clone();
    let per_class: Vec<Tensor<1>> = (0..k)
        .map(|c| {
            let l = focal_loss(
                logits.clone().narrow(1, c, 1),
                target.clone().narrow(1, c, 1),
                cfg.focal_alpha[c],
                cfg.focal_gamma,
            );
            let l = if cfg.exclude_ego_cells { l * not_ego.clone() } else { l };
            sum_5d(l) / den.clone().narrow(0, c, 1)
        })
        .collect();
    let observed = Tensor::cat(per_class[..k - 1].to_vec(), 0).mean_dim(0);
    (observed + per_class[k - 1].clone()).mul_scalar(cfg.occupancy_weight)
}

/// `1 − ego mask`, `[B, 1, T, H, W]`: the cells the occupancy loss may count.
fn not_ego(targets: &ModelTargets) -> Tensor<5> {
    (targets.ego_mask.clone().neg().add_scalar(1.0)).unsqueeze_dim(1)
}

/// Cells with a flow target, `[B, 1, T, H, W]` (1 where the target is non-zero).
fn flow_exists(target: Tensor<5>) -> Tensor<5> {
    target.abs().sum_dim(1).greater_elem(0.0).float()
}

/// The denominators of every batch-normalised loss term, from a batch's targets: each term
/// is a sum over the batch divided by one of these. A batch split into parts (data-parallel
/// training, [`crate::train::batch_gradients`]) gives each part the whole batch's
/// denominators ([`opgp_loss_with`]), so the parts' losses and gradients add up to the whole
/// batch's, whatever the split.
#[derive(Debug, Clone)]
pub struct LossDenominators {
    /// Per occupancy class `[K]`: its positive cells (`positives`), the cells outside the ego
    /// (`mean` with `exclude_ego_cells`) or all cells (`mean`), at least 1.
    pub occupancy: Tensor<1>,
    /// `[1]`: cells with a flow target, at least 1 (1 without a flow target).
    pub flow: Tensor<1>,
    /// `[1]`: valid future (step, coordinate) pairs, at least 1.
    pub plan: Tensor<1>,
    /// `[1]`: valid (keypoint step, coordinate) pairs, at least 1 (1 without keypoints).
    pub keypoints: Tensor<1>,
    /// `[1]`: samples (the score cross-entropy is a mean over them).
    pub samples: Tensor<1>,
}

impl LossDenominators {
    /// The denominators of `targets` as one batch.
    pub fn of(targets: &ModelTargets, cfg: &LossConfig) -> Self {
        let device = targets.occupancy.device();
        let [b, k, t, h, w] = targets.occupancy.dims();
        let not_ego = not_ego(targets);
        let occupancy = match (cfg.occupancy_normalisation, cfg.exclude_ego_cells) {
            (OccupancyNormalisation::Positives, _) => {
                let target = targets.occupancy.clone() * not_ego;
                let per: Vec<Tensor<1>> =
                    (0..k).map(|c| sum_5d(target.clone().narrow(1, c, 1))).collect();
                Tensor::cat(per, 0)
            }
            (OccupancyNormalisation::Mean, true) => sum_5d(not_ego).repeat_dim(0, k),
            (OccupancyNormalisation::Mean, false) => {
                Tensor::full([k], (b * t * h * w) as f32, &device)
            }
        }
        .clamp_min(1.0);
        let flow = match &targets.flow {
            Some(f) => sum_5d(flow_exists(f.clone())).clamp_min(1.0),
            None => Tensor::ones([1], &device),
        };
        let valid = targets.ego_future_valid.clone();
        let plan = valid_pairs(valid.clone());
        let keypoints = if cfg.keypoint_steps.is_empty() {
            Tensor::ones([1], &device)
        } else {
            valid_pairs(valid.select(1, keypoint_index(cfg, &device)))
        };
        Self { occupancy, flow, plan, keypoints, samples: Tensor::full([1], b as f32, &device) }
    }

    /// The same denominators on `device` (a replica's).
    pub fn to_device(&self, device: &burn::tensor::Device) -> Self {
        Self {
            occupancy: self.occupancy.clone().to_device(device),
            flow: self.flow.clone().to_device(device),
            plan: self.plan.clone().to_device(device),
            keypoints: self.keypoints.clone().to_device(device),
            samples: self.samples.clone().to_device(device),
        }
    }
}

/// Valid (step, coordinate) pairs of a `[B, S]` validity mask, `[1]`, at least 1: the
/// denominator of the per-step plan losses.
fn valid_pairs(valid: Tensor<2>) -> Tensor<1> {
    valid.sum_dim(1).sum_dim(0).reshape([1]).mul_scalar(3.0).clamp_min(1.0)
}

/// The keypoint steps of `cfg` as an index tensor.
fn keypoint_index(cfg: &LossConfig, device: &burn::tensor::Device) -> Tensor<1, Int> {
    let idx: Vec<i64> = cfg.keypoint_steps.iter().map(|&i| i as i64).collect();
    Tensor::<1, Int>::from_data(
        burn::tensor::TensorData::new(idx, [cfg.keypoint_steps.len()]),
        device,
    )
}

/// Flow smooth-L1 over cells where the target flow is non-zero, per flow cell (`den`:
/// [`LossDenominators::flow`]).
fn flow_loss(flow: Tensor<5>, target: Tensor<5>, den: Tensor<1>) -> Tensor<1> {
    let exists = flow_exists(target.clone());
    let l = smooth_l1(flow * exists - target);
    sum_5d(l) / den
}

/// Imitation loss: (plan term, score term), both weighted.
fn plan_loss(
    plans: Tensor<4>,
    scores: Tensor<2>,
    targets: &ModelTargets,
    cfg: &LossConfig,
    den: &LossDenominators,
) -> (Tensor<1>, Tensor<1>) {
    let [b, k, s, _] = plans.dims();
    let device = plans.device();
    let valid = targets.ego_future_valid.clone();
    let plans_for_score = plans.clone();
    let winner = winner_take_all(
        plans.clone(),
        targets.ego_future.clone(),
        valid.clone(),
        cfg.fde_select_weight,
    );
    let index = winner.clone().reshape([b, 1, 1, 1]).expand([b, 1, s, 3]);
    let best = plans.gather(1, index).reshape([b, s, 3]);
    let gt = targets.ego_future.clone().narrow(2, 0, 3);
    let diff = best - gt;
    let diff = wrap_heading(diff);
    let err = smooth_l1(diff) * valid.unsqueeze_dim::<3>(2); // [B, S, 3]
    let mut plan_term =
        err.clone().sum_dim(2).sum_dim(1).sum_dim(0).reshape([1]) / den.plan.clone();
    if !cfg.keypoint_steps.is_empty() {
        let idx = keypoint_index(cfg, &device);
        let kp = err.select(1, idx).sum_dim(2).sum_dim(1).sum_dim(0).reshape([1]);
        plan_term = plan_term + (kp / den.keypoints.clone()).mul_scalar(cfg.keypoint_weight);
    }
    // Cross-entropy with label smoothing ε: target (1 − ε)·q + ε/K, q one-hot on the right
    // mode or (soft_min_fde) a softmax of −FDE / T.
    let eps = cfg.label_smoothing;
    let (gt, valid) = (targets.ego_future.clone(), targets.ego_future_valid.clone());
    // One mode is always right (and burn's one_hot wants 2 classes): all ones.
    let one_hot = |right: Tensor<1, Int>| {
        if k > 1 { right.one_hot::<2>(k).float() } else { Tensor::ones([b, 1], &device) }
    };
    let q = match cfg.score_target {
        ScoreTarget::Winner => one_hot(winner),
        ScoreTarget::MinFde => one_hot(min_fde_mode(plans_for_score, gt, valid)),
        ScoreTarget::SoftMinFde => {
            let fde = final_displacement(plans_for_score, gt, valid);
            softmax(fde.div_scalar(cfg.score_temperature_m).neg(), 1)
        }
    };
    let q = q.mul_scalar(1.0 - eps).add_scalar(eps / k as f32);
    let ce = (q * log_softmax(scores, 1)).sum_dim(1).sum_dim(0).reshape([1]).neg();
    let ce = ce / den.samples.clone();
    (plan_term.mul_scalar(cfg.plan_weight), ce.mul_scalar(cfg.score_weight))
}

/// Log scales are clamped to this range (σ from 0.05 to 20 m or rad) so that one badly
/// predicted step cannot make the likelihood infinite (σ → 0) or flat (σ → ∞). A clamped
/// scale gets no gradient; the range is wide enough that a trained one stays inside it.
const LOG_SCALE_RANGE: (f32, f32) = (-3.0, 3.0);

/// Gaussian negative log-likelihood of the logged future under one predicted trajectory, per
/// valid (step, coordinate), heading error wrapped:
/// `mean over valid (s, c) of  ½ (d / σ)² + log σ + ½ log 2π`, `σ = exp(clamp(log_scale))`.
/// The DIM baseline's loss (Rhinehart et al. fit a likelihood over whole trajectories; with
/// independent per-step Gaussians that likelihood is this sum).
///
/// # Shapes
/// - mean, log_scale: `[B, S, 3]`; gt: `[B, S, 5]` (x, y, heading, …); valid: `[B, S]`
/// - output: `[1]`
pub fn gaussian_nll(
    mean: Tensor<3>,
    log_scale: Tensor<3>,
    gt: Tensor<3>,
    valid: Tensor<2>,
) -> Tensor<1> {
    let n = valid_pairs(valid.clone());
    gaussian_nll_sum(mean, log_scale, gt, valid) / n
}

/// [`gaussian_nll`]'s sum over the valid (step, coordinate) pairs, before the mean.
fn gaussian_nll_sum(
    mean: Tensor<3>,
    log_scale: Tensor<3>,
    gt: Tensor<3>,
    valid: Tensor<2>,
) -> Tensor<1> {
    let diff = mean - gt.narrow(2, 0, 3);
    let diff = wrap_heading(diff);
    let log_scale = log_scale.clamp(LOG_SCALE_RANGE.0, LOG_SCALE_RANGE.1);
    let z = diff / log_scale.clone().exp();
    let half_log_tau = 0.5 * std::f32::consts::TAU.ln();
    let nll = (z.square().mul_scalar(0.5) + log_scale).add_scalar(half_log_tau);
    let nll = nll * valid.unsqueeze_dim::<3>(2);
    nll.sum_dim(2).sum_dim(1).sum_dim(0).reshape([1])
}

/// All losses of a forward pass against its targets. Without a planning head the plan and
/// score terms are zero; the DIM head's plan term is `plan_weight ·` [`gaussian_nll`] and its
/// score term zero.
pub fn opgp_loss(out: &OpgpOutput, targets: &ModelTargets, cfg: &LossConfig) -> LossTerms {
    opgp_loss_with(out, targets, cfg, &LossDenominators::of(targets, cfg))
}

/// [`opgp_loss`] with the batch-normalised terms divided by `den` instead of this batch's own
/// denominators: with the whole batch's, the losses of a batch's parts add up to the whole
/// batch's loss ([`LossDenominators`]).
pub fn opgp_loss_with(
    out: &OpgpOutput,
    targets: &ModelTargets,
    cfg: &LossConfig,
    den: &LossDenominators,
) -> LossTerms {
    let device = out.occupancy.device();
    let occupancy = occupancy_loss(out.occupancy.clone(), targets, cfg, &den.occupancy);
    let flow = match (&out.flow, &targets.flow) {
        (Some(f), Some(t)) => {
            flow_loss(f.clone(), t.clone(), den.flow.clone()).mul_scalar(cfg.flow_weight)
        }
        _ => Tensor::zeros([1], &device),
    };
    let (plan, score) = match &out.plan {
        None => (Tensor::zeros([1], &device), Tensor::zeros([1], &device)),
        Some(p) => match &p.log_scale {
            Some(log_scale) => {
                let [b, _, s, _] = p.plans.dims();
                let nll = gaussian_nll_sum(
                    p.plans.clone().narrow(1, 0, 1).reshape([b, s, 3]),
                    log_scale.clone().narrow(1, 0, 1).reshape([b, s, 3]),
                    targets.ego_future.clone(),
                    targets.ego_future_valid.clone(),
                ) / den.plan.clone();
                (nll.mul_scalar(cfg.plan_weight), Tensor::zeros([1], &device))
            }
            None => plan_loss(p.plans.clone(), p.scores.clone(), targets, cfg, den),
        },
    };
    let total = occupancy.clone() + flow.clone() + plan.clone() + score.clone();
    LossTerms { total, occupancy, flow, plan, score }
}
