//! The map as a lane graph in world coordinates: lanes with their links, boundaries and
//! signals, road lines and edges by id, crosswalk polygons; nearest-lane queries.

use std::collections::{HashMap, HashSet};

use crate::womd::proto::{Scenario, map_feature::FeatureData, traffic_signal_lane_state::State};

/// A lateral neighbour of a lane over an index range of this lane.
#[derive(Clone, Debug)]
pub struct Neighbor {
    /// Index of the neighbour lane in [`LaneMap::lanes`].
    pub lane: usize,
    /// First covered vertex of this lane.
    pub self_start: usize,
    /// Last covered vertex of this lane.
    pub self_end: usize,
}

/// A boundary (road line or edge) over an index range of a lane.
#[derive(Clone, Debug)]
pub struct Boundary {
    /// First covered vertex.
    pub start: usize,
    /// Last covered vertex.
    pub end: usize,
    /// Id of the road line or edge.
    pub feature: i64,
    /// Road-line type (0 when the boundary is a road edge).
    pub line_type: i32,
}

/// One lane centre line.
#[derive(Clone, Debug)]
pub struct Lane {
    /// Map feature id.
    pub id: i64,
    /// Vertices (x, y), m.
    pub pts: Vec<(f64, f64)>,
    /// Heading of each vertex (towards the next; the last repeats), rad.
    pub heading: Vec<f64>,
    /// Speed limit, m/s.
    pub speed_limit: f32,
    /// Lane type 0-3.
    pub lane_type: i32,
    /// Interpolating lane (inside intersections).
    pub interpolating: bool,
    /// Successor lanes (indices).
    pub exits: Vec<usize>,
    /// Predecessor lanes (indices).
    pub entries: Vec<usize>,
    /// Left neighbours.
    pub left: Vec<Neighbor>,
    /// Right neighbours.
    pub right: Vec<Neighbor>,
    /// Left boundaries.
    pub left_bounds: Vec<Boundary>,
    /// Right boundaries.
    pub right_bounds: Vec<Boundary>,
    /// Signal state at the anchor step (raw enum 0-8, 0 unknown / none).
    pub signal: i32,
    /// Stop point of the lane's signal, if any.
    pub stop_point: Option<(f64, f64)>,
    /// Controlled by a stop sign.
    pub stop_sign: bool,
}

/// A road line or edge polyline.
#[derive(Clone, Debug)]
pub struct Line {
    /// Vertices.
    pub pts: Vec<(f64, f64)>,
    /// Type: road-line type 0-8, or road-edge type + 8 for edges (the published encoding).
    pub code: i32,
}

/// Mph → m/s (exact; the published code divides by 2.237).
pub const MPH: f32 = 0.44704;

/// The map of one scenario at one anchor step.
#[derive(Clone, Debug, Default)]
pub struct LaneMap {
    /// Lanes.
    pub lanes: Vec<Lane>,
    /// Road lines and edges by id.
    pub lines: HashMap<i64, Line>,
    /// Crosswalk polygons.
    pub crosswalks: Vec<Vec<(f64, f64)>>,
}

/// Heading of each vertex of a polyline.
pub fn headings(pts: &[(f64, f64)]) -> Vec<f64> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let (a, b) = if i + 1 < n {
                (pts[i], pts[i + 1])
            } else if n >= 2 {
                (pts[n - 2], pts[n - 1])
            } else {
                return 0.0;
            };
            (b.1 - a.1).atan2(b.0 - a.0)
        })
        .collect()
}

/// |a − b| as an angle in [0, π].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    super::frame::wrap_angle(a - b).abs()
}

impl LaneMap {
    /// Builds the map; signals are those of `anchor`'s dynamic map state.
    pub fn new(scenario: &Scenario, anchor: usize) -> Self {
        let mut m = LaneMap::default();
        let mut ids = HashMap::new();
        let mut raw = Vec::new();
        let mut stop_lanes = HashSet::new();
        for f in &scenario.map_features {
            match &f.feature_data {
                Some(FeatureData::Lane(l)) if !l.polyline.is_empty() => {
                    ids.insert(f.id(), m.lanes.len());
                    let pts: Vec<(f64, f64)> = l.polyline.iter().map(|p| (p.x(), p.y())).collect();
                    m.lanes.push(Lane {
                        id: f.id(),
                        heading: headings(&pts),
                        pts,
                        speed_limit: l.speed_limit_mph() as f32 * MPH,
                        lane_type: l.r#type() as i32,
                        interpolating: l.interpolating(),
                        exits: vec![],
                        entries: vec![],
                        left: vec![],
                        right: vec![],
                        left_bounds: vec![],
                        right_bounds: vec![],
                        signal: 0,
                        stop_point: None,
                        stop_sign: false,
                    });
                    raw.push(l);
                }
                Some(FeatureData::RoadLine(l)) => {
                    m.lines.insert(
                        f.id(),
                        Line {
                            pts: l.polyline.iter().map(|p| (p.x(), p.y())).collect(),
                            code: l.r#type() as i32,
                        },
                    );
                }
                Some(FeatureData::RoadEdge(e)) => {
                    m.lines.insert(
                        f.id(),
                        Line {
                            pts: e.polyline.iter().map(|p| (p.x(), p.y())).collect(),
                            code: e.r#type() as i32 + 8,
                        },
                    );
                }
                Some(FeatureData::Crosswalk(c)) if c.polygon.len() >= 3 => {
                    m.crosswalks.push(c.polygon.iter().map(|p| (p.x(), p.y())).collect());
                }
                Some(FeatureData::StopSign(s)) => stop_lanes.extend(s.lane.iter().copied()),
                _ => {}
            }
        }
        let idx =
            |v: &[i64]| -> Vec<usize> { v.iter().filter_map(|id| ids.get(id).copied()).collect() };
        let clamp = |i: i32, n: usize| (i.max(0) as usize).min(n.saturating_sub(1));
        for (lane, l) in m.lanes.iter_mut().zip(&raw) {
            let n = lane.pts.len();
            lane.exits = idx(&l.exit_lanes);
            lane.entries = idx(&l.entry_lanes);
            let nb = |v: &[crate::womd::proto::LaneNeighbor]| -> Vec<Neighbor> {
                v.iter()
                    .filter_map(|x| {
                        let lane = *ids.get(&x.feature_id())?;
                        Some(Neighbor {
                            lane,
                            self_start: clamp(x.self_start_index(), n),
                            self_end: clamp(x.self_end_index(), n),
                        })
                    })
                    .collect()
            };
            lane.left = nb(&l.left_neighbors);
            lane.right = nb(&l.right_neighbors);
            let bd = |v: &[crate::womd::proto::BoundarySegment]| -> Vec<Boundary> {
                v.iter()
                    .map(|b| Boundary {
                        start: clamp(b.lane_start_index(), n),
                        end: clamp(b.lane_end_index(), n),
                        feature: b.boundary_feature_id(),
                        line_type: b.boundary_type() as i32,
                    })
                    .collect()
            };
            lane.left_bounds = bd(&l.left_boundaries);
            lane.right_bounds = bd(&l.right_boundaries);
            lane.stop_sign = stop_lanes.contains(&lane.id);
        }
        if let Some(d) = scenario.dynamic_map_states.get(anchor) {
            for ls in &d.lane_states {
                if let Some(&i) = ls.lane.and_then(|l| ids.get(&l)) {
                    m.lanes[i].signal = ls.state() as i32;
                    m.lanes[i].stop_point = ls.stop_point.map(|p| (p.x(), p.y()));
                }
            }
        }
        m
    }

    /// Nearest lane vertex to (x, y) whose heading is within `tol` rad of `heading` and
    /// within `radius` m: (lane, vertex, distance).
    pub fn snap(
        &self,
        x: f64,
        y: f64,
        heading: f64,
        tol: f64,
        radius: f64,
    ) -> Option<(usize, usize, f64)> {
        let mut best: Option<(usize, usize, f64)> = None;
        let r2 = radius * radius;
        for (li, l) in self.lanes.iter().enumerate() {
            for (pi, p) in l.pts.iter().enumerate() {
                let d2 = (p.0 - x).powi(2) + (p.1 - y).powi(2);
                if d2 <= r2
                    && best.is_none_or(|b| d2 < b.2)
                    && angle_diff(l.heading[pi], heading) <= tol
                {
                    best = Some((li, pi, d2));
                }
            }
        }
        best.map(|(l, p, d2)| (l, p, d2.sqrt()))
    }

    /// Lanes with a vertex within `radius` of (x, y) heading less than 90° away, each with
    /// its nearest such vertex, nearest first.
    pub fn lanes_near(
        &self,
        x: f64,
        y: f64,
        heading: f64,
        radius: f64,
    ) -> Vec<(usize, usize, f64)> {
        let mut out = Vec::new();
        for (li, l) in self.lanes.iter().enumerate() {
            let mut best: Option<(usize, f64)> = None;
            for (pi, p) in l.pts.iter().enumerate() {
                let d = (p.0 - x).hypot(p.1 - y);
                if d <= radius
                    && best.is_none_or(|b| d < b.1)
                    && angle_diff(l.heading[pi], heading) < std::f64::consts::FRAC_PI_2
                {
                    best = Some((pi, d));
                }
            }
            if let Some((pi, d)) = best {
                out.push((li, pi, d));
            }
        }
        out.sort_by(|a, b| a.2.total_cmp(&b.2));
        out
    }
}

/// Point-in-polygon (even-odd rule).
pub fn point_in_polygon(p: (f64, f64), poly: &[(f64, f64)]) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + n - 1) % n]);
        if (a.1 > p.1) != (b.1 > p.1) && p.0 < (b.0 - a.0) * (p.1 - a.1) / (b.1 - a.1) + a.0 {
            inside = !inside;
        }
    }
    inside
}

/// Nearest point on a polyline to `p`: (point, heading of that segment, distance).
pub fn nearest_on_polyline(p: (f64, f64), pts: &[(f64, f64)]) -> Option<((f64, f64), f64, f64)> {
    if pts.len() == 1 {
        let d = (pts[0].0 - p.0).hypot(pts[0].1 - p.1);
        return Some((pts[0], 0.0, d));
    }
    let mut best: Option<((f64, f64), f64, f64)> = None;
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let l2 = dx * dx + dy * dy;
        let t = if l2 > 0.0 {
            (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = (a.0 + t * dx, a.1 + t * dy);
        let d = (q.0 - p.0).hypot(q.1 - p.1);
        if best.is_none_or(|b| d < b.2) {
            best = Some((q, dy.atan2(dx), d));
        }
    }
    best
}

/// True for the red signal states (stop, arrow stop, flashing stop).
pub fn is_red(state: i32) -> bool {
    State::try_from(state).is_ok_and(|s| s.is_stop())
}
