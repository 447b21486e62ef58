//! Road-network builders shared by the families: a multi-lane two-way road along a reference
//! curve (lanes split into pieces linked by entry/exit lanes, neighbours, painted lines and
//! road edges as boundaries, optional bike lane), and a junction joining such roads (turn
//! lanes, signal heads or stop signs, crosswalks, kerb returns, sidewalk walkways).

use glam::DVec2;

use super::geom::{self, Path, dir, hermite, left, offset};
use super::map::{Control, Map, Phase, SignalPlan};
use crate::womd::proto::{lane_center::LaneType, road_edge::RoadEdgeType, road_line::RoadLineType};

/// Lane width used by the families, m.
pub const LANE_W: f64 = 3.6;
/// Bike-lane width, m.
pub const BIKE_W: f64 = 1.8;

/// How to build one road.
#[derive(Clone, Copy, Debug)]
pub struct RoadSpec {
    /// Lanes along the reference direction (on its right).
    pub n_fwd: usize,
    /// Lanes against it (on its left).
    pub n_bwd: usize,
    /// Speed limit, mph.
    pub limit_mph: f64,
    /// Lane type of the motor lanes.
    pub kind: LaneType,
    /// A bike lane outside the forward lanes.
    pub bike: bool,
    /// Lane pieces along the length (WOMD splits lanes at graph nodes).
    pub pieces: usize,
    /// Draw road edges (junction legs get theirs from the junction).
    pub edges: bool,
}

/// Lane chains of a built road, innermost lane first, each chain in driving order.
#[derive(Clone, Debug, Default)]
pub struct Road {
    /// Forward chains.
    pub fwd: Vec<Vec<i64>>,
    /// Backward chains.
    pub bwd: Vec<Vec<i64>>,
    /// The forward-side bike lane chain, if any.
    pub bike: Vec<i64>,
    /// Lateral offset of the outer kerb on the forward / backward side, m.
    pub kerb: (f64, f64),
}

fn split(pts: &[DVec2], pieces: usize) -> Vec<Vec<DVec2>> {
    let path = Path::new(pts);
    let len = path.length();
    let pieces = pieces.max(1);
    (0..pieces)
        .map(|p| {
            let (a, b) = (len * p as f64 / pieces as f64, len * (p + 1) as f64 / pieces as f64);
            let n = ((b - a) / 0.5).ceil().max(1.0) as usize;
            (0..=n).map(|i| path.pose(a + (b - a) * i as f64 / n as f64).0).collect()
        })
        .collect()
}

/// Builds a two-way road along `reference`.
pub fn road(map: &mut Map, reference: &[DVec2], spec: RoadSpec) -> Road {
    let parts = split(reference, spec.pieces);
    let lane_side =
        |map: &mut Map, lateral: f64, reverse: bool, kind: LaneType, limit: f64| -> Vec<i64> {
            let mut ids: Vec<i64> = parts
                .iter()
                .map(|piece| {
                    let mut p = offset(piece, lateral);
                    if reverse {
                        p.reverse();
                    }
                    map.add_lane(&p, limit, kind, false)
                })
                .collect();
            if reverse {
                ids.reverse();
            }
            for w in ids.windows(2) {
                map.connect(w[0], w[1]);
            }
            ids
        };
    let w = LANE_W;
    let mut r = Road::default();
    for k in 0..spec.n_fwd {
        r.fwd.push(lane_side(map, -(k as f64 + 0.5) * w, false, spec.kind, spec.limit_mph));
    }
    for k in 0..spec.n_bwd {
        r.bwd.push(lane_side(map, (k as f64 + 0.5) * w, true, spec.kind, spec.limit_mph));
    }
    if spec.bike {
        r.bike = lane_side(
            map,
            -(spec.n_fwd as f64 * w + BIKE_W / 2.0),
            false,
            LaneType::TypeBikeLane,
            spec.limit_mph,
        );
    }
    // Painted lines, full length.
    let line = |map: &mut Map, lat: f64, kind| map.add_line(offset(reference, lat), kind);
    let centre = if spec.n_bwd > 0 {
        (line(map, 0.0, RoadLineType::TypeSolidDoubleYellow), RoadLineType::TypeSolidDoubleYellow)
    } else {
        (line(map, 0.0, RoadLineType::TypeSolidSingleYellow), RoadLineType::TypeSolidSingleYellow)
    };
    let dividers = |map: &mut Map, n: usize, sign: f64| -> Vec<(i64, RoadLineType)> {
        (1..n)
            .map(|k| {
                (
                    line(map, sign * k as f64 * w, RoadLineType::TypeBrokenSingleWhite),
                    RoadLineType::TypeBrokenSingleWhite,
                )
            })
            .collect()
    };
    let fdiv = dividers(map, spec.n_fwd, -1.0);
    let bdiv = dividers(map, spec.n_bwd, 1.0);
    let fout = (spec.n_fwd > 0).then(|| {
        (
            line(map, -(spec.n_fwd as f64) * w, RoadLineType::TypeSolidSingleWhite),
            RoadLineType::TypeSolidSingleWhite,
        )
    });
    let bout = (spec.n_bwd > 0).then(|| {
        (
            line(map, spec.n_bwd as f64 * w, RoadLineType::TypeSolidSingleWhite),
            RoadLineType::TypeSolidSingleWhite,
        )
    });
    let fkerb = spec.n_fwd as f64 * w + if spec.bike { BIKE_W + 0.3 } else { 0.5 };
    let bkerb = spec.n_bwd as f64 * w + 0.5;
    r.kerb = (fkerb, bkerb);
    let mut fedge = None;
    let mut bedge = None;
    if spec.edges {
        fedge = Some((
            map.add_edge(offset(reference, -fkerb), RoadEdgeType::TypeRoadEdgeBoundary),
            RoadLineType::TypeUnknown,
        ));
        let kind = if spec.n_bwd == 0 {
            RoadEdgeType::TypeRoadEdgeMedian
        } else {
            RoadEdgeType::TypeRoadEdgeBoundary
        };
        bedge = Some((
            map.add_edge(offset(reference, if spec.n_bwd == 0 { 0.5 } else { bkerb }), kind),
            RoadLineType::TypeUnknown,
        ));
    }
    // Boundaries and neighbours, per piece.
    let side = |chains: &[Vec<i64>],
                div: &[(i64, RoadLineType)],
                outer: Option<(i64, RoadLineType)>,
                map: &mut Map| {
        for (k, chain) in chains.iter().enumerate() {
            let lb = if k == 0 { Some(centre) } else { Some(div[k - 1]) };
            let rb = if k + 1 == chains.len() { outer } else { Some(div[k]) };
            for &id in chain {
                let lane = map.lane_mut(id);
                lane.left_bounds.extend(lb);
                lane.right_bounds.extend(rb);
            }
            if k > 0 {
                for (&l, &rr) in chains[k - 1].iter().zip(chain) {
                    map.neighbours(l, rr);
                }
            }
        }
    };
    side(&r.fwd, &fdiv, fout.or(fedge), map);
    side(&r.bwd, &bdiv, bout.or(bedge), map);
    if let Some(outer) = fout {
        for &id in &r.bike {
            map.lane_mut(id).left_bounds.push(outer);
            if let Some(e) = fedge {
                map.lane_mut(id).right_bounds.push(e);
            }
        }
    }
    r
}

/// One leg of a junction.
#[derive(Clone, Copy, Debug)]
pub struct Leg {
    /// Direction from the centre outward, rad.
    pub angle: f64,
    /// Lanes each way.
    pub n: usize,
    /// Limit, mph.
    pub limit_mph: f64,
    /// Length from the stop line outward, m.
    pub len: f64,
    /// Stop sign on the approach.
    pub stop_sign: bool,
}

/// A turn movement through a junction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Turn {
    /// Straight on.
    Straight,
    /// Left turn.
    Left,
    /// Right turn.
    Right,
}

/// One junction lane.
#[derive(Clone, Copy, Debug)]
pub struct Move {
    /// Leg it comes from / goes to.
    pub from: usize,
    /// Approach lane index (0 innermost).
    pub k_from: usize,
    /// Target leg.
    pub to: usize,
    /// Exit lane index.
    pub k_to: usize,
    /// The junction lane id.
    pub lane: i64,
    /// Turn.
    pub turn: Turn,
}

/// A built junction.
#[derive(Clone, Debug)]
pub struct Junction {
    /// The legs as given.
    pub legs: Vec<Leg>,
    /// Per leg, its road (`bwd` chains approach the centre, `fwd` chains leave it).
    pub roads: Vec<Road>,
    /// Junction lanes.
    pub moves: Vec<Move>,
    /// Distance from the centre to the crosswalk centre lines, m.
    pub r_cross: f64,
}

impl Junction {
    /// Outward unit vector of leg `m`.
    pub fn u(&self, m: usize) -> DVec2 {
        dir(self.legs[m].angle)
    }

    /// The full lane route for a movement.
    pub fn route(&self, mv: &Move) -> Vec<i64> {
        let mut r = self.roads[mv.from].bwd[mv.k_from].clone();
        r.push(mv.lane);
        r.extend_from_slice(&self.roads[mv.to].fwd[mv.k_to]);
        r
    }

    /// Lateral offset of the sidewalk walkway on leg `m`, m.
    pub fn walk_offset(&self, m: usize) -> f64 {
        self.legs[m].n as f64 * LANE_W + 2.0
    }
}

fn leg_index(legs: &[Leg], angle: f64) -> Option<usize> {
    legs.iter().position(|l| geom::wrap(l.angle - angle).abs() < 0.3)
}

/// Builds a junction at the origin. With `signals`, a four-phase plan (through+right then
/// protected left for legs 0/2, then for legs 1/3) controls every approach; otherwise legs with
/// `stop_sign` get stop signs and the rest have priority (left turns yield).
pub fn junction(
    map: &mut Map,
    legs: &[Leg],
    signals: Option<[Phase; 4]>,
    offset_s: f64,
) -> Junction {
    let nmax = legs.iter().map(|l| l.n).max().unwrap_or(1) as f64;
    let r_stop = nmax * LANE_W + 5.0;
    let r_cross = r_stop - 2.55;
    let mut roads = Vec::new();
    for leg in legs {
        let u = dir(leg.angle);
        let reference = geom::resample(&[u * r_stop, u * (r_stop + leg.len)], 0.5);
        let spec = RoadSpec {
            n_fwd: leg.n,
            n_bwd: leg.n,
            limit_mph: leg.limit_mph,
            kind: LaneType::TypeSurfaceStreet,
            bike: false,
            pieces: 2,
            edges: false,
        };
        roads.push(road(map, &reference, spec));
    }
    let mut moves = Vec::new();
    for (m, leg) in legs.iter().enumerate() {
        let (um, hin) = (dir(leg.angle), leg.angle + std::f64::consts::PI);
        for (turn, da) in [
            (Turn::Straight, std::f64::consts::PI),
            (Turn::Left, -std::f64::consts::FRAC_PI_2),
            (Turn::Right, std::f64::consts::FRAC_PI_2),
        ] {
            let Some(to) = leg_index(legs, leg.angle + da) else { continue };
            let nt = legs[to].n;
            let pairs: Vec<(usize, usize)> = match turn {
                Turn::Straight => (0..leg.n.min(nt)).map(|k| (k, k)).collect(),
                Turn::Left => vec![(0, 0)],
                Turn::Right => vec![(leg.n - 1, nt - 1)],
            };
            let ut = dir(legs[to].angle);
            for (kf, kt) in pairs {
                let p0 = um * r_stop + left(um) * ((kf as f64 + 0.5) * LANE_W);
                let p1 = ut * r_stop - left(ut) * ((kt as f64 + 0.5) * LANE_W);
                let pts = hermite(p0, hin, p1, legs[to].angle, 0.5);
                let limit = leg.limit_mph.min(legs[to].limit_mph);
                let id = map.add_lane(&pts, limit, LaneType::TypeSurfaceStreet, true);
                let from_lane = *roads[m].bwd[kf].last().unwrap_or(&id);
                let to_lane = roads[to].fwd[kt][0];
                map.connect(from_lane, id);
                map.connect(id, to_lane);
                let lane = map.lane_mut(id);
                lane.control = match signals {
                    Some(_) => Control::Signal {
                        phase: (m % 2) * 2 + usize::from(turn == Turn::Left),
                        arrow: turn == Turn::Left,
                    },
                    None if leg.stop_sign => Control::StopSign,
                    None => Control::None,
                };
                lane.priority = if leg.stop_sign && signals.is_none() {
                    2
                } else if turn == Turn::Left && signals.is_none() {
                    1
                } else {
                    0
                };
                moves.push(Move { from: m, k_from: kf, to, k_to: kt, lane: id, turn });
            }
        }
    }
    if let Some(ph) = signals {
        map.signals = SignalPlan { phases: ph.to_vec(), offset: offset_s };
    }
    // Stop signs, crosswalks, kerbs.
    for (m, leg) in legs.iter().enumerate() {
        let (u, n) = (dir(leg.angle), left(dir(leg.angle)));
        let half = leg.n as f64 * LANE_W;
        if leg.stop_sign && signals.is_none() {
            let lanes: Vec<i64> = roads[m].bwd.iter().filter_map(|c| c.last().copied()).collect();
            map.add_stop_sign(lanes, u * r_stop + n * (half + 1.0));
        }
        let (a, b) = (r_stop - 4.3, r_stop - 0.8);
        map.add_crosswalk(vec![
            u * a - n * (half + 1.5),
            u * b - n * (half + 1.5),
            u * b + n * (half + 1.5),
            u * a + n * (half + 1.5),
        ]);
    }
    let mut order: Vec<usize> = (0..legs.len()).collect();
    order.sort_by(|&a, &b| {
        legs[a]
            .angle
            .rem_euclid(std::f64::consts::TAU)
            .total_cmp(&legs[b].angle.rem_euclid(std::f64::consts::TAU))
    });
    for (i, &a) in order.iter().enumerate() {
        let b = order[(i + 1) % order.len()];
        let (ua, ub) = (dir(legs[a].angle), dir(legs[b].angle));
        let (ka, kb) = (legs[a].n as f64 * LANE_W + 0.5, legs[b].n as f64 * LANE_W + 0.5);
        let far_a = ua * (r_stop + legs[a].len) + left(ua) * ka;
        let near_a = ua * r_stop + left(ua) * ka;
        let near_b = ub * r_stop - left(ub) * kb;
        let far_b = ub * (r_stop + legs[b].len) - left(ub) * kb;
        let mut pts = geom::resample(&[far_a, near_a], 0.5);
        pts.extend(
            hermite(near_a, legs[a].angle + std::f64::consts::PI, near_b, legs[b].angle, 0.5)
                .into_iter()
                .skip(1),
        );
        pts.extend(geom::resample(&[near_b, far_b], 0.5).into_iter().skip(1));
        map.add_edge(pts, RoadEdgeType::TypeRoadEdgeBoundary);
    }
    Junction { legs: legs.to_vec(), roads, moves, r_cross }
}

/// The standard four-phase plan with randomised timings: `(green, left-arrow green)` seconds.
pub fn four_phase(through: f64, left_arrow: f64) -> [Phase; 4] {
    let t = Phase { green: through, yellow: 3.0, all_red: 1.5 };
    let l = Phase { green: left_arrow, yellow: 2.5, all_red: 1.5 };
    [t, l, t, l]
}
