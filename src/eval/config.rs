//! [`EvalConfig`]: every number of the evaluation protocol, with its source.

use serde::{Deserialize, Serialize};

use super::selection::PlanSelection;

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
    /// Stage 2 keeps the merged vehicle + occluded probability where it is at least this.
    /// Default 0.3 (code, OPGP-REFERENCE §6.2: `p0·(p0 > 0.3)`). 0 keeps everything.
    pub occupancy_threshold: f32,
    /// Pedestrian and cyclist probabilities enter stage 2 multiplied by this, where the class
    /// is present now (clamped to 1 afterwards). Default 10 (code, §6.2): their probabilities
    /// are small, and a threshold of 0.3 would drop them all.
    pub vru_gain: f32,
    /// Stage-2 occupancy below this (after the gain and the clamp) is dropped. Default 0.1
    /// (code, §6.2: `o·(o > 0.1)`).
    pub occupancy_floor: f32,
    /// What stage 2 refines against: the network's occupancy (default), or the logged future
    /// (`oracle`, `opgp eval --occupancy oracle`), which measures stage 2 alone.
    pub occupancy_source: OccupancySource,
    /// Flow-warp a network's occupancy before stage 2 ([`super::stage2::flow_warped`], the
    /// released code's test-time `flow_warp`). Default true. Table II scores the network's
    /// own output either way: the paper's Table II comes from the unwarped validation path
    /// (OPGP-REFERENCE §7.2). A model without a flow head is never warped.
    pub flow_warp: bool,
    /// Which network plan is Vanilla-IL's and stage 2's initial plan ([`PlanSelection`]).
    /// Default `top_score` (paper and code). Measured on the dev split (1,000 scenes, bundled
    /// model), `min_expected_fde` trades L2 for collisions: Vanilla-IL 5.22 → 4.12 m at 5 s
    /// (collisions 8.6 → 8.1 %), OPGP 4.73 → 3.80 m but 5.2 → 6.2 % collisions; with
    /// `assets/models/small-ranked` Vanilla-IL 3.55 → 3.39 m, OPGP 8.1 → 9.7 %.
    pub plan_selection: PlanSelection,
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
            vru_gain: 10.0,
            occupancy_floor: 0.1,
            occupancy_source: OccupancySource::Network,
            flow_warp: true,
            plan_selection: PlanSelection::default(),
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
        if !(0.0..=1.0).contains(&self.occupancy_floor) {
            return bad("occupancy_floor must be in [0, 1]");
        }
        if !(self.vru_gain.is_finite() && self.vru_gain >= 0.0) {
            return bad("vru_gain must be finite and >= 0");
        }
        if !(self.fallback_speed_limit_factor.is_finite()
            && self.fallback_speed_limit_factor >= 0.0)
        {
            return bad("fallback_speed_limit_factor must be finite and >= 0");
        }
        Ok(())
    }
}

/// What stage 2 refines against.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum OccupancySource {
    /// The network's predicted occupancy, post-processed as the published code does.
    #[default]
    Network,
    /// The logged future occupancy (every class, observed and occluded): stage 2 with perfect
    /// prediction, which separates its quality from the network's.
    Oracle,
}
