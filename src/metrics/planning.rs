//! Planning metrics (the paper's Table I) on one plan of 50 steps at 10 Hz.
//!
//! Per sample ([`evaluate`]):
//! - L2 error at 1/3/5 s and ADE against the logged future (per sample, not a min over the
//!   batch: the released code's bug, OPGP-REFERENCE.md §7.1).
//! - Collision, two rules. `collision` is the published grid rule: more than `min_cells`
//!   ground-truth occupied cells (all classes, observed and occluded, the SDC's own cells
//!   removed) under the ego box plus margins at t = 1..5 s ([`collides_with_occupancy`]);
//!   paper-comparable. `collision_box` is the oriented ego box (the SDC's logged size, no
//!   margin) against every valid logged box of every other agent, all classes, at every 0.1 s
//!   step ([`collides_with_boxes`]).
//! - Off-route: a plan point more than 5 m from the route.
//! - Red light: the ego's reference point passes the stop station of a red signal that
//!   controls a lane of the route (DIPP's logic; the station comes from
//!   [`crate::features::route`], which matches signals to the route's lanes by id).
//! - Comfort: mean |longitudinal acceleration| and |jerk| (second differences of the positions
//!   projected on the plan's heading channel); `lat_acc` is DIPP's definition (the released
//!   formula gives 0 by construction): the lateral speed v_lat = −v_x·sin θ + v_y·cos θ of the
//!   49 position differences against the trajectory's own heading channel θ (at each
//!   difference's end point), then mean |Δv_lat / dt|. `lat_acc_normal` is the acceleration
//!   vector projected on the plan's normal, which includes the centripetal part v²κ.
//! - A plan with a non-finite value is `invalid`: it counts as a collision (both rules) and as
//!   off-route, and its errors and comfort are not scored (counted as unscored by the
//!   accumulator, never silently dropped).
//!
//! Per-scene [`PlanningMetrics`] are summed exactly (integer and fixed-point sums, so sharded
//! evaluation merges to the single run's numbers) by `eval::ExactPlanning`. Off-route and
//! red-light rates are reported both plainly and relative to the ground truth as the paper
//! does: #(plan violates ∧ GT does not) / #(GT does not).

use serde::{Deserialize, Serialize};

use crate::shapes::{GRID_PIXELS, GRID_SIZE, N_STEPS, PIXELS_PER_M, PLAN_DT_S, SDC_COL, SDC_ROW};

/// Off-route threshold, metres (code and paper).
pub const OFF_ROUTE_M: f32 = 5.0;

/// An oriented box: centre, heading, length (along heading) and width.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Box2 {
    /// Centre x, metres (ego frame).
    pub x: f32,
    /// Centre y, metres.
    pub y: f32,
    /// Heading, radians.
    pub heading: f32,
    /// Length, metres.
    pub length: f32,
    /// Width, metres.
    pub width: f32,
}

impl Box2 {
    /// The box of `size` (length, width) at a plan pose (x, y, heading).
    pub fn at_pose(pose: [f32; 3], size: [f32; 2]) -> Self {
        Self { x: pose[0], y: pose[1], heading: pose[2], length: size[0], width: size[1] }
    }

    fn corners(&self) -> [[f32; 2]; 4] {
        let (c, s) = (self.heading.cos(), self.heading.sin());
        let (l, w) = (0.5 * self.length, 0.5 * self.width);
        [[l, w], [-l, w], [-l, -w], [l, -w]]
            .map(|[a, b]| [self.x + a * c - b * s, self.y + a * s + b * c])
    }

    /// Whether the two boxes overlap (separating-axis test; touching counts as overlap).
    pub fn overlaps(&self, other: &Box2) -> bool {
        let (ca, cb) = (self.corners(), other.corners());
        for h in [self.heading, other.heading] {
            for axis in [[h.cos(), h.sin()], [-h.sin(), h.cos()]] {
                let proj = |c: &[[f32; 2]; 4]| {
                    c.iter()
                        .map(|p| p[0] * axis[0] + p[1] * axis[1])
                        .fold((f32::MAX, f32::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)))
                };
                let (a, b) = (proj(&ca), proj(&cb));
                if a.1 < b.0 || b.1 < a.0 {
                    return false;
                }
            }
        }
        true
    }

    /// Whether the point lies inside (or on) the box.
    pub fn contains(&self, p: [f32; 2]) -> bool {
        let (c, s) = (self.heading.cos(), self.heading.sin());
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        (dx * c + dy * s).abs() <= 0.5 * self.length && (-dx * s + dy * c).abs() <= 0.5 * self.width
    }
}

/// Ground-truth occupancy on the network's grid: `[5][128][128]` at t = 1..5 s (row =
/// 96 − round(1.6x), col = 64 − round(1.6y)), all classes summed and the ego masked out.
#[derive(Clone, Copy, Debug)]
pub struct GtOccupancy<'a> {
    /// The grid values; a cell counts as occupied above 0.5.
    pub grid: &'a [f32],
    /// Collision when more than this many occupied cells lie under the ego box (code: 3).
    pub min_cells: usize,
}

/// One sample to evaluate.
#[derive(Clone, Copy, Debug)]
pub struct PlanningSample<'a> {
    /// The plan: (x, y, heading) at t = 0.1..5.0 s, ego frame.
    pub plan: &'a [[f32; 3]; N_STEPS],
    /// Ground-truth future (x, y, heading).
    pub gt: &'a [[f32; 3]; N_STEPS],
    /// Which ground-truth steps are valid.
    pub gt_valid: &'a [bool; N_STEPS],
    /// Reference route polyline (ego frame).
    pub route: &'a [[f32; 2]],
    /// Stop-line arc length along the route from the ego's projection, if a red light applies.
    pub red_light_station_m: Option<f32>,
    /// Ego length and width, metres (the box rule).
    pub ego_size_m: [f32; 2],
    /// Ego length and width plus the grid rule's margins, metres.
    pub collision_box_m: [f32; 2],
    /// Ground-truth occupancy, if available.
    pub gt_occupancy: Option<GtOccupancy<'a>>,
    /// Ground-truth boxes of other agents per step, if available.
    pub gt_boxes: Option<&'a [Vec<Box2>]>,
}

/// Metrics of one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanningMetrics {
    /// L2 error at 1, 3, 5 s (NaN where the ground truth is invalid or the plan invalid).
    pub l2_m: [f32; 3],
    /// Mean L2 error over valid steps (NaN if none, or for an invalid plan).
    pub ade_m: f32,
    /// The grid rule: the ego box plus margins covers more than `min_cells` occupied cells.
    pub collision: bool,
    /// The box rule: the ego box overlaps a logged agent box at some 0.1 s step.
    pub collision_box: bool,
    /// A box-rule collision whose first contact is a follower driving into the ego's rear
    /// ([`BoxContact::rear_end`]); false for an invalid plan.
    pub collision_box_rear_end: bool,
    /// Some plan point is more than 5 m from the route (or the plan is invalid).
    pub off_route: bool,
    /// The ground truth itself is off route (for the relative rate).
    pub gt_off_route: bool,
    /// The plan passes a red light's stop station.
    pub red_light: bool,
    /// The ground truth passes it (for the relative rate).
    pub gt_red_light: bool,
    /// The plan has a non-finite value.
    pub invalid: bool,
    /// Comfort of the plan (NaN for an invalid plan).
    pub comfort: Comfort,
}

/// Comfort of a 50-step trajectory ([`comfort`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Comfort {
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: f32,
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: f32,
    /// Mean |lateral acceleration| by DIPP's definition (lateral speed against the heading
    /// channel), m/s².
    pub lat_acc: f32,
    /// Mean |acceleration vector · plan normal| (includes the centripetal part), m/s².
    pub lat_acc_normal: f32,
}

impl Comfort {
    /// Every value NaN (an invalid plan).
    pub const NAN: Comfort =
        Comfort { acc: f32::NAN, jerk: f32::NAN, lat_acc: f32::NAN, lat_acc_normal: f32::NAN };

    /// The values in report order: acc, jerk, lat_acc, lat_acc_normal.
    pub fn values(&self) -> [f32; 4] {
        [self.acc, self.jerk, self.lat_acc, self.lat_acc_normal]
    }
}

/// L2 errors at steps 9, 29, 49 and the ADE over valid steps.
pub fn displacement_errors(
    plan: &[[f32; 3]; N_STEPS],
    gt: &[[f32; 3]; N_STEPS],
    valid: &[bool; N_STEPS],
) -> ([f32; 3], f32) {
    let err = |k: usize| ((plan[k][0] - gt[k][0]).powi(2) + (plan[k][1] - gt[k][1]).powi(2)).sqrt();
    let l2 = [9, 29, 49].map(|k| if valid[k] { err(k) } else { f32::NAN });
    let (sum, n) =
        (0..N_STEPS).filter(|&k| valid[k]).fold((0.0, 0usize), |(s, n), k| (s + err(k), n + 1));
    (l2, if n > 0 { sum / n as f32 } else { f32::NAN })
}

/// Distance from `p` to the polyline (∞ for an empty one).
pub fn distance_to_polyline(p: [f32; 2], line: &[[f32; 2]]) -> f32 {
    if line.len() == 1 {
        return ((p[0] - line[0][0]).powi(2) + (p[1] - line[0][1]).powi(2)).sqrt();
    }
    line.windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let v = [b[0] - a[0], b[1] - a[1]];
            let len2 = (v[0] * v[0] + v[1] * v[1]).max(1e-12);
            let t = (((p[0] - a[0]) * v[0] + (p[1] - a[1]) * v[1]) / len2).clamp(0.0, 1.0);
            ((p[0] - a[0] - t * v[0]).powi(2) + (p[1] - a[1] - t * v[1]).powi(2)).sqrt()
        })
        .fold(f32::INFINITY, f32::min)
}

/// Whether any point is more than [`OFF_ROUTE_M`] from the route.
pub fn off_route(plan: &[[f32; 3]; N_STEPS], route: &[[f32; 2]]) -> bool {
    plan.iter().any(|p| distance_to_polyline([p[0], p[1]], route) > OFF_ROUTE_M)
}

/// Arc length along the route of the nearest route point to `p`, measured from the
/// projection of the origin (the ego at t = 0).
pub fn station_along(route: &[[f32; 2]], p: [f32; 2]) -> f32 {
    let mut cum = 0.0;
    let mut best = (f32::INFINITY, 0.0);
    let mut origin = (f32::INFINITY, 0.0);
    for w in route.windows(2) {
        let (a, b) = (w[0], w[1]);
        let v = [b[0] - a[0], b[1] - a[1]];
        let len = (v[0] * v[0] + v[1] * v[1]).sqrt().max(1e-9);
        for (q, slot) in [(p, &mut best), ([0.0, 0.0], &mut origin)] {
            let t = (((q[0] - a[0]) * v[0] + (q[1] - a[1]) * v[1]) / (len * len)).clamp(0.0, 1.0);
            let d = (q[0] - a[0] - t * v[0]).powi(2) + (q[1] - a[1] - t * v[1]).powi(2);
            if d < slot.0 {
                *slot = (d, cum + t * len);
            }
        }
        cum += len;
    }
    best.1 - origin.1
}

/// Whether the trajectory's reference point passes the stop station (DIPP's logic).
pub fn red_light_violation(
    traj: &[[f32; 3]; N_STEPS],
    route: &[[f32; 2]],
    station: Option<f32>,
) -> bool {
    station.is_some_and(|s| traj.iter().any(|p| station_along(route, [p[0], p[1]]) > s))
}

/// Comfort of a trajectory (see the module docs): from its 49 position differences, the
/// acceleration vector projected on the heading channel (acc, and its difference, jerk) and
/// on the normal (`lat_acc_normal`), and DIPP's lateral acceleration (`lat_acc`).
pub fn comfort(plan: &[[f32; 3]; N_STEPS]) -> Comfort {
    let pos = |k: usize| [plan[k][0], plan[k][1]];
    // Velocities between consecutive plan points (49 of them, as the code does).
    let v: Vec<[f32; 2]> = (1..N_STEPS)
        .map(|k| [(pos(k)[0] - pos(k - 1)[0]) / PLAN_DT_S, (pos(k)[1] - pos(k - 1)[1]) / PLAN_DT_S])
        .collect();
    let mut a_lon = Vec::with_capacity(N_STEPS);
    let mut a_lat = Vec::with_capacity(N_STEPS);
    for k in 1..v.len() {
        let a = [(v[k][0] - v[k - 1][0]) / PLAN_DT_S, (v[k][1] - v[k - 1][1]) / PLAN_DT_S];
        let h = plan[k][2];
        a_lon.push(a[0] * h.cos() + a[1] * h.sin());
        a_lat.push(-a[0] * h.sin() + a[1] * h.cos());
    }
    // DIPP: lateral speed of difference k (plan points k → k+1) against θ of point k + 1.
    let v_lat: Vec<f32> = v
        .iter()
        .enumerate()
        .map(|(k, vk)| {
            let h = plan[k + 1][2];
            -vk[0] * h.sin() + vk[1] * h.cos()
        })
        .collect();
    let dipp_lat: Vec<f32> = v_lat.windows(2).map(|w| (w[1] - w[0]) / PLAN_DT_S).collect();
    let mean_abs = |x: &[f32]| {
        if x.is_empty() { 0.0 } else { x.iter().map(|v| v.abs()).sum::<f32>() / x.len() as f32 }
    };
    let jerk: Vec<f32> = a_lon.windows(2).map(|w| (w[1] - w[0]) / PLAN_DT_S).collect();
    Comfort {
        acc: mean_abs(&a_lon),
        jerk: mean_abs(&jerk),
        lat_acc: mean_abs(&dipp_lat),
        lat_acc_normal: mean_abs(&a_lat),
    }
}

/// Whether more than `occ.min_cells` occupied cells lie under the ego box at any of the five
/// full seconds (plan steps 9, 19, 29, 39, 49).
pub fn collides_with_occupancy(
    plan: &[[f32; 3]; N_STEPS],
    size: [f32; 2],
    occ: &GtOccupancy<'_>,
) -> bool {
    (0..5).any(|f| {
        let p = plan[10 * f + 9];
        let ego = Box2::at_pose(p, size);
        let plane = &occ.grid[f * GRID_PIXELS..(f + 1) * GRID_PIXELS];
        let r = 0.5 * size[0].hypot(size[1]) * PIXELS_PER_M + 1.0;
        let (row_c, col_c) = (SDC_ROW - PIXELS_PER_M * p[0], SDC_COL - PIXELS_PER_M * p[1]);
        let mut count = 0;
        let lo = |c: f32| (c - r).floor().max(0.0) as usize;
        let hi = |c: f32| ((c + r).ceil().max(0.0) as usize).min(GRID_SIZE as usize - 1);
        for row in lo(row_c)..=hi(row_c) {
            for col in lo(col_c)..=hi(col_c) {
                // Pixel centre in the ego frame.
                let c =
                    [(SDC_ROW - row as f32) / PIXELS_PER_M, (SDC_COL - col as f32) / PIXELS_PER_M];
                if plane[row * GRID_SIZE as usize + col] > 0.5 && ego.contains(c) {
                    count += 1;
                }
            }
        }
        count > occ.min_cells
    })
}

/// Whether the ego box overlaps any ground-truth box at the same step.
pub fn collides_with_boxes(
    plan: &[[f32; 3]; N_STEPS],
    size: [f32; 2],
    boxes: &[Vec<Box2>],
) -> bool {
    first_box_contact(plan, size, boxes).is_some()
}

/// The first step at which the ego box overlaps a ground-truth box.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BoxContact {
    /// Plan step (0 = t 0.1 s).
    pub step: usize,
    /// Every box overlapping the ego then has its centre behind the ego's rear bumper (in the
    /// ego box's own frame): a follower driving into the ego. In open loop the logged follower
    /// cannot react to a plan that is slower than the log, so such a contact is not the plan's
    /// fault the way driving into something is.
    pub rear_end: bool,
}

/// The ego box's first overlap with a ground-truth box ([`BoxContact`]), if any.
pub fn first_box_contact(
    plan: &[[f32; 3]; N_STEPS],
    size: [f32; 2],
    boxes: &[Vec<Box2>],
) -> Option<BoxContact> {
    plan.iter().zip(boxes).enumerate().find_map(|(step, (p, others))| {
        let ego = Box2::at_pose(*p, size);
        let (c, s) = (p[2].cos(), p[2].sin());
        let mut hit = others.iter().filter(|o| ego.overlaps(o)).peekable();
        hit.peek()?;
        let rear_end = hit.all(|o| (o.x - p[0]) * c + (o.y - p[1]) * s < -0.5 * size[0]);
        Some(BoxContact { step, rear_end })
    })
}

/// All metrics of one sample.
pub fn evaluate(s: &PlanningSample<'_>) -> PlanningMetrics {
    let gt_off_route = off_route(s.gt, s.route);
    let gt_red_light = red_light_violation(s.gt, s.route, s.red_light_station_m);
    if !s.plan.iter().flatten().all(|v| v.is_finite()) {
        // Nothing about a non-finite plan can be trusted: the worst outcome on every rule.
        return PlanningMetrics {
            l2_m: [f32::NAN; 3],
            ade_m: f32::NAN,
            collision: true,
            collision_box: true,
            collision_box_rear_end: false,
            off_route: true,
            gt_off_route,
            red_light: false,
            gt_red_light,
            invalid: true,
            comfort: Comfort::NAN,
        };
    }
    let (l2_m, ade_m) = displacement_errors(s.plan, s.gt, s.gt_valid);
    let contact = s.gt_boxes.and_then(|b| first_box_contact(s.plan, s.ego_size_m, b));
    PlanningMetrics {
        l2_m,
        ade_m,
        collision: s
            .gt_occupancy
            .is_some_and(|o| collides_with_occupancy(s.plan, s.collision_box_m, &o)),
        collision_box: contact.is_some(),
        collision_box_rear_end: contact.is_some_and(|c| c.rear_end),
        off_route: off_route(s.plan, s.route),
        gt_off_route,
        red_light: red_light_violation(s.plan, s.route, s.red_light_station_m),
        gt_red_light,
        invalid: false,
        comfort: comfort(s.plan),
    }
}
