//! The SDC's reference route: a lane-graph route **consistent with its logged future**.
//!
//! Like DIPP and the published OPGP code, the route uses the log (privileged information):
//! every `waypoint_stride`-th valid SDC state of the whole track is snapped to the nearest
//! heading-consistent lane vertex; the route is extended behind along the first lane (and its
//! entry lane) and ahead along the last lane and its exit lanes (the one that turns least: past the log
//! nothing says where the SDC goes; the published code takes the first exit); a natural cubic spline through
//! these points is sampled every `spacing_m` (0.1 m). The stations are cropped around the
//! SDC's current position: `stations_behind` behind, `stations_ahead` ahead (the SDC's own
//! station included). Where the lanes run out the route continues straight along its last
//! tangent (the published code repeats the last point instead, which stalls the Frenet frame).
//!
//! Every loop here is bounded: the lanes followed ahead (50), the control points (the map's
//! vertices), and the station search, by `RouteConfig::max_length_m` / `spacing_m`.
//!
//! Per station: position and yaw in the ego frame, curvature, the speed limit of the lane the
//! station was built from, and whether it lies inside a crosswalk. The red-light stop station
//! is the first station at or ahead of the SDC within `red_light_radius_m` of the stop point of
//! a lane **of the route** (matched by lane id: a lane the route's control points came from)
//! whose signal is red at the anchor step; signals of other lanes (a red left-turn arrow
//! beside a straight route) do not apply. Unlike the code's single `info` column (where
//! a speed limit of 0 or 1 m/s collides with the red / crosswalk codes), these are separate.

use serde::{Deserialize, Serialize};

use super::frame::EgoFrame;
use super::lanes::{LaneMap, angle_diff, is_red, point_in_polygon};
use super::spline::Spline2;
use super::{FeatureError, RouteConfig};
use crate::womd::proto::Scenario;

/// The reference route in the ego frame (x forward, y left), N = behind + ahead stations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefRoute {
    /// Station spacing, m.
    pub spacing_m: f32,
    /// Index of the SDC's own station (= `stations_behind`): station i is at
    /// s = (i − ego_index)·spacing relative to the SDC.
    pub ego_index: u32,
    /// x of each station, m, `[N]`.
    pub x: Vec<f32>,
    /// y of each station, m, `[N]`.
    pub y: Vec<f32>,
    /// Tangent heading of each station relative to the SDC heading, rad, `[N]`.
    pub yaw: Vec<f32>,
    /// Signed curvature, 1/m, `[N]`.
    pub curvature: Vec<f32>,
    /// Speed limit of the lane the station comes from, m/s (0 where the map has none), `[N]`.
    pub speed_limit: Vec<f32>,
    /// 1 where the station is inside a crosswalk, `[N]`.
    pub crosswalk: Vec<u8>,
    /// First station (index) at or ahead of the SDC at a red signal's stop point, if any.
    pub red_light_station: Option<u32>,
}

impl RefRoute {
    /// Number of stations.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Station s of the red-light stop relative to the SDC, m.
    pub fn red_light_s(&self) -> Option<f32> {
        self.red_light_station.map(|i| (i as f32 - self.ego_index as f32) * self.spacing_m)
    }
}

/// A route control point: position and the lane it came from.
type Ctrl = ((f64, f64), usize);

/// Lane vertices from `from` (inclusive) to `to` (exclusive), every `stride`-th.
fn lane_span(
    map: &LaneMap,
    lane: usize,
    from: usize,
    to: usize,
    stride: usize,
    out: &mut Vec<Ctrl>,
) {
    let pts = &map.lanes[lane].pts;
    let to = to.min(pts.len());
    let mut i = from;
    while i < to {
        out.push((pts[i], lane));
        i += stride.max(1);
    }
}

/// Builds the route of the SDC at `anchor`.
pub fn build_route(
    scenario: &Scenario,
    map: &LaneMap,
    frame: &EgoFrame,
    sdc: usize,
    anchor: usize,
    cfg: &RouteConfig,
) -> Result<RefRoute, FeatureError> {
    let tol = f64::from(cfg.heading_tolerance_deg).to_radians();
    let radius = f64::from(cfg.snap_radius_m);
    let states = &scenario.tracks[sdc].states;
    // Snapped waypoints along the logged track (history and future), in time order; the
    // anchor state is always included.
    let mut snaps = Vec::new();
    for (i, s) in states.iter().enumerate() {
        if !s.valid() || (i % cfg.waypoint_stride != 0 && i != anchor) {
            continue;
        }
        if let Some(sn) = map.snap(s.center_x(), s.center_y(), f64::from(s.heading()), tol, radius)
        {
            snaps.push(sn);
        }
    }
    let (first, last) = match (snaps.first(), snaps.last()) {
        (Some(f), Some(l)) => (*f, *l),
        _ => {
            return Err(FeatureError::NoRoute(
                "no lane near the SDC's logged track with a consistent heading".into(),
            ));
        }
    };
    let stride = cfg.extension_stride;
    let mut ctrl: Vec<Ctrl> = Vec::new();
    // Behind: the first lane's entry lane when the snap is near the lane start, then the lane.
    if first.1 < cfg.entry_extension_below
        && let Some(&e) = map.lanes[first.0].entries.first()
    {
        lane_span(map, e, 0, usize::MAX, stride, &mut ctrl);
    }
    lane_span(map, first.0, 0, first.1, stride, &mut ctrl);
    for &(l, p, _) in &snaps {
        ctrl.push((map.lanes[l].pts[p], l));
    }
    // Ahead: the last lane, then first exits until the route is long enough.
    let need_ahead =
        f64::from(cfg.spacing_m) * cfg.stations_ahead as f64 + f64::from(cfg.lookahead_margin_m);
    lane_span(map, last.0, last.1 + 1, usize::MAX, stride, &mut ctrl);
    let mut lane = last.0;
    let mut ahead = 0.0;
    let mut guard = 0;
    while ahead < need_ahead && guard < 50 {
        guard += 1;
        // Past the log the route goes straight on: the exit that turns least.
        let end_heading = *map.lanes[lane].heading.last().unwrap_or(&0.0);
        let next = map.lanes[lane].exits.iter().copied().min_by(|&a, &b| {
            let ha = angle_diff(*map.lanes[a].heading.last().unwrap_or(&0.0), end_heading);
            let hb = angle_diff(*map.lanes[b].heading.last().unwrap_or(&0.0), end_heading);
            ha.total_cmp(&hb)
        });
        let Some(next) = next else { break };
        let before = ctrl.len();
        lane_span(map, next, 0, usize::MAX, stride, &mut ctrl);
        ahead += polyline_len(ctrl[before.saturating_sub(1)..].iter().map(|c| c.0));
        lane = next;
    }
    let ctrl = monotone(ctrl, f64::from(cfg.min_point_gap_m));
    let pts: Vec<(f64, f64)> = ctrl.iter().map(|c| c.0).collect();
    let spline = Spline2::new(&pts)
        .ok_or_else(|| FeatureError::NoRoute("fewer than two distinct route points".into()))?;
    // The station search below walks the spline every `spacing_m`: bound it (a lane vertex
    // kilometres away, which validation keeps within `max_distance_m`, would make it long).
    let length = spline.length();
    if length.is_nan() || length > f64::from(cfg.max_length_m) {
        return Err(FeatureError::NoRoute(format!(
            "route spline {length:.0} m long, longer than max_length_m {} m",
            cfg.max_length_m
        )));
    }
    // Knot parameters and their lanes, for the per-station speed limit.
    let knot_lane: Vec<usize> = ctrl.iter().map(|c| c.1).collect();
    sample_route(&spline, &knot_lane, map, frame, cfg)
}

fn polyline_len(pts: impl Iterator<Item = (f64, f64)>) -> f64 {
    let v: Vec<(f64, f64)> = pts.collect();
    v.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum()
}

/// Drops points that do not advance along the route (duplicates, and points behind the
/// previous one, which a stationary or snapped-back log produces).
fn monotone(ctrl: Vec<Ctrl>, gap: f64) -> Vec<Ctrl> {
    let mut out: Vec<Ctrl> = Vec::with_capacity(ctrl.len());
    for c in ctrl {
        let keep = match out.len() {
            0 => true,
            1 => (c.0.0 - out[0].0.0).hypot(c.0.1 - out[0].0.1) > gap,
            n => {
                let (a, b) = (out[n - 2].0, out[n - 1].0);
                let (tx, ty) = (b.0 - a.0, b.1 - a.1);
                let ahead = (c.0.0 - b.0) * tx + (c.0.1 - b.1) * ty;
                ahead > 0.0 && (c.0.0 - b.0).hypot(c.0.1 - b.1) > gap
            }
        };
        if keep {
            out.push(c);
        }
    }
    out
}

fn sample_route(
    spline: &Spline2,
    knot_lane: &[usize],
    map: &LaneMap,
    frame: &EgoFrame,
    cfg: &RouteConfig,
) -> Result<RefRoute, FeatureError> {
    let ds = f64::from(cfg.spacing_m);
    let len = spline.length();
    // The SDC's parameter: nearest sample on a coarse-then-fine search.
    let mut s0 = 0.0;
    let mut best = f64::INFINITY;
    let mut s = 0.0;
    while s <= len {
        let p = spline.at(s);
        let d = (p.x - frame.x).hypot(p.y - frame.y);
        if d < best {
            best = d;
            s0 = s;
        }
        s += ds;
    }
    let n = cfg.stations_behind + cfg.stations_ahead;
    let mut r = RefRoute {
        spacing_m: cfg.spacing_m,
        ego_index: cfg.stations_behind as u32,
        ..Default::default()
    };
    // Only a signal that controls a lane of the route stops the SDC (WOMD's lane state names
    // the lane it controls): a red left arrow on the turn lane beside a straight route, with
    // the through light green, is not the route's red light.
    let on_route: std::collections::HashSet<usize> = knot_lane.iter().copied().collect();
    let reds: Vec<(f64, f64)> = map
        .lanes
        .iter()
        .enumerate()
        .filter(|(i, l)| on_route.contains(i) && is_red(l.signal))
        .filter_map(|(_, l)| l.stop_point)
        .collect();
    let mut red_best: Option<(u32, f64)> = None;
    let mut world: Vec<(f64, f64)> = Vec::with_capacity(n);
    for i in 0..n {
        let si = s0 + (i as f64 - cfg.stations_behind as f64) * ds;
        // Beyond the spline: continue straight along the end tangent.
        let sc = si.clamp(0.0, len);
        let p = spline.at(sc);
        let extra = si - sc;
        let (wx, wy) = (p.x + extra * p.yaw.cos(), p.y + extra * p.yaw.sin());
        let curvature = if extra == 0.0 { p.curvature } else { 0.0 };
        let (ex, ey) = frame.to_ego(wx, wy);
        r.x.push(ex as f32);
        r.y.push(ey as f32);
        r.yaw.push(frame.heading_to_ego(p.yaw) as f32);
        r.curvature.push(curvature as f32);
        let k = match spline.knots.binary_search_by(|v| v.total_cmp(&sc)) {
            Ok(k) => k,
            Err(k) => k.saturating_sub(1),
        };
        let lane = knot_lane.get(k.min(knot_lane.len().saturating_sub(1))).copied();
        r.speed_limit.push(lane.map_or(0.0, |l| map.lanes[l].speed_limit));
        let in_cw = map.crosswalks.iter().any(|poly| point_in_polygon((wx, wy), poly));
        r.crosswalk.push(u8::from(in_cw));
        world.push((wx, wy));
    }
    // Per red stop point, its closest station at or ahead of the SDC; the first such station.
    let rad = f64::from(cfg.red_light_radius_m);
    for sp in &reds {
        let near = world
            .iter()
            .enumerate()
            .skip(cfg.stations_behind)
            .map(|(i, w)| (i, (w.0 - sp.0).hypot(w.1 - sp.1)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, d)) = near.filter(|n| n.1 <= rad)
            && red_best.is_none_or(|b| (i as u32) < b.0)
        {
            red_best = Some((i as u32, d));
        }
    }
    r.red_light_station = red_best.map(|b| b.0);
    Ok(r)
}
