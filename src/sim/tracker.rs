//! The ego's plan tracker: a kinematic unicycle (state: position, heading, speed; controls:
//! acceleration and curvature, both limited) that follows a time-stamped plan.
//!
//! - Motion over one step dt with acceleration a and curvature κ held: v' = clamp(v + a·dt,
//!   0, v_max), then the ego drives the arc of length v'·dt and curvature κ exactly (heading
//!   changes by κ·v'·dt). v'·dt per step is the network's own unicycle model (semi-implicit
//!   Euler, `model::plan_head`), so a plan that model produced is reproduced.
//! - Longitudinal: the plan's vertex j+1 is where the ego should be one step after vertex j;
//!   the ego's progress is its projection onto the plan, and a = (v_des − v)/dt with
//!   v_des = (S_{j+1} − s_ego)/dt, clamped to the limits: a feasible plan is followed exactly,
//!   an infeasible one at the limit.
//! - Lateral: pure pursuit. The target is the first plan vertex at least
//!   L = max(L_min, v·T) of arc length ahead of the ego's projection (past the plan's end, the
//!   plan continues straight), and κ = 2·y / (x² + y²) with (x, y) the target in the ego's
//!   frame: exactly the curvature of the circle through the ego, tangent to its heading, and
//!   the target, so a circular plan is followed exactly.

use super::config::TrackerConfig;
use super::geometry::{Polyline, dist, wrap};

/// The ego's kinematic state, scene-local frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoState {
    /// Position of the box centre, m.
    pub pos: [f64; 2],
    /// Heading, rad.
    pub heading: f64,
    /// Speed along the heading, m/s (≥ 0).
    pub speed: f64,
}

/// One step's controls.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Control {
    /// Acceleration, m/s².
    pub accel: f64,
    /// Curvature, 1/m (positive = left).
    pub curvature: f64,
}

impl Control {
    /// Braking to a stop at up to 4 m/s², straight (what the ego does without a usable plan).
    pub fn stop(speed: f64, dt: f64) -> Self {
        Self { accel: -(speed / dt).min(4.0), curvature: 0.0 }
    }
}

/// A plan to track: vertex 0 is the ego's position when it was made, vertex i where the ego
/// should be i·dt later.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackPlan {
    /// The plan as a polyline.
    pub line: Polyline,
}

impl TrackPlan {
    /// The plan through `pts` (vertex 0 = the ego at planning time); None if a point is not
    /// finite.
    pub fn new(pts: Vec<[f64; 2]>) -> Option<Self> {
        if pts.len() < 2 || pts.iter().flatten().any(|v| !v.is_finite()) {
            return None;
        }
        Some(Self { line: Polyline::new(pts) })
    }
}

/// The state after one step of `dt` with `control`, clamped to the tracker's limits.
pub fn integrate(s: &EgoState, control: Control, cfg: &TrackerConfig, dt: f64) -> EgoState {
    let a = control.accel.clamp(-cfg.max_brake_mps2, cfg.max_accel_mps2);
    let k = control.curvature.clamp(-cfg.max_curvature, cfg.max_curvature);
    let v = (s.speed + a * dt).clamp(0.0, cfg.max_speed_mps);
    let d = v * dt;
    let dth = k * d;
    // Arc of length d turning by dth, in the ego's frame: d·(sin θ / θ, (1 − cos θ) / θ).
    let (lx, ly) = if dth.abs() < 1e-6 {
        (d * (1.0 - dth * dth / 6.0), d * dth / 2.0)
    } else {
        (d * dth.sin() / dth, d * (1.0 - dth.cos()) / dth)
    };
    let (sn, cs) = s.heading.sin_cos();
    EgoState {
        pos: [s.pos[0] + cs * lx - sn * ly, s.pos[1] + sn * lx + cs * ly],
        heading: wrap(s.heading + dth),
        speed: v,
    }
}

/// The controls that follow `plan` from `s`, `j` steps after the plan was made (unclamped;
/// [`integrate`] applies the limits).
pub fn control(cfg: &TrackerConfig, s: &EgoState, plan: &TrackPlan, j: usize, dt: f64) -> Control {
    let line = &plan.line;
    let n = line.pts.len();
    let target_s = line.s[(j + 1).min(n - 1)];
    let expected = line.s[j.min(n - 1)];
    let s_ego = line
        .project(s.pos, Some((expected - 10.0, target_s + 10.0)))
        .or_else(|| line.project(s.pos, None))
        .map_or(0.0, |p| p.s);
    let v_des = (target_s - s_ego) / dt;
    let accel = (v_des - s.speed) / dt;
    // Pure pursuit on the first vertex far enough ahead.
    let look = cfg.lookahead_min_m.max(cfg.lookahead_time_s * s.speed);
    let first = line.s.partition_point(|&v| v < s_ego + look).max(1);
    let target = if first < n { line.pts[first] } else { line.at(s_ego + look).0 };
    let (sn, cs) = s.heading.sin_cos();
    let (dx, dy) = (target[0] - s.pos[0], target[1] - s.pos[1]);
    let (x, y) = (cs * dx + sn * dy, -sn * dx + cs * dy);
    let d2 = x * x + y * y;
    let curvature = if dist(target, s.pos) < 1e-9 {
        0.0
    } else if x <= 0.0 {
        // Behind the ego: turn as hard as allowed towards it.
        cfg.max_curvature * y.signum() * f64::from(u8::from(y != 0.0))
    } else {
        2.0 * y / d2
    };
    Control { accel, curvature }
}
