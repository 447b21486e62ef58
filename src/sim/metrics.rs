//! Closed-loop metrics of one rollout ([`score`]), after Waymax's definitions where it has
//! one. Every metric looks at steps k = 1..=H (the simulated ones; k = 0 is the log's
//! current state, shared by every method).
//!
//! - `overlap`: the ego's box overlaps the box of any other object present at the same step
//!   (separating-axis test, touching counts; Waymax's `OverlapMetric`);
//!   `first_overlap_s`: when it first does.
//! - `offroad`: an edge of the ego's box crosses a road edge (boundary or median) polyline.
//!   Waymax signs the distance to the nearest edge point; crossing is orientation-free, which
//!   matters for maps (synthetic ones included) whose edge direction is not WOMD's.
//! - `offroute`: the ego's centre farther than `off_route_m` (5 m, Waymax's
//!   `MAX_DISTANCE_TO_ROUTE_PATH`) from the route path. The route path is the logged SDC path
//!   from the current step on (points closer than 0.5 m merged), continued straight 100 m past
//!   its end and 20 m before its start; Waymax uses lane-graph paths the log takes.
//! - `red_light`: the ego's front bumper crosses the stop line of a lane whose signal is red
//!   (stop, arrow stop, flashing stop) at that step, within `red_light_half_width_m` of the
//!   stop point and heading within `red_light_heading_deg` of the lane, and goes on along
//!   that lane (its front within 1.5 m of the lane at each of the next 3 s until the lane
//!   ends or the rollout does, at least 3 steps): a through lane and a red left-turn arrow
//!   share a stop line, and going straight on a green through lane runs nothing (the rule of
//!   `opgp synth --check`, with the front instead of the centre, so that creeping over the
//!   line counts).
//! - `progress_ratio`: arc length along the route path from the start to the ego's final
//!   projection, over the same for the logged ego (Waymax's `ProgressionMetric`); the
//!   projection follows the ego along the path step by step, so a path that loops back is not
//!   short-cut. None where the log advances less than `min_log_progress_m`.
//! - `infeasible`: at some step Waymax's inverse bicycle model (`compute_inverse`:
//!   a = Δspeed/dt, κ = Δyaw / (v·dt + a·dt²/2), the new yaw from the velocity direction,
//!   κ = 0 below 0.6 m/s) needs |a| > `max_accel_mps2` or |κ| > `max_curvature` (+ 10⁻³).
//! - `log_divergence_m`: mean distance of the ego's centre to the logged ego's over the steps
//!   the log has (Waymax's `LogDivergenceMetric`, averaged over time).
//! - `acc`, `jerk`, `lat_acc`: mean |Δspeed/dt|, |Δa/dt| and |v·Δheading/dt| of the ego's
//!   states, m/s², m/s³, m/s².

use crate::womd::proto::map_feature::FeatureData;
use crate::womd::proto::{ObjectState, road_edge::RoadEdgeType};

use super::agents::usable;
use super::config::{MetricConfig, SIM_DT_S};
use super::geometry::{
    Polyline, add, box_corners, cross, dist, norm, scale, segments_intersect, sub, wrap,
};
use super::world::{Rollout, Scene};

/// A red light's stop line at one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StopLine {
    /// Stop point, scene-local.
    pub point: [f64; 2],
    /// Unit direction of the lane there.
    pub dir: [f64; 2],
    /// The lane ([`SceneGeometry::lanes`] index).
    pub lane: usize,
}

/// Steps after crossing a stop line over which the ego must follow the lane to run it.
const FOLLOW_STEPS: usize = 30;
/// Largest distance from the lane's centre line while following it, m.
const FOLLOW_M: f64 = 1.5;

/// What the metrics of every rollout of a scene share: road edges, the route path, the red
/// stop lines per step and the logged ego.
#[derive(Clone, Debug, Default)]
pub struct SceneGeometry {
    /// Road-edge segments, scene-local.
    pub road_edges: Vec<[[f64; 2]; 2]>,
    /// The route path.
    pub route: Polyline,
    /// Arc length of the ego's start on `route`.
    pub route_start_s: f64,
    /// Red stop lines at k = 0..=H.
    pub stop_lines: Vec<Vec<StopLine>>,
    /// Centre lines of the signalled lanes, scene-local.
    pub lanes: Vec<Polyline>,
    /// The logged ego's centre at k = 0..=H, where logged.
    pub log_xy: Vec<Option<[f64; 2]>>,
    /// The logged ego's progress along the route at k = H, m.
    pub log_progress_m: f64,
}

/// Metrics of one rollout (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RolloutMetrics {
    /// Ego box overlapped another object's.
    pub overlap: bool,
    /// Time of the first overlap, s.
    pub first_overlap_s: Option<f64>,
    /// Ego box crossed a road edge.
    pub offroad: bool,
    /// Ego more than `off_route_m` from the route.
    pub offroute: bool,
    /// Ego crossed a red light's stop line.
    pub red_light: bool,
    /// Some step outside the kinematic bounds.
    pub infeasible: bool,
    /// Progress / the log's progress.
    pub progress_ratio: Option<f64>,
    /// Progress along the route, m.
    pub progress_m: f64,
    /// Mean distance to the logged ego, m.
    pub log_divergence_m: f64,
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: f64,
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: f64,
    /// Mean |lateral acceleration|, m/s².
    pub lat_acc: f64,
}

fn xy(s: &ObjectState, origin: [f64; 2]) -> [f64; 2] {
    [s.center_x() - origin[0], s.center_y() - origin[1]]
}

impl SceneGeometry {
    /// The geometry of `scene`.
    pub fn new(scene: &Scene<'_>) -> Self {
        let log = scene.log;
        let o = scene.origin;
        let local = |p: &crate::womd::proto::MapPoint| [p.x() - o[0], p.y() - o[1]];
        let mut road_edges = Vec::new();
        let mut lanes = std::collections::HashMap::new();
        for f in &log.map_features {
            match &f.feature_data {
                Some(FeatureData::RoadEdge(e))
                    if matches!(
                        e.r#type(),
                        RoadEdgeType::TypeRoadEdgeBoundary | RoadEdgeType::TypeRoadEdgeMedian
                    ) =>
                {
                    for w in e.polyline.windows(2) {
                        let (a, b) = (local(&w[0]), local(&w[1]));
                        if a.iter().chain(&b).all(|v| v.is_finite()) {
                            road_edges.push([a, b]);
                        }
                    }
                }
                Some(FeatureData::Lane(l)) if l.polyline.len() >= 2 => {
                    lanes.insert(f.id(), l.polyline.iter().map(local).collect::<Vec<_>>());
                }
                _ => {}
            }
        }
        let h = scene.steps();
        let sdc = &log.tracks[scene.sdc];
        let log_xy: Vec<Option<[f64; 2]>> = (0..=h)
            .map(|k| sdc.states.get(scene.start + k).filter(|s| usable(s)).map(|s| xy(s, o)))
            .collect();
        // Route path: the logged SDC positions from the start on, merged below 0.5 m.
        let mut pts: Vec<[f64; 2]> = Vec::new();
        for s in sdc.states.iter().skip(scene.start).filter(|s| usable(s)) {
            let p = xy(s, o);
            if pts.last().is_none_or(|q| dist(*q, p) >= 0.5) {
                pts.push(p);
            }
        }
        let h0 = sdc.states.get(scene.start).map_or(0.0, |s| f64::from(s.heading()));
        let start_dir = [h0.cos(), h0.sin()];
        let first = pts.first().copied().unwrap_or([0.0, 0.0]);
        let end_dir = match pts.len() {
            n if n >= 2 => {
                let d = sub(pts[n - 1], pts[n - 2]);
                scale(d, 1.0 / norm(d).max(1e-9))
            }
            _ => start_dir,
        };
        let last = pts.last().copied().unwrap_or(first);
        let mut route_pts = vec![add(first, scale(start_dir, -20.0))];
        route_pts.extend(pts);
        route_pts.push(add(last, scale(end_dir, 100.0)));
        let route = Polyline::new(route_pts);
        let route_start_s = route.s.get(1).copied().unwrap_or(0.0);
        let mut signalled: Vec<Polyline> = Vec::new();
        let mut index = std::collections::HashMap::new();
        let stop_lines = (0..=h)
            .map(|k| {
                let Some(d) = log.dynamic_map_states.get(scene.start + k) else { return vec![] };
                d.lane_states
                    .iter()
                    .filter(|ls| ls.state().is_stop())
                    .filter_map(|ls| {
                        let p = local(ls.stop_point.as_ref()?);
                        let id = ls.lane?;
                        let pts = lanes.get(&id)?;
                        let lane = *index.entry(id).or_insert_with(|| {
                            signalled.push(Polyline::new(pts.clone()));
                            signalled.len() - 1
                        });
                        stop_direction(&signalled[lane], p).map(|dir| StopLine {
                            point: p,
                            dir,
                            lane,
                        })
                    })
                    .collect()
            })
            .collect();
        let mut g = Self {
            road_edges,
            route,
            route_start_s,
            stop_lines,
            lanes: signalled,
            log_xy,
            log_progress_m: 0.0,
        };
        let log_positions: Vec<[f64; 2]> = g.log_xy.iter().flatten().copied().collect();
        g.log_progress_m = g.progress(log_positions.iter().copied());
        g
    }

    /// Progress along the route of a trajectory (positions from k = 1 on), following its
    /// projection step by step; m.
    pub fn progress(&self, positions: impl Iterator<Item = [f64; 2]>) -> f64 {
        let mut s = self.route_start_s;
        for p in positions {
            if let Some(q) = self.route.project(p, Some((s - 20.0, s + 40.0))) {
                s = q.s;
            }
        }
        s - self.route_start_s
    }
}

/// Direction of `line` at its point nearest to the stop point.
fn stop_direction(line: &Polyline, p: [f64; 2]) -> Option<[f64; 2]> {
    let q = line.project(p, None)?;
    let (_, t) = line.at(q.s.min(line.length() - 1e-6).max(0.0));
    Some(t)
}

/// Whether the ego's front points `after` (from the crossing on) follow `lane`: within
/// [`FOLLOW_M`] of it at every step until the lane ends, for at least 3 steps (points behind
/// the lane's start do not count).
fn follows_lane(lane: &Polyline, after: impl Iterator<Item = [f64; 2]>) -> bool {
    let mut inside = 0;
    for c in after.take(FOLLOW_STEPS) {
        let Some(q) = lane.project(c, None) else { return false };
        if q.s <= 1e-9 {
            continue;
        }
        if q.s >= lane.length() - 1e-9 {
            break;
        }
        if q.distance > FOLLOW_M {
            return false;
        }
        inside += 1;
    }
    inside >= 3
}

/// The metrics of `rollout` (see the module docs).
pub fn score(
    scene: &Scene<'_>,
    g: &SceneGeometry,
    r: &Rollout,
    cfg: &MetricConfig,
) -> RolloutMetrics {
    let o = scene.origin;
    let dt = SIM_DT_S;
    let ego: Vec<&ObjectState> = r.states.iter().map(|s| &s[scene.sdc]).collect();
    let mut m = RolloutMetrics::default();
    let cos_red = cfg.red_light_heading_deg.to_radians().cos();
    let mut div = (0.0, 0usize);
    for k in 1..r.states.len() {
        let e = ego[k];
        let c = xy(e, o);
        let (len, wid) = (f64::from(e.length()), f64::from(e.width()));
        let heading = f64::from(e.heading());
        // Overlap with any other object present now.
        if !m.overlap {
            let bx = super::agents::Obstacle::of(e, o, scene.sdc, true, true);
            let hit = bx.is_some_and(|ego_box| {
                r.states[k].iter().enumerate().any(|(t, s)| {
                    t != scene.sdc
                        && super::agents::Obstacle::of(s, o, t, false, true).is_some_and(|ob| {
                            dist(ob.center, ego_box.center) <= ob.radius + ego_box.radius
                                && ob.bx.overlaps(&ego_box.bx)
                        })
                })
            });
            if hit {
                m.overlap = true;
                m.first_overlap_s = Some(k as f64 * dt);
            }
        }
        // Box edges across a road edge.
        if !m.offroad {
            let corners = box_corners(c, heading, len, wid);
            let r_box = 0.5 * len.hypot(wid);
            m.offroad = g.road_edges.iter().any(|[a, b]| {
                let near = a[0].min(b[0]) <= c[0] + r_box
                    && a[0].max(b[0]) >= c[0] - r_box
                    && a[1].min(b[1]) <= c[1] + r_box
                    && a[1].max(b[1]) >= c[1] - r_box;
                near && (0..4).any(|i| segments_intersect(corners[i], corners[(i + 1) % 4], *a, *b))
            });
        }
        if !m.offroute {
            m.offroute = g.route.distance(c) > cfg.off_route_m;
        }
        // Red light: the front bumper crosses a red stop line between k − 1 and k.
        if !m.red_light {
            let front = |s: &ObjectState| {
                let h = f64::from(s.heading());
                add(xy(s, o), scale([h.cos(), h.sin()], 0.5 * f64::from(s.length())))
            };
            let (f0, f1) = (front(ego[k - 1]), front(e));
            m.red_light = g.stop_lines.get(k).is_some_and(|lines| {
                lines.iter().any(|l| {
                    let u0 = (f0[0] - l.point[0]) * l.dir[0] + (f0[1] - l.point[1]) * l.dir[1];
                    let u1 = (f1[0] - l.point[0]) * l.dir[0] + (f1[1] - l.point[1]) * l.dir[1];
                    let lateral = cross(l.dir, sub(f1, l.point)).abs();
                    let aligned = heading.cos() * l.dir[0] + heading.sin() * l.dir[1] >= cos_red;
                    u0 < 0.0
                        && u1 >= 0.0
                        && lateral <= cfg.red_light_half_width_m
                        && aligned
                        && g.lanes.get(l.lane).is_some_and(|lane| {
                            follows_lane(lane, ego[k..].iter().map(|s| front(s)))
                        })
                })
            });
        }
        if let Some(Some(lg)) = g.log_xy.get(k) {
            div.0 += dist(c, *lg);
            div.1 += 1;
        }
    }
    m.log_divergence_m = if div.1 > 0 { div.0 / div.1 as f64 } else { 0.0 };
    // Kinematics (Waymax's inverse bicycle model) and comfort.
    let speed = |s: &ObjectState| f64::from(s.velocity_x()).hypot(f64::from(s.velocity_y()));
    let floor = cfg.curvature_speed_floor_mps;
    let mut accels = Vec::with_capacity(ego.len());
    let mut lat = Vec::with_capacity(ego.len());
    for w in ego.windows(2) {
        let (a, b) = (w[0], w[1]);
        let (va, vb) = (speed(a), speed(b));
        let accel = (vb - va) / dt;
        let new_yaw = if vb <= floor {
            f64::from(b.heading())
        } else {
            f64::from(b.velocity_y()).atan2(f64::from(b.velocity_x()))
        };
        let dyaw = wrap(new_yaw - f64::from(a.heading()));
        let steer =
            if va < floor || vb < floor { 0.0 } else { dyaw / (va * dt + 0.5 * accel * dt * dt) };
        if accel.abs() > cfg.max_accel_mps2 + 1e-3 || steer.abs() > cfg.max_curvature + 1e-3 {
            m.infeasible = true;
        }
        accels.push(accel);
        lat.push(vb * wrap(f64::from(b.heading()) - f64::from(a.heading())) / dt);
    }
    let mean_abs = |v: &[f64]| {
        if v.is_empty() { 0.0 } else { v.iter().map(|x| x.abs()).sum::<f64>() / v.len() as f64 }
    };
    let jerk: Vec<f64> = accels.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
    m.acc = mean_abs(&accels);
    m.jerk = mean_abs(&jerk);
    m.lat_acc = mean_abs(&lat);
    m.progress_m = g.progress(ego.iter().skip(1).map(|s| xy(s, o)));
    m.progress_ratio =
        (g.log_progress_m >= cfg.min_log_progress_m).then(|| m.progress_m / g.log_progress_m);
    m
}
