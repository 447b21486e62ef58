//! [`RefinerConfig`]: every number of the stage-2 refiner, with its default and where it comes
//! from (paper, released code, or this project, with the reason when we differ).
//!
//! The GPU kernels receive these values through [`crate::refine::layout::FrenetParams`] and
//! [`crate::refine::layout::GnParams`]; [`RefinerConfig::frenet_params`] and
//! [`RefinerConfig::gn_params`] are the only places that copy them over.

use serde::{Deserialize, Serialize};

use crate::refine::RefineError;
use crate::refine::layout::{FrenetParams, GnParams};
use crate::shapes::{GRID_SIZE, N_FRAMES, N_PRED_FRAMES, N_STEPS, PIXELS_PER_M, SDC_COL, SDC_ROW};

/// Configuration of the occupancy-guided Frenet refiner (TOML/JSON via serde; missing fields
/// take the defaults below).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefinerConfig {
    /// Stations along the reference route, S. Default 1000 (paper). The released code uses
    /// 1200 points of which 200 lie behind the ego; only stations ahead matter for the costs.
    pub n_stations: u32,
    /// Station spacing in metres. Default 0.1 (paper and code: cubic spline sampled every 0.1 m).
    pub station_spacing_m: f32,
    /// Lateral cells of the Frenet corridor, D. Default 20 (paper; the code uses 60).
    pub n_lateral: u32,
    /// Half-width of the corridor beyond half the ego's width, metres: the D cells span the
    /// ego's width plus twice this. Default 0.25, so the corridor is the collision box of the
    /// published metric (SDC width + 0.5 m; ±1.42 m for the Waymo SDC's 2.33 m). Measured with
    /// logged (oracle) occupancy on the dev split (`opgp eval --occupancy oracle`, 1,000
    /// scenes): this corridor collides in 3.6 % of scenes (Vanilla-IL 10.3 %), the published
    /// code's ±3.1 m (margin 1.93 m) in 14.4 % with jerk 55 m/s³: it reaches into the
    /// neighbouring lanes (3.6 m wide), so passing traffic reads as an obstacle. (An earlier
    /// patch measured ±0.95 m and ±1.4 m alike, 4.4-4.5 %, on 1,000 other held-out scenes.)
    pub corridor_margin_m: f32,
    /// ε: a station is confident, and can start the safety cost, when its column mass C(i)
    /// (the sum of the corridor's D cells, each an occupancy in [0, 1]) exceeds it. Default
    /// 2.0: a 0.625 m pixel spans about four 0.15 m cells, so this is one pixel at
    /// probability ≈ 0.5, or two fifths of the corridor fully occupied. (The code thresholds
    /// cells at 0.3.) Chosen on the dev split (1,000 scenes) with the bundled model's
    /// occupancy: OPGP collides in 7.8 % of scenes at 1.0, 5.2 % at 2.0, 5.6 % at 3.0 and
    /// 6.3 % at 4.0 (Vanilla-IL 8.6 %). At 1.0 the faint mass the network spreads over a
    /// junction stops the plan, and the logged followers, who do not react, run into it; with
    /// the logged occupancy ε is immaterial (2.1 % at 1.0 and 2.0; docs/EVALUATION.md).
    pub epsilon: f32,
    /// Gap the ego front keeps to the first occupied station, metres. Default 1.0 (ours: the
    /// paper has none; the code uses a 5 m radius around the ego centre).
    pub safety_margin_m: f32,
    /// Extra distance added to the margin inside the cost, metres. Default 0.3. The safety cost
    /// is soft and the station grid quantises the obstacle's edge to one station, so the hinge
    /// starts this much earlier for the promised gap (`safety_margin_m`) to hold.
    pub safety_slack_m: f32,
    /// Time headway added to the safety margin, seconds: the gap grows by this times the ego's
    /// current speed along the route (IDM's s₀ + v·T, with v the speed now, so the offset stays
    /// a constant of the problem and the Jacobian keeps its form). Default 0.0 (the paper keeps
    /// a fixed gap). Dev split, bundled model: OPGP collisions 5.2 % at 0, 7.1 % at 0.5, 11.1 %
    /// at 1.0 (L2@1s 0.33 → 0.78 → 2.06 m): a leader already closer than the headway is braked
    /// for at once, and the logged followers run into the ego (box rule rear-end 25 → 40 → 77).
    pub safety_headway_s: f32,
    /// Gap kept to occupancy *behind* the planned rear, metres (ours, not in the paper): the
    /// safety cost also counts confident mass within this distance behind the planned rear,
    /// penetration measured from the window's far end, so a follower the prediction shows
    /// closing in pushes the plan forward. 0 (the default) turns it off. Only mass that
    /// enters the stretch the ego has left counts: stations start at the ego's position now.
    /// The window ends where the obstacle ahead starts, so no station counts in both (between
    /// frames the planned rear can pass that start). Dev split: with the bundled model's
    /// occupancy 5 m changes no collision (52 of 1,000 either way; with the vehicle threshold
    /// at 0.1 or 0.2 too, 6.3 / 5.6 % with and without it: the followers the network predicts
    /// into the ego seem to stay behind its current position, where no station reaches);
    /// with the logged occupancy 5 m cuts grid-rule collisions 21 → 8 (weight 1) or 13 (0.1),
    /// box-rule rear-end ones 19 → 6 or 9, while the at-fault ones rise 25 → 30 or 34 (jerk
    /// 1.2 → 5.9 or 3.4 m/s³, L2@5s 4.45 → 4.28 m). Off: it moves nothing the network predicts.
    pub rear_margin_m: f32,
    /// Weight of the rear window relative to the front's inside the safety residual. Default
    /// 1.0.
    pub rear_weight: f32,
    /// Gap the ego front keeps to a red light's stop line, metres. Default 1.0 (the code stops
    /// the ego *centre* 3 m before the line, which leaves the bumper ≈ 0.6 m past it).
    pub red_light_margin_m: f32,
    /// Extra distance added to the red-light margin inside the cost, metres. Default 0.3, as
    /// `safety_slack_m`: the hinge is soft, so it starts this much earlier for the promised
    /// gap (`red_light_margin_m`) to hold against the pull of imitation and progress.
    pub red_light_slack_m: f32,
    /// Time between occupancy frames, seconds. Default 1.0 (paper: frames at t = 0..5 s).
    pub frame_dt_s: f32,
    /// Plan step, seconds. Default 0.1 (paper).
    pub dt_s: f32,
    /// Weight of the progress residual ṡ − v_limit. Default 0.1 (the paper has the term, the
    /// code none). Small, so that imitation and safety dominate: where the network plan slows
    /// below the limit it usually slows for something, and progress pulls the refined plan
    /// past it. Chosen on the dev split (1,000 scenes, bundled model): OPGP collides in 9.7 %
    /// of scenes at 0.1 and 10.3 % at 0.2; with oracle occupancy 3.6 % and 3.3 %
    /// (docs/EVALUATION.md).
    pub w_progress: f32,
    /// Weight of the longitudinal acceleration residual s̈. Default 0.2 (paper; code has none).
    pub w_accel: f32,
    /// Weight of the longitudinal jerk residual s⃛. Default 0.05 (paper; code has none).
    pub w_jerk: f32,
    /// Weight of the lateral acceleration residual d̈. Default 0.5 (paper; code has none).
    pub w_lat_accel: f32,
    /// Weight of the route residual d (stay on the reference line). Default 0.3 (paper).
    pub w_route: f32,
    /// Weight of the red-light residual. Default 10 (code).
    pub w_red_light: f32,
    /// Weight of the occupancy-safety residual. Default 10 (code).
    pub w_safety: f32,
    /// Weight of imitation of the network plan along the route, s_k − ŝ_k. Default 1 (code).
    pub w_imitation_s: f32,
    /// Weight of imitation of the network plan across the route, d_k − d̂_k. Default 1 (code).
    pub w_imitation_d: f32,
    /// Weight of the no-reverse residual min(ṡ, 0). Default 10. Ours: the code clamps ṡ ≥ 0 in
    /// some costs and not others (bug 15); a residual keeps the Jacobian honest instead.
    pub w_reverse: f32,
    /// Gauss-Newton iterations at most. Default 50 (code).
    pub max_iterations: u32,
    /// Initial Marquardt damping λ (H_ii ← H_ii·(1 + λ)). Default 1e-3. The code has no damping
    /// (step size 0.3 instead); damping with accept/reject makes every accepted step lower the cost.
    pub lambda_init: f32,
    /// Factor on λ after a rejected step. Default 10.
    pub lambda_up: f32,
    /// Factor on λ after an accepted step. Default 0.3.
    pub lambda_down: f32,
    /// Lower bound of λ. Default 1e-7.
    pub lambda_min: f32,
    /// λ above this ends the solve as [`crate::refine::Termination::Stalled`]: no descent left
    /// at f32 precision; the best iterate is returned. Default 1e8.
    pub lambda_max: f32,
    /// Relative cost decrease below which an accepted step (or the predicted decrease of the
    /// next damped step, before it is tried) counts as converged. Default 1e-5 (the code uses
    /// an absolute error tolerance of 1e-2 on ½‖r‖²). The predicted test ends the solves that
    /// would otherwise reject steps until the damping runs out (`Stalled`).
    pub cost_tol_rel: f32,
    /// Absolute cost decrease below which an accepted step counts as converged. Default 1e-6.
    pub cost_tol_abs: f32,
    /// Infinity norm of Jᵀr below which a subsystem counts as converged. Default 1e-5.
    pub grad_tol: f32,
}

impl Default for RefinerConfig {
    fn default() -> Self {
        Self {
            n_stations: 1000,
            station_spacing_m: 0.1,
            n_lateral: 20,
            corridor_margin_m: 0.25,
            epsilon: 2.0,
            safety_margin_m: 1.0,
            safety_slack_m: 0.3,
            safety_headway_s: 0.0,
            rear_margin_m: 0.0,
            rear_weight: 1.0,
            red_light_margin_m: 1.0,
            red_light_slack_m: 0.3,
            frame_dt_s: 1.0,
            dt_s: 0.1,
            w_progress: 0.1,
            w_accel: 0.2,
            w_jerk: 0.05,
            w_lat_accel: 0.5,
            w_route: 0.3,
            w_red_light: 10.0,
            w_safety: 10.0,
            w_imitation_s: 1.0,
            w_imitation_d: 1.0,
            w_reverse: 10.0,
            max_iterations: 50,
            lambda_init: 1e-3,
            lambda_up: 10.0,
            lambda_down: 0.3,
            lambda_min: 1e-7,
            lambda_max: 1e8,
            cost_tol_rel: 1e-5,
            cost_tol_abs: 1e-6,
            grad_tol: 1e-5,
        }
    }
}

impl RefinerConfig {
    /// Checks every field; returns the first bad one.
    pub fn validate(&self) -> Result<(), RefineError> {
        let bad = |field: &'static str, reason: &str| {
            Err(RefineError::Config { field, reason: reason.to_string() })
        };
        if self.n_stations < 2 || self.n_stations > 100_000 {
            return bad("n_stations", "must be in 2..=100000");
        }
        if self.n_lateral == 0 || self.n_lateral > 1024 {
            return bad("n_lateral", "must be in 1..=1024");
        }
        if self.max_iterations == 0 || self.max_iterations > 10_000 {
            return bad("max_iterations", "must be in 1..=10000");
        }
        let positive = [
            ("station_spacing_m", self.station_spacing_m),
            ("frame_dt_s", self.frame_dt_s),
            ("dt_s", self.dt_s),
            ("lambda_init", self.lambda_init),
            ("lambda_min", self.lambda_min),
            ("lambda_max", self.lambda_max),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, "must be finite and > 0");
            }
        }
        let non_negative = [
            ("epsilon", self.epsilon),
            ("corridor_margin_m", self.corridor_margin_m),
            ("safety_margin_m", self.safety_margin_m),
            ("safety_slack_m", self.safety_slack_m),
            ("safety_headway_s", self.safety_headway_s),
            ("rear_margin_m", self.rear_margin_m),
            ("rear_weight", self.rear_weight),
            ("red_light_margin_m", self.red_light_margin_m),
            ("red_light_slack_m", self.red_light_slack_m),
            ("w_progress", self.w_progress),
            ("w_accel", self.w_accel),
            ("w_jerk", self.w_jerk),
            ("w_lat_accel", self.w_lat_accel),
            ("w_route", self.w_route),
            ("w_red_light", self.w_red_light),
            ("w_safety", self.w_safety),
            ("w_imitation_s", self.w_imitation_s),
            ("w_imitation_d", self.w_imitation_d),
            ("w_reverse", self.w_reverse),
            ("cost_tol_rel", self.cost_tol_rel),
            ("cost_tol_abs", self.cost_tol_abs),
            ("grad_tol", self.grad_tol),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, "must be finite and >= 0");
            }
        }
        if !(self.lambda_up > 1.0 && self.lambda_up.is_finite()) {
            return bad("lambda_up", "must be > 1");
        }
        if !(self.lambda_down > 0.0 && self.lambda_down < 1.0) {
            return bad("lambda_down", "must be in (0, 1)");
        }
        if self.lambda_min > self.lambda_max {
            return bad("lambda_min", "must not exceed lambda_max");
        }
        if (self.dt_s * N_STEPS as f32) > self.frame_dt_s * N_PRED_FRAMES as f32 + 1e-3 {
            return bad("dt_s", "the plan must not outlast the last occupancy frame");
        }
        Ok(())
    }

    /// Parameters of `frenet_gather` and `occupancy_cost` for `n_problems` problems starting at
    /// problem `problem_offset` of the batch.
    pub fn frenet_params(&self, n_problems: u32, problem_offset: u32) -> FrenetParams {
        FrenetParams {
            n_problems,
            problem_offset,
            n_stations: self.n_stations,
            n_lateral: self.n_lateral,
            station_spacing_m: self.station_spacing_m,
            grid_size: GRID_SIZE,
            n_frames: N_FRAMES as u32,
            pixels_per_m: PIXELS_PER_M,
            sdc_row: SDC_ROW,
            sdc_col: SDC_COL,
            epsilon: self.epsilon,
            _pad: 0,
        }
    }

    /// Spacing of the corridor's lateral cells for an ego of `width` metres: D cells over the
    /// width plus twice [`Self::corridor_margin_m`].
    pub fn lateral_spacing(&self, width: f32) -> f32 {
        (width + 2.0 * self.corridor_margin_m) / (self.n_lateral.max(2) - 1) as f32
    }

    /// Parameters of `gauss_newton` for `n_problems` problems, at most `max_iterations`.
    pub fn gn_params(&self, n_problems: u32) -> GnParams {
        GnParams {
            n_problems,
            max_iterations: self.max_iterations,
            n_stations: self.n_stations,
            n_frames: N_FRAMES as u32,
            dt: self.dt_s,
            frame_dt: self.frame_dt_s,
            station_spacing_m: self.station_spacing_m,
            safety_offset_m: self.safety_margin_m + self.safety_slack_m,
            safety_headway_s: self.safety_headway_s,
            rear_margin_m: self.rear_margin_m,
            rear_weight: self.rear_weight,
            w_progress: self.w_progress,
            w_accel: self.w_accel,
            w_jerk: self.w_jerk,
            w_lat_accel: self.w_lat_accel,
            w_route: self.w_route,
            w_red_light: self.w_red_light,
            w_safety: self.w_safety,
            w_imitation_s: self.w_imitation_s,
            w_imitation_d: self.w_imitation_d,
            w_reverse: self.w_reverse,
            red_light_offset_m: self.red_light_margin_m + self.red_light_slack_m,
            lambda_init: self.lambda_init,
            lambda_up: self.lambda_up,
            lambda_down: self.lambda_down,
            lambda_min: self.lambda_min,
            lambda_max: self.lambda_max,
            cost_tol_rel: self.cost_tol_rel,
            cost_tol_abs: self.cost_tol_abs,
            grad_tol: self.grad_tol,
            phase: 0,
            _pad: 0,
        }
    }
}
