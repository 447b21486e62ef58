//! Vector inputs in the ego frame: agent histories, the SDC's route lanes, nearby crosswalks.
//!
//! - **Agents**: the SDC first, then up to `max_agents − 1` neighbours valid at the anchor step
//!   with at least one box sample point inside the grid (the code's rule), sorted by distance
//!   to the SDC. Per step (x, y, vx, vy, heading); padding and invalid steps are 0.
//! - **Route lanes**: lane sequences from a depth-first search along exit lanes, starting on
//!   the lanes near the SDC (heading within 90°) and their left/right neighbours; the
//!   `route_lanes` sequences whose points come closest to the SDC's **final logged position**
//!   are kept (privileged, as in the published code). Points every `lane_point_spacing_m` from
//!   the SDC's projection, 17 features each ([`LANE_FEATURES`]).
//! - **Crosswalks**: polygons meeting a trapezoid ahead of the SDC (oriented by its heading;
//!   the code used vx by mistake), nearest first; perimeter resampled to (x, y, heading).

use super::frame::EgoFrame;
use super::lanes::{Lane, LaneMap, headings, nearest_on_polyline, point_in_polygon};
use super::raster::{BoxSampler, GridTracks};
use super::{FeatureConfig, VectorConfig};
use crate::womd::proto::{Scenario, track::ObjectType};

/// Per-step agent features: x, y, vx, vy, heading (ego frame; m, m/s, rad).
pub const AGENT_FEATURES: usize = 5;
/// Agent types, one-hot order: vehicle, pedestrian, cyclist, other.
pub const AGENT_TYPES: usize = 4;
/// Route-lane point features (the published layout): 0-2 centre x, y, heading; 3-5 left
/// boundary nearest point x, y, heading; 6-8 right boundary; 9 speed limit m/s; 10 lane type;
/// 11 left boundary type (road line 0-8, road edge 8 + edge type); 12 right boundary type;
/// 13 signal state 0-8 at the anchor step; 14 signal stop point within `stop_point_radius_m`;
/// 15 interpolating; 16 stop-sign controlled.
pub const LANE_FEATURES: usize = 17;
/// Route-lane features 0..10 are numbers (positions, headings, speed limit).
pub const LANE_CONTINUOUS_FEATURES: usize = 10;
/// The categorical route-lane features as (feature index, number of codes), the vocabularies
/// of the released code's seven lane embeddings: lane type 4, left and right boundary type 11
/// each, signal state 9, stop point, interpolating and stop sign 2 each.
pub const LANE_CATEGORIES: [(usize, usize); 7] =
    [(10, 4), (11, 11), (12, 11), (13, 9), (14, 2), (15, 2), (16, 2)];
/// Crosswalk point features: x, y, heading.
pub const CROSSWALK_FEATURES: usize = 3;

/// Agent vectors, `A = max_agents`, `T = history_steps`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentVectors {
    /// `[A][T][AGENT_FEATURES]`.
    pub states: Vec<f32>,
    /// `[A][T]`, 1 where the state is valid.
    pub valid: Vec<u8>,
    /// `[A][AGENT_TYPES]` one-hot (all 0 for padding).
    pub types: Vec<u8>,
    /// `[A][2]` length, width at the anchor step, m.
    pub size: Vec<f32>,
    /// `[A]` track index in the scenario, −1 for padding.
    pub track: Vec<i32>,
}

fn type_slot(t: ObjectType) -> usize {
    match t {
        ObjectType::TypeVehicle => 0,
        ObjectType::TypePedestrian => 1,
        ObjectType::TypeCyclist => 2,
        _ => 3,
    }
}

/// Builds the agent vectors.
pub fn agent_vectors(
    scenario: &Scenario,
    tracks: &GridTracks,
    frame: &EgoFrame,
    cfg: &FeatureConfig,
    anchor: usize,
) -> AgentVectors {
    let a_n = cfg.vectors.max_agents;
    let t_n = cfg.history_steps;
    let sdc = tracks.sdc;
    let mut sampler = BoxSampler::new(&cfg.grid);
    let mut cands: Vec<(f64, usize)> = Vec::new();
    for (i, t) in scenario.tracks.iter().enumerate() {
        let Some(s) = t.states.get(anchor).filter(|s| s.valid()) else { continue };
        if i == sdc || !sampler.any_in_grid(&tracks.boxes[i][anchor]) {
            continue;
        }
        let (x, y) = frame.to_ego(s.center_x(), s.center_y());
        cands.push((x.hypot(y), i));
    }
    cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let order: Vec<usize> =
        std::iter::once(sdc).chain(cands.into_iter().map(|c| c.1)).take(a_n).collect();
    let mut v = AgentVectors {
        states: vec![0.0; a_n * t_n * AGENT_FEATURES],
        valid: vec![0; a_n * t_n],
        types: vec![0; a_n * AGENT_TYPES],
        size: vec![0.0; a_n * 2],
        track: vec![-1; a_n],
    };
    let first = anchor + 1 - t_n;
    for (a, &ti) in order.iter().enumerate() {
        let tr = &scenario.tracks[ti];
        v.track[a] = ti as i32;
        v.types[a * AGENT_TYPES + type_slot(tr.object_type())] = 1;
        if let Some(s) = tr.states.get(anchor) {
            v.size[a * 2] = s.length();
            v.size[a * 2 + 1] = s.width();
        }
        for t in 0..t_n {
            let Some(s) = tr.states.get(first + t).filter(|s| s.valid()) else { continue };
            let (x, y) = frame.to_ego(s.center_x(), s.center_y());
            let (vx, vy) =
                frame.rotate_to_ego(f64::from(s.velocity_x()), f64::from(s.velocity_y()));
            let o = (a * t_n + t) * AGENT_FEATURES;
            let h = frame.heading_to_ego(f64::from(s.heading()));
            v.states[o..o + AGENT_FEATURES]
                .copy_from_slice(&[x as f32, y as f32, vx as f32, vy as f32, h as f32]);
            v.valid[a * t_n + t] = 1;
        }
    }
    v
}

/// Route-lane vectors: `[L][P][LANE_FEATURES]` and `[L][P]` validity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LaneVectors {
    /// Features, ego frame.
    pub points: Vec<f32>,
    /// 1 where the point exists.
    pub valid: Vec<u8>,
}

/// A candidate lane sequence: lanes in order and the start vertex on the first.
type Seq = (Vec<usize>, usize);

fn dfs(
    map: &LaneMap,
    seq: &mut Vec<usize>,
    len: f64,
    need: f64,
    out: &mut Vec<Vec<usize>>,
    limit: usize,
) {
    let last = *seq.last().unwrap_or(&0);
    let exits = &map.lanes[last].exits;
    if len >= need || exits.is_empty() || seq.len() > 12 || out.len() >= limit {
        out.push(seq.clone());
        return;
    }
    for &e in exits {
        if seq.contains(&e) {
            continue;
        }
        seq.push(e);
        let l = lane_len(&map.lanes[e], 0);
        dfs(map, seq, len + l, need, out, limit);
        seq.pop();
    }
}

fn lane_len(l: &Lane, from: usize) -> f64 {
    l.pts.windows(2).skip(from).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum()
}

/// One resampled lane point with its source (lane, vertex).
struct LanePoint {
    p: (f64, f64),
    heading: f64,
    lane: usize,
    vertex: usize,
}

/// Resamples a lane sequence every `step` m from its start vertex, `n` points at most.
fn resample_seq(map: &LaneMap, seq: &Seq, step: f64, n: usize) -> Vec<LanePoint> {
    let mut verts: Vec<((f64, f64), usize, usize)> = Vec::new();
    for (j, &l) in seq.0.iter().enumerate() {
        let from = if j == 0 { seq.1 } else { 0 };
        for (vi, &p) in map.lanes[l].pts.iter().enumerate().skip(from) {
            if verts.last().is_none_or(|q| (q.0.0 - p.0).hypot(q.0.1 - p.1) > 1e-6) {
                verts.push((p, l, vi));
            }
        }
    }
    let mut out = Vec::with_capacity(n);
    if verts.is_empty() {
        return out;
    }
    let mut target = 0.0;
    let mut acc = 0.0;
    for w in verts.windows(2) {
        let (a, b) = (w[0].0, w[1].0);
        let seg = (b.0 - a.0).hypot(b.1 - a.1);
        let heading = (b.1 - a.1).atan2(b.0 - a.0);
        while target <= acc + seg && out.len() < n {
            let t = if seg > 0.0 { (target - acc) / seg } else { 0.0 };
            out.push(LanePoint {
                p: (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)),
                heading,
                lane: w[0].1,
                vertex: w[0].2,
            });
            target += step;
        }
        acc += seg;
    }
    if out.is_empty() {
        out.push(LanePoint { p: verts[0].0, heading: 0.0, lane: verts[0].1, vertex: verts[0].2 });
    }
    out
}

/// Builds the route-lane vectors (see the module docs).
pub fn lane_vectors(
    scenario: &Scenario,
    map: &LaneMap,
    frame: &EgoFrame,
    sdc: usize,
    vc: &VectorConfig,
) -> LaneVectors {
    let (l_n, p_n) = (vc.route_lanes, vc.lane_points);
    let mut out =
        LaneVectors { points: vec![0.0; l_n * p_n * LANE_FEATURES], valid: vec![0; l_n * p_n] };
    let step = f64::from(vc.lane_point_spacing_m);
    let need = step * p_n as f64;
    // Lanes near the SDC, growing the radius until some are found.
    let mut r = f64::from(vc.lane_search_m);
    let mut near = Vec::new();
    while near.is_empty() && r <= f64::from(vc.lane_search_max_m) {
        near = map.lanes_near(frame.x, frame.y, frame.heading, r);
        r += f64::from(vc.lane_search_m);
    }
    let mut starts: Vec<(usize, usize)> = near.iter().map(|n| (n.0, n.1)).collect();
    for &(l, v, _) in &near {
        for nb in map.lanes[l].left.iter().chain(&map.lanes[l].right) {
            if (nb.self_start..=nb.self_end).contains(&v) && !starts.iter().any(|s| s.0 == nb.lane)
            {
                let nl = &map.lanes[nb.lane];
                let nv = nl.pts.iter().enumerate().min_by(|a, b| {
                    let da = (a.1.0 - frame.x).hypot(a.1.1 - frame.y);
                    let db = (b.1.0 - frame.x).hypot(b.1.1 - frame.y);
                    da.total_cmp(&db)
                });
                if let Some((nv, _)) = nv {
                    starts.push((nb.lane, nv));
                }
            }
        }
    }
    let mut seqs: Vec<Seq> = Vec::new();
    for &(l, v) in &starts {
        let mut found = Vec::new();
        dfs(
            map,
            &mut vec![l],
            lane_len(&map.lanes[l], v),
            need,
            &mut found,
            4 * vc.lane_candidates.max(1),
        );
        seqs.extend(found.into_iter().map(|s| (s, v)));
    }
    // Privileged selection: the sequences closest to the SDC's final logged position.
    let goal = scenario.tracks[sdc]
        .states
        .iter()
        .rev()
        .find(|s| s.valid())
        .map(|s| (s.center_x(), s.center_y()));
    let mut scored: Vec<(f64, Vec<LanePoint>)> = seqs
        .iter()
        .map(|s| {
            let pts = resample_seq(map, s, step, p_n);
            let d = goal.map_or(0.0, |g| {
                pts.iter().map(|q| (q.p.0 - g.0).hypot(q.p.1 - g.1)).fold(f64::INFINITY, f64::min)
            });
            (d, pts)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut kept: Vec<Vec<LanePoint>> = Vec::new();
    for (_, pts) in scored {
        // Drop duplicates (same first and last point as one already kept).
        let dup = kept.iter().any(|k| {
            let same = |a: &LanePoint, b: &LanePoint| (a.p.0 - b.p.0).hypot(a.p.1 - b.p.1) < 0.1;
            k.len() == pts.len()
                && same(&k[0], &pts[0])
                && same(&k[k.len() - 1], &pts[pts.len() - 1])
        });
        if !dup && kept.len() < l_n {
            kept.push(pts);
        }
    }
    let stop_r = f64::from(vc.stop_point_radius_m);
    for (li, pts) in kept.iter().enumerate() {
        for (pi, q) in pts.iter().enumerate() {
            let lane = &map.lanes[q.lane];
            let (ex, ey) = frame.to_ego(q.p.0, q.p.1);
            let mut f = [0f32; LANE_FEATURES];
            f[0] = ex as f32;
            f[1] = ey as f32;
            f[2] = frame.heading_to_ego(q.heading) as f32;
            for (side, bounds) in [(0usize, &lane.left_bounds), (1, &lane.right_bounds)] {
                let b = bounds.iter().find(|b| (b.start..=b.end).contains(&q.vertex));
                if let Some((bp, bh, code)) = b.and_then(|b| {
                    let line = map.lines.get(&b.feature)?;
                    let (p, h, _) = nearest_on_polyline(q.p, &line.pts)?;
                    let code = if b.line_type == 0 { line.code.max(0) } else { b.line_type };
                    Some((p, h, code))
                }) {
                    let (bx, by) = frame.to_ego(bp.0, bp.1);
                    let o = 3 + side * 3;
                    f[o] = bx as f32;
                    f[o + 1] = by as f32;
                    f[o + 2] = frame.heading_to_ego(bh) as f32;
                    f[11 + side] = code as f32;
                }
            }
            f[9] = lane.speed_limit;
            f[10] = lane.lane_type as f32;
            f[13] = lane.signal as f32;
            f[14] = f32::from(u8::from(
                map.lanes
                    .iter()
                    .filter_map(|l| l.stop_point)
                    .any(|sp| (sp.0 - q.p.0).hypot(sp.1 - q.p.1) <= stop_r),
            ));
            f[15] = f32::from(u8::from(lane.interpolating));
            f[16] = f32::from(u8::from(lane.stop_sign));
            let o = (li * p_n + pi) * LANE_FEATURES;
            out.points[o..o + LANE_FEATURES].copy_from_slice(&f);
            out.valid[li * p_n + pi] = 1;
        }
    }
    out
}

/// Crosswalk vectors: `[C][P][CROSSWALK_FEATURES]` and `[C]` validity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CrosswalkVectors {
    /// Perimeter points (x, y, heading), ego frame.
    pub points: Vec<f32>,
    /// 1 where the crosswalk exists.
    pub valid: Vec<u8>,
}

fn segments_cross(a: (f64, f64), b: (f64, f64), c: (f64, f64), d: (f64, f64)) -> bool {
    let o = |p: (f64, f64), q: (f64, f64), r: (f64, f64)| {
        (q.0 - p.0) * (r.1 - p.1) - (q.1 - p.1) * (r.0 - p.0)
    };
    let (d1, d2, d3, d4) = (o(c, d, a), o(c, d, b), o(a, b, c), o(a, b, d));
    (d1 > 0.0) != (d2 > 0.0) && (d3 > 0.0) != (d4 > 0.0)
}

/// Builds the crosswalk vectors.
pub fn crosswalk_vectors(map: &LaneMap, frame: &EgoFrame, vc: &VectorConfig) -> CrosswalkVectors {
    let (c_n, p_n) = (vc.crosswalks, vc.crosswalk_points);
    let mut out =
        CrosswalkVectors { points: vec![0.0; c_n * p_n * CROSSWALK_FEATURES], valid: vec![0; c_n] };
    let (l, n, f) = (
        f64::from(vc.cone_length_m),
        f64::from(vc.cone_near_half_m),
        f64::from(vc.cone_far_half_m),
    );
    let cone = [(0.0, -n), (l, -f), (l, f), (0.0, n)];
    let mut hits: Vec<(f64, Vec<(f64, f64)>)> = Vec::new();
    for poly in &map.crosswalks {
        let ego: Vec<(f64, f64)> = poly.iter().map(|p| frame.to_ego(p.0, p.1)).collect();
        let meets = ego.iter().any(|&p| point_in_polygon(p, &cone))
            || cone.iter().any(|&c| point_in_polygon(c, &ego))
            || (0..ego.len()).any(|i| {
                (0..4).any(|j| {
                    segments_cross(ego[i], ego[(i + 1) % ego.len()], cone[j], cone[(j + 1) % 4])
                })
            });
        if meets {
            let d = ego.iter().map(|p| p.0.hypot(p.1)).fold(f64::INFINITY, f64::min);
            hits.push((d, ego));
        }
    }
    hits.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (ci, (_, ego)) in hits.iter().take(c_n).enumerate() {
        let mut closed = ego.clone();
        closed.push(ego[0]);
        let per: f64 = closed.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum();
        let hs = headings(&closed);
        let mut acc = 0.0;
        let mut seg = 0;
        for pi in 0..p_n {
            let target = per * pi as f64 / p_n as f64;
            while seg + 2 < closed.len()
                && acc
                    + (closed[seg + 1].0 - closed[seg].0).hypot(closed[seg + 1].1 - closed[seg].1)
                    < target
            {
                acc += (closed[seg + 1].0 - closed[seg].0).hypot(closed[seg + 1].1 - closed[seg].1);
                seg += 1;
            }
            let (a, b) = (closed[seg], closed[seg + 1]);
            let sl = (b.0 - a.0).hypot(b.1 - a.1);
            let t = if sl > 0.0 { ((target - acc) / sl).clamp(0.0, 1.0) } else { 0.0 };
            let o = (ci * p_n + pi) * CROSSWALK_FEATURES;
            out.points[o] = (a.0 + t * (b.0 - a.0)) as f32;
            out.points[o + 1] = (a.1 + t * (b.1 - a.1)) as f32;
            out.points[o + 2] = hs[seg] as f32;
        }
        out.valid[ci] = 1;
    }
    out
}
