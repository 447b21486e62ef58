//! The generator's map: lanes with their graph (entry/exit lanes, neighbours, boundaries),
//! road lines and edges, crosswalks, stop signs and a phased traffic-signal plan; conversion to
//! WOMD `MapFeature`s and per-step `DynamicMapState`s; and the junction-lane conflict table
//! the agents use to take turns.

use glam::DVec2;

use super::geom::{self, Path};
use crate::womd::proto::{
    self, lane_center::LaneType, map_feature::FeatureData, road_edge::RoadEdgeType,
    road_line::RoadLineType, traffic_signal_lane_state::State,
};

/// Metres per second in one mile per hour.
pub const MPH: f64 = 0.44704;

/// How a junction lane is controlled where it starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Control {
    /// Free flow (junction priority still applies).
    None,
    /// A signal head; green in `phase` of the plan. Arrow heads show `ARROW_*` states.
    Signal {
        /// Index into [`SignalPlan::phases`].
        phase: usize,
        /// Left-turn arrow instead of a circular head.
        arrow: bool,
    },
    /// All-way or minor-road stop sign at the lane start.
    StopSign,
}

/// One lane centre line and its graph links.
#[derive(Clone, Debug)]
pub struct Lane {
    /// Map feature id.
    pub id: i64,
    /// Centre line, sampled every 0.5 m.
    pub path: Path,
    /// Speed limit, mph (as WOMD stores it).
    pub limit_mph: f64,
    /// Lane type.
    pub kind: LaneType,
    /// Inside a junction (WOMD's `interpolating`).
    pub junction: bool,
    /// Lanes leading in.
    pub entry: Vec<i64>,
    /// Lanes leading out.
    pub exit: Vec<i64>,
    /// Same-direction neighbours on the left / right.
    pub left: Vec<i64>,
    /// See `left`.
    pub right: Vec<i64>,
    /// Boundary features `(id, line type)` on the left / right (road edges use unknown type).
    pub left_bounds: Vec<(i64, RoadLineType)>,
    /// See `left_bounds`.
    pub right_bounds: Vec<(i64, RoadLineType)>,
    /// Control at the lane start.
    pub control: Control,
    /// Junction priority: 0 has right of way, higher numbers yield to lower ones.
    pub priority: u8,
}

/// One signal phase: green, then yellow, then all-red clearance, seconds.
#[derive(Clone, Copy, Debug)]
pub struct Phase {
    /// Green time, s.
    pub green: f64,
    /// Yellow time, s.
    pub yellow: f64,
    /// All-red clearance after the yellow, s.
    pub all_red: f64,
}

/// A fixed-time signal plan: phases in order, repeating, shifted by `offset` seconds.
#[derive(Clone, Debug, Default)]
pub struct SignalPlan {
    /// Phases in cycle order.
    pub phases: Vec<Phase>,
    /// Cycle time at the scenario's t = 0 (simulation time, logged step 0 is `warmup` later).
    pub offset: f64,
}

/// What a signal head shows, coarsely.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Aspect {
    /// Green.
    Go,
    /// Yellow.
    Caution,
    /// Red.
    Stop,
}

impl SignalPlan {
    /// The aspect of phase `phase` at simulation time `t`.
    pub fn aspect(&self, phase: usize, t: f64) -> Aspect {
        let cycle: f64 = self.phases.iter().map(|p| p.green + p.yellow + p.all_red).sum();
        if cycle <= 0.0 || phase >= self.phases.len() {
            return Aspect::Go;
        }
        let mut x = (t + self.offset).rem_euclid(cycle);
        for (k, p) in self.phases.iter().enumerate() {
            let len = p.green + p.yellow + p.all_red;
            if x < len {
                if k != phase {
                    return Aspect::Stop;
                }
                return if x < p.green {
                    Aspect::Go
                } else if x < p.green + p.yellow {
                    Aspect::Caution
                } else {
                    Aspect::Stop
                };
            }
            x -= len;
        }
        Aspect::Stop
    }
}

/// A junction-lane conflict: this lane's stretch `own` overlaps lane `other`'s stretch `theirs`.
#[derive(Clone, Copy, Debug)]
pub struct Conflict {
    /// The other lane (index into [`Map::lanes`]).
    pub other: usize,
    /// Arc-length range on this lane, m.
    pub own: (f64, f64),
    /// Arc-length range on the other lane, m.
    pub theirs: (f64, f64),
}

/// The whole static map plus signals, in the generator's local frame.
#[derive(Clone, Debug, Default)]
pub struct Map {
    /// Lanes; `lane_index` maps ids to positions.
    pub lanes: Vec<Lane>,
    /// Road lines `(id, type, points)`.
    pub lines: Vec<(i64, RoadLineType, Vec<DVec2>)>,
    /// Road edges `(id, type, points)`.
    pub edges: Vec<(i64, RoadEdgeType, Vec<DVec2>)>,
    /// Crosswalk polygons `(id, corners)`.
    pub crosswalks: Vec<(i64, Vec<DVec2>)>,
    /// Speed-bump polygons `(id, corners)`.
    pub speed_bumps: Vec<(i64, Vec<DVec2>)>,
    /// Stop signs `(id, controlled approach lanes, position)`.
    pub stop_signs: Vec<(i64, Vec<i64>, DVec2)>,
    /// The signal plan (empty without signals).
    pub signals: SignalPlan,
    /// Buildings that block the SDC's view (not a WOMD feature; used for occlusion only).
    pub occluders: Vec<[DVec2; 4]>,
    /// Per lane, its conflicts with other junction lanes (filled by [`Map::finish`]).
    pub conflicts: Vec<Vec<Conflict>>,
    next_id: i64,
}

impl Map {
    /// An empty map whose feature ids start at `first_id`.
    pub fn new(first_id: i64) -> Self {
        Self { next_id: first_id, ..Self::default() }
    }

    fn id(&mut self) -> i64 {
        self.next_id += 1;
        self.next_id - 1
    }

    /// Adds a lane (points are resampled every 0.5 m) and returns its id.
    pub fn add_lane(
        &mut self,
        pts: &[DVec2],
        limit_mph: f64,
        kind: LaneType,
        junction: bool,
    ) -> i64 {
        let id = self.id();
        let path = Path::new(&geom::resample(pts, 0.5));
        self.lanes.push(Lane {
            id,
            path,
            limit_mph,
            kind,
            junction,
            entry: vec![],
            exit: vec![],
            left: vec![],
            right: vec![],
            left_bounds: vec![],
            right_bounds: vec![],
            control: Control::None,
            priority: 0,
        });
        id
    }

    /// Index of a lane id.
    pub fn lane_index(&self, id: i64) -> Option<usize> {
        self.lanes.iter().position(|l| l.id == id)
    }

    /// The lane with this id. Ids come from [`Map::add_lane`], so a miss is a generator bug.
    pub fn lane(&self, id: i64) -> &Lane {
        let i = self.lane_index(id).unwrap_or(0);
        &self.lanes[i]
    }

    /// Mutable access by id.
    pub fn lane_mut(&mut self, id: i64) -> &mut Lane {
        let i = self.lane_index(id).unwrap_or(0);
        &mut self.lanes[i]
    }

    /// Links `from` → `to` in the lane graph.
    pub fn connect(&mut self, from: i64, to: i64) {
        self.lane_mut(from).exit.push(to);
        self.lane_mut(to).entry.push(from);
    }

    /// Records that `l` is the left neighbour of `r` (both same direction, side by side).
    pub fn neighbours(&mut self, l: i64, r: i64) {
        self.lane_mut(r).left.push(l);
        self.lane_mut(l).right.push(r);
    }

    /// Adds a road line and returns its id.
    pub fn add_line(&mut self, pts: Vec<DVec2>, kind: RoadLineType) -> i64 {
        let id = self.id();
        self.lines.push((id, kind, pts));
        id
    }

    /// Adds a road edge and returns its id.
    pub fn add_edge(&mut self, pts: Vec<DVec2>, kind: RoadEdgeType) -> i64 {
        let id = self.id();
        self.edges.push((id, kind, pts));
        id
    }

    /// Adds a crosswalk polygon.
    pub fn add_crosswalk(&mut self, poly: Vec<DVec2>) -> i64 {
        let id = self.id();
        self.crosswalks.push((id, poly));
        id
    }

    /// Adds a speed bump polygon.
    pub fn add_speed_bump(&mut self, poly: Vec<DVec2>) {
        let id = self.id();
        self.speed_bumps.push((id, poly));
    }

    /// Adds a stop sign controlling `lanes`.
    pub fn add_stop_sign(&mut self, lanes: Vec<i64>, pos: DVec2) {
        let id = self.id();
        self.stop_signs.push((id, lanes, pos));
    }

    /// Fills the conflict table: two junction lanes conflict where their centre lines come
    /// within `reach` metres, unless they leave the same lane (vehicles on them are queued one
    /// behind the other and car following handles them).
    pub fn finish(&mut self, reach: f64) {
        let n = self.lanes.len();
        self.conflicts = vec![vec![]; n];
        let junction: Vec<usize> = (0..n)
            .filter(|&i| self.lanes[i].junction && self.lanes[i].kind != LaneType::TypeBikeLane)
            .collect();
        let sample = |l: &Lane| -> Vec<(f64, DVec2)> {
            let len = l.path.length();
            let k = (len / 1.0).ceil().max(1.0) as usize;
            (0..=k).map(|i| len * i as f64 / k as f64).map(|s| (s, l.path.pose(s).0)).collect()
        };
        let samples: Vec<Vec<(f64, DVec2)>> =
            self.lanes.iter().map(|l| if l.junction { sample(l) } else { vec![] }).collect();
        for (ai, &a) in junction.iter().enumerate() {
            for &b in &junction[ai + 1..] {
                let (la, lb) = (&self.lanes[a], &self.lanes[b]);
                if la.entry.iter().any(|e| lb.entry.contains(e)) {
                    continue;
                }
                let mut ra = (f64::INFINITY, f64::NEG_INFINITY);
                let mut rb = ra;
                for &(sa, pa) in &samples[a] {
                    for &(sb, pb) in &samples[b] {
                        if pa.distance_squared(pb) < reach * reach {
                            ra = (ra.0.min(sa), ra.1.max(sa));
                            rb = (rb.0.min(sb), rb.1.max(sb));
                        }
                    }
                }
                if ra.0 <= ra.1 {
                    self.conflicts[a].push(Conflict { other: b, own: ra, theirs: rb });
                    self.conflicts[b].push(Conflict { other: a, own: rb, theirs: ra });
                }
            }
        }
    }

    /// The WOMD state of every signal-controlled lane at simulation time `t`.
    pub fn lane_states(&self, t: f64, tf: &Transform) -> proto::DynamicMapState {
        let lane_states = self
            .lanes
            .iter()
            .filter_map(|l| match l.control {
                Control::Signal { phase, arrow } => {
                    let state = match (self.signals.aspect(phase, t), arrow) {
                        (Aspect::Go, false) => State::LaneStateGo,
                        (Aspect::Caution, false) => State::LaneStateCaution,
                        (Aspect::Stop, false) => State::LaneStateStop,
                        (Aspect::Go, true) => State::LaneStateArrowGo,
                        (Aspect::Caution, true) => State::LaneStateArrowCaution,
                        (Aspect::Stop, true) => State::LaneStateArrowStop,
                    };
                    Some(proto::TrafficSignalLaneState {
                        lane: Some(l.id),
                        state: Some(state as i32),
                        stop_point: Some(tf.point(l.path.pose(0.0).0)),
                    })
                }
                _ => None,
            })
            .collect();
        proto::DynamicMapState { lane_states }
    }

    /// All static features as WOMD messages, in world coordinates.
    pub fn features(&self, tf: &Transform) -> Vec<proto::MapFeature> {
        let pts = |v: &[DVec2]| v.iter().map(|&p| tf.point(p)).collect::<Vec<_>>();
        let mut out = Vec::new();
        let bound = |l: &Lane, b: &(i64, RoadLineType)| proto::BoundarySegment {
            lane_start_index: Some(0),
            lane_end_index: Some(l.path.points().len() as i32 - 1),
            boundary_feature_id: Some(b.0),
            boundary_type: Some(b.1 as i32),
        };
        for l in &self.lanes {
            let last = l.path.points().len() as i32 - 1;
            let neighbour = |id: &i64, between: &[(i64, RoadLineType)]| {
                let other = self.lane(*id);
                proto::LaneNeighbor {
                    feature_id: Some(*id),
                    self_start_index: Some(0),
                    self_end_index: Some(last),
                    neighbor_start_index: Some(0),
                    neighbor_end_index: Some(other.path.points().len() as i32 - 1),
                    boundaries: between.iter().map(|b| bound(l, b)).collect(),
                }
            };
            out.push(proto::MapFeature {
                id: Some(l.id),
                feature_data: Some(FeatureData::Lane(proto::LaneCenter {
                    speed_limit_mph: Some(l.limit_mph),
                    r#type: Some(l.kind as i32),
                    interpolating: Some(l.junction),
                    polyline: pts(l.path.points()),
                    entry_lanes: l.entry.clone(),
                    exit_lanes: l.exit.clone(),
                    left_neighbors: l.left.iter().map(|id| neighbour(id, &l.left_bounds)).collect(),
                    right_neighbors: l
                        .right
                        .iter()
                        .map(|id| neighbour(id, &l.right_bounds))
                        .collect(),
                    left_boundaries: l.left_bounds.iter().map(|b| bound(l, b)).collect(),
                    right_boundaries: l.right_bounds.iter().map(|b| bound(l, b)).collect(),
                })),
            });
        }
        for (id, kind, p) in &self.lines {
            out.push(proto::MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::RoadLine(proto::RoadLine {
                    r#type: Some(*kind as i32),
                    polyline: pts(p),
                })),
            });
        }
        for (id, kind, p) in &self.edges {
            out.push(proto::MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::RoadEdge(proto::RoadEdge {
                    r#type: Some(*kind as i32),
                    polyline: pts(p),
                })),
            });
        }
        for (id, lanes, p) in &self.stop_signs {
            out.push(proto::MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::StopSign(proto::StopSign {
                    lane: lanes.clone(),
                    position: Some(tf.point(*p)),
                })),
            });
        }
        for (id, p) in &self.crosswalks {
            out.push(proto::MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::Crosswalk(proto::Crosswalk { polygon: pts(p) })),
            });
        }
        for (id, p) in &self.speed_bumps {
            out.push(proto::MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::SpeedBump(proto::SpeedBump { polygon: pts(p) })),
            });
        }
        out
    }
}

/// The rigid transform from the generator's local frame to WOMD world coordinates (real
/// scenes sit thousands of metres from an arbitrary origin, at any orientation).
#[derive(Clone, Copy, Debug)]
pub struct Transform {
    /// Rotation, rad.
    pub rot: f64,
    /// Translation, m.
    pub offset: DVec2,
}

impl Transform {
    /// Maps a local point.
    pub fn apply(&self, p: DVec2) -> DVec2 {
        geom::dir(self.rot).rotate(p) + self.offset
    }

    /// Maps a local point to a WOMD map point (z = 0).
    pub fn point(&self, p: DVec2) -> proto::MapPoint {
        let q = self.apply(p);
        proto::MapPoint::new(q.x, q.y, 0.0)
    }

    /// Maps a local heading or direction.
    pub fn heading(&self, h: f64) -> f64 {
        geom::wrap(h + self.rot)
    }

    /// Rotates a local vector.
    pub fn vector(&self, v: DVec2) -> DVec2 {
        geom::dir(self.rot).rotate(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signal_cycle() {
        let plan = SignalPlan {
            phases: vec![
                Phase { green: 10.0, yellow: 3.0, all_red: 1.0 },
                Phase { green: 5.0, yellow: 2.0, all_red: 1.0 },
            ],
            offset: 0.0,
        };
        // Cycle 22 s: phase 0 green [0,10), yellow [10,13), red [13,22).
        assert_eq!(plan.aspect(0, 9.9), Aspect::Go);
        assert_eq!(plan.aspect(0, 12.0), Aspect::Caution);
        assert_eq!(plan.aspect(0, 13.5), Aspect::Stop);
        assert_eq!(plan.aspect(1, 13.5), Aspect::Stop);
        assert_eq!(plan.aspect(1, 14.0), Aspect::Go);
        assert_eq!(plan.aspect(1, 19.5), Aspect::Caution);
        assert_eq!(plan.aspect(0, 22.0 + 1.0), Aspect::Go);
    }

    #[test]
    fn crossing_lanes_conflict() {
        let mut m = Map::new(1);
        let a = m.add_lane(
            &[DVec2::new(-10.0, 0.0), DVec2::new(10.0, 0.0)],
            25.0,
            LaneType::TypeSurfaceStreet,
            true,
        );
        let b = m.add_lane(
            &[DVec2::new(0.0, -10.0), DVec2::new(0.0, 10.0)],
            25.0,
            LaneType::TypeSurfaceStreet,
            true,
        );
        let _far = m.add_lane(
            &[DVec2::new(-10.0, 8.0), DVec2::new(10.0, 8.0)],
            25.0,
            LaneType::TypeSurfaceStreet,
            true,
        );
        m.finish(3.0);
        let ia = m.lane_index(a).unwrap_or(9);
        assert_eq!(m.conflicts[ia].len(), 1);
        let c = m.conflicts[ia][0];
        assert_eq!(m.lanes[c.other].id, b);
        // Centre lines within 3 m: a's stretch 7..13 m (1 m sampling).
        assert!((c.own.0 - 8.0).abs() <= 1.0 && (c.own.1 - 12.0).abs() <= 1.0, "{:?}", c.own);
    }
}
