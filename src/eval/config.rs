//! [`EvalConfig`]: every number of the evaluation protocol, with its source.

use serde::{Deserialize, Serialize};

/// Evaluation protocol (TOML/JSON via serde; missing fields take the defaults below). Partial
/// results record it, and `opgp merge` refuses parts made with different values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// A collision needs more than this many occupied ground-truth cells under the ego box at
    /// one of t = 1..5 s. Default 3 (code, `metric.py`).
    pub collision_min_cells: usize,
    /// Added to the SDC's logged length and width for the collision box, metres. Default
    /// (1.0, 0.5): the code's fixed box is 5.286 + 1 by 2.332 + 0.5, the Waymo SDC's size plus
    /// these margins; we add them to the scene's own SDC size.
    pub collision_margin_m: [f32; 2],
    /// SDC length and width for the collision rules where the scene's logged size is
    /// missing, zero, negative or not finite, metres. Default (5.286, 2.332): the Waymo SDC's
    /// size, the fixed box the published metric code uses for every scene. Such scenes are
    /// counted in `sdc_size_defaulted`.
    pub default_sdc_size_m: [f32; 2],
    /// Remove the SDC's own cells from the observed targets of Table II. Default true: the
    /// network is trained on ego-masked targets (`model::loss`). The released metric code does
    /// not mask Table II. (The collision check always masks them, as the code does: the ego
    /// cannot collide with itself.)
    pub mask_ego_occupancy: bool,
    /// Speed limit for the refiner's progress cost where the route has none at or ahead of the
    /// ego, as a factor on the current speed. Default 1.0 (keep the current speed: neutral).
    /// The paper is silent; the released code computes the limit but never uses it.
    pub fallback_speed_limit_factor: f32,
    /// Scenes kept where refinement moved the plan most (for `--render-worst`). Default 16.
    pub keep_most_changed: usize,
    /// Predicted occupancy probabilities below this are set to 0 before stage 2, so that a
    /// diffuse low-probability smear does not read as an obstacle in the Frenet corridor.
    /// Default 0.3, the threshold the published planner applies to its cells (it then treats
    /// cells as occupied or free; we keep the probability above the threshold). 0 disables.
    pub occupancy_threshold: f32,
    /// Flow-warp a network's occupancy before stage 2 ([`super::stage2::flow_warped`], the
    /// released code's test-time `flow_warp`). Default true. Table II scores the network's
    /// own output either way: the paper's Table II comes from the unwarped validation path
    /// (OPGP-REFERENCE §7.2). A model without a flow head is never warped.
    pub flow_warp: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            collision_min_cells: 3,
            collision_margin_m: [1.0, 0.5],
            default_sdc_size_m: [5.286, 2.332],
            mask_ego_occupancy: true,
            fallback_speed_limit_factor: 1.0,
            keep_most_changed: 16,
            occupancy_threshold: 0.3,
            flow_warp: true,
        }
    }
}

impl EvalConfig {
    /// Checks the values that would make the run meaningless.
    pub fn validate(&self) -> Result<(), super::EvalError> {
        let bad = |m: &str| Err(super::EvalError::Config(m.to_string()));
        if self.collision_margin_m.iter().any(|m| !m.is_finite() || *m < 0.0) {
            return bad("collision_margin_m must be finite and >= 0");
        }
        if self.default_sdc_size_m.iter().any(|m| !m.is_finite() || *m <= 0.0) {
            return bad("default_sdc_size_m must be finite and > 0");
        }
        if !(0.0..=1.0).contains(&self.occupancy_threshold) {
            return bad("occupancy_threshold must be in [0, 1]");
        }
        if !(self.fallback_speed_limit_factor.is_finite()
            && self.fallback_speed_limit_factor >= 0.0)
        {
            return bad("fallback_speed_limit_factor must be finite and >= 0");
        }
        Ok(())
    }
}
