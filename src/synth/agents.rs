//! Agent descriptions: what each simulated road user is (class, size), where it goes (a path
//! along a chain of lanes, or a walkway for pedestrians), how it drives (IDM parameters,
//! planned lateral shifts, lane-change intents, scripted braking, crossings it waits at) and
//! realistic dimensions per class.

use glam::DVec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::geom::Path;
use super::map::{MPH, Map};
use crate::womd::proto::track::ObjectType;

/// Road-user class.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Car, van, truck, bus.
    Vehicle,
    /// Pedestrian.
    Pedestrian,
    /// Cyclist.
    Cyclist,
}

impl Kind {
    /// The WOMD object type.
    pub fn object_type(self) -> ObjectType {
        match self {
            Kind::Vehicle => ObjectType::TypeVehicle,
            Kind::Pedestrian => ObjectType::TypePedestrian,
            Kind::Cyclist => ObjectType::TypeCyclist,
        }
    }
}

/// Intelligent-driver-model parameters (Treiber et al. 2000).
#[derive(Clone, Copy, Debug)]
pub struct Idm {
    /// Desired speed as a fraction of the lane limit (drivers differ).
    pub limit_factor: f64,
    /// Absolute desired speed cap, m/s (pedestrians, cyclists, parking-lot crawl).
    pub cap: f64,
    /// Maximum acceleration, m/s².
    pub a: f64,
    /// Comfortable deceleration, m/s².
    pub b: f64,
    /// Time headway, s.
    pub headway: f64,
    /// Standstill gap, m.
    pub s0: f64,
}

/// A planned lateral move relative to the path: offset goes from `d0` at `s0` to `d1` at `s1`
/// (cosine blend), as a function of arc length so that lateral speed scales with speed.
#[derive(Clone, Copy, Debug)]
pub struct Shift {
    /// Start, m along the path.
    pub s0: f64,
    /// End, m.
    pub s1: f64,
    /// Offset before, m (left positive).
    pub d0: f64,
    /// Offset after, m.
    pub d1: f64,
}

impl Shift {
    /// A constant offset `d` along the whole path (a cyclist keeping to the kerb).
    pub fn constant(d: f64) -> Self {
        Self { s0: -1e9, s1: -1e9 + 1.0, d0: d, d1: d }
    }
}

/// Lateral offset and its slope `dd/ds` at `s` from a list of shifts (later shifts win once
/// they have begun).
pub fn lateral(shifts: &[Shift], s: f64) -> (f64, f64) {
    let mut out = (0.0, 0.0);
    for (i, sh) in shifts.iter().enumerate() {
        if s <= sh.s0 {
            if i == 0 {
                out = (sh.d0, 0.0);
            }
            continue;
        }
        if s >= sh.s1 {
            out = (sh.d1, 0.0);
            continue;
        }
        let len = (sh.s1 - sh.s0).max(1e-6);
        let u = (s - sh.s0) / len;
        let pi = std::f64::consts::PI;
        let amp = sh.d1 - sh.d0;
        out = (sh.d0 + amp * 0.5 * (1.0 - (pi * u).cos()), amp * 0.5 * pi * (pi * u).sin() / len);
    }
    out
}

/// A wish to change lanes once the gap allows.
#[derive(Clone, Copy, Debug)]
pub struct LaneChange {
    /// Earliest simulation time, s.
    pub earliest: f64,
    /// Give up after this time, s.
    pub latest: f64,
    /// Target offset from the path, m (± lane width).
    pub offset: f64,
    /// Least acceptable gap to the vehicle ahead in the target lane, m (cut-ins accept less).
    pub gap_ahead: f64,
    /// Least acceptable gap to the vehicle behind, m.
    pub gap_behind: f64,
    /// Duration of the manoeuvre at the speed it starts with, s (at least 20 m long).
    pub duration: f64,
}

/// A scripted hard brake (a lead vehicle braking for something off-map).
#[derive(Clone, Copy, Debug)]
pub struct Brake {
    /// Start, simulation s.
    pub t0: f64,
    /// Duration, s.
    pub dur: f64,
    /// Deceleration, m/s² (positive).
    pub decel: f64,
}

/// A stretch of a pedestrian's walk that crosses a roadway: it waits before `s0` until no
/// vehicle is about to pass, unless `forced` (a pedestrian stepping out).
#[derive(Clone, Copy, Debug)]
pub struct Crossing {
    /// Kerb, m along the walk.
    pub s0: f64,
    /// Far kerb, m.
    pub s1: f64,
    /// Step out without looking.
    pub forced: bool,
}

/// A path segment that follows one lane.
#[derive(Clone, Copy, Debug)]
pub struct Seg {
    /// Lane index in [`Map::lanes`].
    pub lane: usize,
    /// Arc length where the lane starts on the agent's path.
    pub s0: f64,
    /// Where it ends.
    pub s1: f64,
}

/// Everything the simulator needs about one agent.
#[derive(Clone, Debug)]
pub struct Spec {
    /// Class.
    pub kind: Kind,
    /// Box length, width, height, m.
    pub dims: [f64; 3],
    /// Route geometry.
    pub path: Path,
    /// Lanes along the route (empty for walkways).
    pub segs: Vec<Seg>,
    /// Initial arc length (box centre), m.
    pub s: f64,
    /// Initial speed, m/s.
    pub v: f64,
    /// Driving model.
    pub idm: Idm,
    /// Never moves.
    pub parked: bool,
    /// Planned lateral profile.
    pub shifts: Vec<Shift>,
    /// Pending lane change.
    pub lane_change: Option<LaneChange>,
    /// Scripted brakes.
    pub brakes: Vec<Brake>,
    /// Crossings (pedestrians).
    pub crossings: Vec<Crossing>,
    /// Stay still until agent `.0` has reached arc length `.1` on its own path.
    pub trigger: Option<(usize, f64)>,
}

impl Spec {
    /// An agent following a chain of lanes (ids), starting `s` metres into the chain.
    pub fn on_lanes(
        map: &Map,
        lanes: &[i64],
        kind: Kind,
        dims: [f64; 3],
        s: f64,
        v: f64,
        idm: Idm,
    ) -> Self {
        let (path, segs) = chain(map, lanes);
        Self::walk(path, kind, dims, s, v, idm).with_segs(segs)
    }

    /// An agent on a free path (walkway, aisle), no lanes.
    pub fn walk(path: Path, kind: Kind, dims: [f64; 3], s: f64, v: f64, idm: Idm) -> Self {
        Self {
            kind,
            dims,
            path,
            segs: vec![],
            s,
            v,
            idm,
            parked: false,
            shifts: vec![],
            lane_change: None,
            brakes: vec![],
            crossings: vec![],
            trigger: None,
        }
    }

    fn with_segs(mut self, segs: Vec<Seg>) -> Self {
        self.segs = segs;
        self
    }

    /// A parked vehicle at `c` facing `h`.
    pub fn parked(c: DVec2, h: f64, dims: [f64; 3]) -> Self {
        let path = Path::new(&[c, c + super::geom::dir(h)]);
        let mut s = Self::walk(path, Kind::Vehicle, dims, 0.0, 0.0, idm_vehicle_fixed());
        s.parked = true;
        s
    }

    /// Speed limit of the lane under arc length `s`, m/s (the last lane's beyond the end).
    pub fn limit_at(&self, map: &Map, s: f64) -> f64 {
        let seg = self.segs.iter().find(|g| s < g.s1).or(self.segs.last());
        seg.map_or(f64::INFINITY, |g| map.lanes[g.lane].limit_mph * MPH)
    }
}

/// The path along a chain of lanes (ids) and its lane segments.
pub fn chain(map: &Map, lanes: &[i64]) -> (Path, Vec<Seg>) {
    let mut parts = Vec::new();
    let mut segs = Vec::new();
    let mut acc = 0.0;
    for &id in lanes {
        let Some(li) = map.lane_index(id) else { continue };
        let p = &map.lanes[li].path;
        parts.push(p);
        segs.push(Seg { lane: li, s0: acc, s1: acc + p.length() });
        acc += p.length();
    }
    (Path::concat(&parts), segs)
}

/// Length of a chain of lanes, m.
pub fn chain_length(map: &Map, lanes: &[i64]) -> f64 {
    lanes.iter().filter_map(|&id| map.lane_index(id)).map(|i| map.lanes[i].path.length()).sum()
}

fn idm_vehicle_fixed() -> Idm {
    Idm { limit_factor: 1.0, cap: f64::INFINITY, a: 1.5, b: 2.5, headway: 1.4, s0: 2.0 }
}

/// A typical driver: desired speed 88–100 % of the limit, headway 1.1–1.8 s.
pub fn idm_driver(rng: &mut ChaCha8Rng) -> Idm {
    Idm {
        limit_factor: rng.random_range(0.88..1.0),
        cap: f64::INFINITY,
        a: rng.random_range(1.2..2.0),
        b: rng.random_range(2.0..3.0),
        headway: rng.random_range(1.1..1.8),
        s0: rng.random_range(1.8..2.8),
    }
}

/// A cyclist: 4–6.5 m/s.
pub fn idm_cyclist(rng: &mut ChaCha8Rng) -> Idm {
    Idm {
        limit_factor: 1.0,
        cap: rng.random_range(4.0..6.5),
        a: 1.0,
        b: 1.5,
        headway: 1.0,
        s0: 1.5,
    }
}

/// A pedestrian: 1.0–1.6 m/s.
pub fn idm_walker(rng: &mut ChaCha8Rng) -> Idm {
    Idm {
        limit_factor: 1.0,
        cap: rng.random_range(1.0..1.6),
        a: 1.0,
        b: 1.5,
        headway: 0.5,
        s0: 0.5,
    }
}

/// Vehicle box: mostly cars, some SUVs/vans, a few trucks and buses (WOMD-like spreads).
pub fn vehicle_dims(rng: &mut ChaCha8Rng) -> [f64; 3] {
    let r: f64 = rng.random();
    if r < 0.06 {
        [rng.random_range(8.0..12.0), rng.random_range(2.4..2.6), rng.random_range(3.0..3.6)]
    } else if r < 0.3 {
        [rng.random_range(4.8..5.6), rng.random_range(1.9..2.1), rng.random_range(1.7..2.0)]
    } else {
        [rng.random_range(4.2..4.9), rng.random_range(1.75..1.95), rng.random_range(1.4..1.6)]
    }
}

/// The SDC's box (a Waymo minivan, as in WOMD).
pub const SDC_DIMS: [f64; 3] = [5.286, 2.332, 2.3];

/// Pedestrian box.
pub fn pedestrian_dims(rng: &mut ChaCha8Rng) -> [f64; 3] {
    let a = rng.random_range(0.5..0.9);
    [a, rng.random_range(0.5..0.9), rng.random_range(1.5..1.9)]
}

/// Cyclist box.
pub fn cyclist_dims(rng: &mut ChaCha8Rng) -> [f64; 3] {
    [rng.random_range(1.6..1.9), rng.random_range(0.6..0.8), rng.random_range(1.6..1.9)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_shift() {
        let sh = [Shift { s0: 10.0, s1: 30.0, d0: 0.0, d1: 3.6 }];
        assert_eq!(lateral(&sh, 0.0), (0.0, 0.0));
        let (d, dd) = lateral(&sh, 20.0);
        // Halfway: half the offset at the steepest slope π·A/(2L) = π·3.6/40.
        assert!((d - 1.8).abs() < 1e-12 && (dd - std::f64::consts::PI * 3.6 / 40.0).abs() < 1e-12);
        assert_eq!(lateral(&sh, 40.0), (3.6, 0.0));
    }
}
