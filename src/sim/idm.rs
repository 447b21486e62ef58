//! The intelligent driver model (Treiber, Hennecke, Helbing 2000) as Waymax's
//! `IDMRoutePolicy` writes it: with a leader at gap g moving at v_l along the follower's path,
//!
//! a = a_max·[1 − (v/v₀)^δ − (s*/g)²],  s* = s₀ + max(0, v·T + v·(v − v_l) / (2·√(a_max·b))),
//!
//! and a = a_max·[1 − (v/v₀)^δ] on a free road. Gaps below 0.1 m count as 0.1 m (Waymax's
//! `_MINIMUM_LEAD_DISTANCE`).

use super::config::IdmParams;

/// Smallest gap the formula divides by, m.
pub const MIN_GAP_M: f64 = 0.1;

/// What is ahead on a follower's path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leader {
    /// Bumper-to-bumper distance along the path, m.
    pub gap_m: f64,
    /// The leader's speed along the follower's path, m/s (≥ 0; crossing traffic counts as 0).
    pub speed_mps: f64,
}

/// The desired gap s* at speed `v` behind a leader at `v_lead`, m.
pub fn desired_gap(p: &IdmParams, v: f64, v_lead: f64) -> f64 {
    let closing = v * (v - v_lead) / (2.0 * (p.max_accel_mps2 * p.comfort_decel_mps2).sqrt());
    p.min_gap_m + (v * p.time_headway_s + closing).max(0.0)
}

/// IDM acceleration at speed `v` (m/s²), behind `leader` or on a free road.
pub fn idm_accel(p: &IdmParams, v: f64, leader: Option<Leader>) -> f64 {
    let free = 1.0 - (v.max(0.0) / p.desired_speed_mps).powf(p.delta);
    match leader {
        None => p.max_accel_mps2 * free,
        Some(l) => {
            let s_star = desired_gap(p, v, l.speed_mps);
            let g = l.gap_m.max(MIN_GAP_M);
            p.max_accel_mps2 * (free - (s_star / g).powi(2))
        }
    }
}
