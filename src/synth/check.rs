//! Plausibility figures of a set of scenarios (what `opgp synth --check` prints), computed
//! from the WOMD messages alone, so they apply to real WOMD shards as well:
//!
//! - box overlaps between valid agents at every step (vehicle–vehicle, and any pair), by the
//!   separating-axis test on the f32 boxes as stored, touching within 1 mm not counted;
//! - vehicle speeds `|velocity|` above 110 % of the scene's highest lane limit;
//! - longitudinal accelerations `Δ|v| / Δt` beyond ±6 m/s² between consecutive valid states;
//! - red-light running: a vehicle's front bumper crossing the stop point of a lane whose
//!   signal is red, while the vehicle goes on to follow that lane;
//! - the families present, scenes with agents first seen after the current step, and the
//!   fraction of scenes in which a constant-velocity SDC plan (current velocity, heading held,
//!   5 s) overlaps a logged box of another agent.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;

use glam::DVec2;
use serde::Serialize;

use super::families::Family;
use super::geom::{Obb, dir};
use super::map::MPH;
use crate::womd::proto::{ObjectState, Scenario, map_feature::FeatureData, track::ObjectType};

/// Largest speed as a multiple of the highest lane limit.
pub const MAX_SPEED_RATIO: f64 = 1.1;
/// Largest |longitudinal acceleration|, m/s².
pub const MAX_ACCEL: f64 = 6.0;
/// Least fraction of scenes with a constant-velocity-plan conflict.
pub const MIN_CV_CONFLICT: f64 = 0.2;
/// Constant-velocity plan horizon, steps (5 s).
pub const CV_HORIZON: usize = 50;
/// Overlaps shallower than this are touching, m (as in the outside check).
pub const TOUCH: f64 = 1e-3;

/// The figures, accumulated scene by scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Figures {
    /// Scenes seen.
    pub scenes: usize,
    /// Vehicle–vehicle box overlaps (pairs × steps).
    pub vehicle_overlaps: usize,
    /// Overlaps between any two valid agents (pairs × steps).
    pub any_overlaps: usize,
    /// Vehicle states faster than 110 % of the highest lane limit.
    pub speed_violations: usize,
    /// Highest vehicle speed over the highest lane limit.
    pub worst_speed_ratio: f64,
    /// Consecutive vehicle states with |Δ|v|/Δt| > 6 m/s².
    pub hard_accels: usize,
    /// Largest |Δ|v|/Δt|, m/s².
    pub worst_accel: f64,
    /// Vehicles entering a red-signalled lane past its stop point.
    pub red_light_runs: usize,
    /// Scenes where a constant-velocity SDC plan overlaps another agent within 5 s.
    pub cv_conflict_scenes: usize,
    /// Scenes with an agent valid after the current step but never before it.
    pub occluded_agent_scenes: usize,
    /// Scenes per family (when known).
    pub families: BTreeMap<String, usize>,
}

#[derive(Clone, Copy)]
struct S {
    c: DVec2,
    l: f64,
    w: f64,
    h: f64,
    v: DVec2,
    ok: bool,
}

fn st(s: &ObjectState) -> S {
    S {
        c: DVec2::new(s.center_x(), s.center_y()),
        l: s.length() as f64,
        w: s.width() as f64,
        h: s.heading() as f64,
        v: DVec2::new(s.velocity_x() as f64, s.velocity_y() as f64),
        ok: s.valid(),
    }
}

fn obb(s: &S) -> Obb {
    Obb { c: s.c, h: s.h, l: s.l, w: s.w }
}

impl Figures {
    /// Adds one scenario; `family` when the generator says which it is.
    pub fn add(&mut self, sc: &Scenario, family: Option<Family>) {
        self.scenes += 1;
        if let Some(f) = family {
            *self.families.entry(f.name().to_string()).or_default() += 1;
        }
        let tracks: Vec<Vec<S>> =
            sc.tracks.iter().map(|t| t.states.iter().map(st).collect()).collect();
        let vehicle: Vec<bool> =
            sc.tracks.iter().map(|t| t.object_type() == ObjectType::TypeVehicle).collect();
        let steps = tracks.first().map_or(0, Vec::len);
        self.overlaps(&tracks, &vehicle, steps);
        let vmax = sc
            .map_features
            .iter()
            .filter_map(|f| match &f.feature_data {
                Some(FeatureData::Lane(l)) => Some(l.speed_limit_mph()),
                _ => None,
            })
            .fold(0.0, f64::max)
            * MPH;
        for (tr, _) in tracks.iter().zip(&vehicle).filter(|x| *x.1) {
            for w in tr.windows(2) {
                if !(w[0].ok && w[1].ok) {
                    continue;
                }
                let v = w[1].v.length();
                if vmax > 0.0 {
                    self.worst_speed_ratio = self.worst_speed_ratio.max(v / vmax);
                    if v > MAX_SPEED_RATIO * vmax {
                        self.speed_violations += 1;
                    }
                }
                let acc = ((v - w[0].v.length()) / 0.1).abs();
                self.worst_accel = self.worst_accel.max(acc);
                if acc > MAX_ACCEL {
                    self.hard_accels += 1;
                }
            }
        }
        self.red_light_runs += red_light_runs(sc, &tracks, &vehicle);
        let sdc = sc.sdc_track_index().max(0) as usize;
        let cur = sc.current_time_index().max(0) as usize;
        if cv_conflict(&tracks, sdc, cur) {
            self.cv_conflict_scenes += 1;
        }
        let hidden = tracks.iter().enumerate().any(|(i, t)| {
            i != sdc
                && t.len() > cur
                && t[..=cur].iter().all(|s| !s.ok)
                && t[cur + 1..].iter().any(|s| s.ok)
        });
        self.occluded_agent_scenes += usize::from(hidden);
    }

    fn overlaps(&mut self, tracks: &[Vec<S>], vehicle: &[bool], steps: usize) {
        // Per-track bounds of every valid box, so far-apart pairs are skipped at once.
        let bounds: Vec<Option<(DVec2, DVec2)>> =
            tracks
                .iter()
                .map(|t| {
                    t.iter().filter(|s| s.ok).fold(None, |acc: Option<(DVec2, DVec2)>, s| {
                        let r = DVec2::splat(0.5 * s.l.hypot(s.w));
                        Some(acc.map_or((s.c - r, s.c + r), |(lo, hi)| {
                            (lo.min(s.c - r), hi.max(s.c + r))
                        }))
                    })
                })
                .collect();
        for i in 0..tracks.len() {
            for j in i + 1..tracks.len() {
                let (Some(a), Some(b)) = (bounds[i], bounds[j]) else { continue };
                if a.1.x < b.0.x || b.1.x < a.0.x || a.1.y < b.0.y || b.1.y < a.0.y {
                    continue;
                }
                for (p, q) in tracks[i].iter().zip(&tracks[j]).take(steps) {
                    if p.ok && q.ok && obb(p).overlaps(&obb(q), TOUCH) {
                        self.any_overlaps += 1;
                        if vehicle[i] && vehicle[j] {
                            self.vehicle_overlaps += 1;
                        }
                    }
                }
            }
        }
    }

    /// Fraction of scenes with a constant-velocity-plan conflict.
    pub fn cv_conflict_fraction(&self) -> f64 {
        self.cv_conflict_scenes as f64 / self.scenes.max(1) as f64
    }

    /// What falls short of the bars (empty when everything passes). `families` are
    /// the ones that must appear.
    pub fn failures(&self, families: &[Family]) -> Vec<String> {
        let mut out = Vec::new();
        if self.any_overlaps > 0 {
            out.push(format!(
                "{} box overlaps ({} vehicle-vehicle)",
                self.any_overlaps, self.vehicle_overlaps
            ));
        }
        if self.speed_violations > 0 {
            out.push(format!(
                "{} vehicle states above 110% of the limit (worst x{:.2})",
                self.speed_violations, self.worst_speed_ratio
            ));
        }
        if self.hard_accels > 0 {
            out.push(format!(
                "{} accelerations beyond 6 m/s² (worst {:.1})",
                self.hard_accels, self.worst_accel
            ));
        }
        if self.red_light_runs > 0 {
            out.push(format!("{} red-light runs", self.red_light_runs));
        }
        for f in families {
            if !self.families.contains_key(f.name()) {
                out.push(format!("family {f} missing"));
            }
        }
        if self.cv_conflict_fraction() < MIN_CV_CONFLICT {
            out.push(format!(
                "CV-plan conflicts in {:.0}% of scenes (< 20%)",
                100.0 * self.cv_conflict_fraction()
            ));
        }
        out
    }

    /// Human-readable lines.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{} scenes", self.scenes);
        let _ = writeln!(
            s,
            "  box overlaps: {} (vehicle-vehicle {})",
            self.any_overlaps, self.vehicle_overlaps
        );
        let _ = writeln!(
            s,
            "  speed: worst x{:.3} of the highest limit, {} states above x1.1",
            self.worst_speed_ratio, self.speed_violations
        );
        let _ = writeln!(
            s,
            "  acceleration: worst {:.2} m/s², {} beyond 6 m/s²",
            self.worst_accel, self.hard_accels
        );
        let _ = writeln!(s, "  red-light runs: {}", self.red_light_runs);
        let _ = writeln!(
            s,
            "  CV-plan conflicts: {} scenes ({:.0}%)",
            self.cv_conflict_scenes,
            100.0 * self.cv_conflict_fraction()
        );
        let _ = writeln!(
            s,
            "  scenes with agents first seen after the current step: {}",
            self.occluded_agent_scenes
        );
        let fam: Vec<String> = self.families.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = write!(
            s,
            "  families: {}",
            if fam.is_empty() { "unknown".to_string() } else { fam.join(", ") }
        );
        s
    }
}

/// The outside check's constant-velocity plan test.
fn cv_conflict(tracks: &[Vec<S>], sdc: usize, cur: usize) -> bool {
    let Some(s0) = tracks.get(sdc).and_then(|t| t.get(cur)).copied() else { return false };
    if !s0.ok {
        return false;
    }
    let steps = tracks[sdc].len();
    for k in 1..=CV_HORIZON {
        if cur + k >= steps {
            break;
        }
        let plan = Obb { c: s0.c + s0.v * (0.1 * k as f64), h: s0.h, l: s0.l, w: s0.w };
        for (j, t) in tracks.iter().enumerate() {
            let o = &t[cur + k];
            if j != sdc && o.ok && plan.overlaps(&obb(o), TOUCH) {
                return true;
            }
        }
    }
    false
}

fn seg_dist(p: DVec2, a: DVec2, b: DVec2) -> (f64, f64) {
    let ab = b - a;
    let u = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (p.distance(a + ab * u), u)
}

fn red_light_runs(sc: &Scenario, tracks: &[Vec<S>], vehicle: &[bool]) -> usize {
    let lanes: HashMap<i64, Vec<DVec2>> = sc
        .map_features
        .iter()
        .filter_map(|f| match &f.feature_data {
            Some(FeatureData::Lane(l)) if l.polyline.len() >= 2 => {
                Some((f.id(), l.polyline.iter().map(|p| DVec2::new(p.x(), p.y())).collect()))
            }
            _ => None,
        })
        .collect();
    let mut runs = 0;
    for (t, dyn_) in sc.dynamic_map_states.iter().enumerate().skip(1) {
        for ls in &dyn_.lane_states {
            let red = ls.state().is_stop();
            let (Some(poly), Some(sp)) = (lanes.get(&ls.lane()), ls.stop_point) else { continue };
            if !red {
                continue;
            }
            let p = DVec2::new(sp.x(), sp.y());
            let tan = (poly[1] - poly[0]).normalize_or_zero();
            for (tr, _) in tracks.iter().zip(vehicle).filter(|x| *x.1) {
                let (a, b) = (&tr[t - 1], &tr[t]);
                if t >= tr.len() || !(a.ok && b.ok) {
                    continue;
                }
                let fa = a.c + dir(a.h) * (a.l / 2.0);
                let fb = b.c + dir(b.h) * (b.l / 2.0);
                let (da, db) = ((fa - p).dot(tan), (fb - p).dot(tan));
                if !(da < 0.0 && db >= 0.0)
                    || (fb - p).perp_dot(tan).abs() > 2.0
                    || dir(b.h).dot(tan) < 0.7
                {
                    continue;
                }
                // Does it go on along this lane (not a neighbouring movement from the same line)?
                let mut inside = 0;
                let mut follows = true;
                for s in tr[t..tr.len().min(t + 30)].iter().filter(|s| s.ok) {
                    let (d, k, u) = poly
                        .windows(2)
                        .enumerate()
                        .map(|(k, w)| {
                            let (d, u) = seg_dist(s.c, w[0], w[1]);
                            (d, k, u)
                        })
                        .fold((f64::INFINITY, 0, 0.0), |m, x| if x.0 < m.0 { x } else { m });
                    if k + 2 == poly.len() && u >= 1.0 {
                        break;
                    }
                    inside += 1;
                    if d > 1.5 {
                        follows = false;
                    }
                }
                if follows && inside >= 3 {
                    runs += 1;
                }
            }
        }
    }
    runs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::womd::proto::{
        DynamicMapState, LaneCenter, MapFeature, MapPoint, Track, TrafficSignalLaneState,
        lane_center::LaneType, traffic_signal_lane_state::State,
    };

    fn state(x: f64, y: f64, vx: f32, l: f32) -> ObjectState {
        ObjectState {
            center_x: Some(x),
            center_y: Some(y),
            center_z: Some(0.0),
            length: Some(l),
            width: Some(2.0),
            height: Some(1.5),
            heading: Some(0.0),
            velocity_x: Some(vx),
            velocity_y: Some(0.0),
            valid: Some(true),
        }
    }

    fn lane(id: i64, pts: &[(f64, f64)]) -> MapFeature {
        MapFeature {
            id: Some(id),
            feature_data: Some(FeatureData::Lane(LaneCenter {
                speed_limit_mph: Some(25.0),
                r#type: Some(LaneType::TypeSurfaceStreet as i32),
                polyline: pts.iter().map(|&(x, y)| MapPoint::new(x, y, 0.0)).collect(),
                ..Default::default()
            })),
        }
    }

    fn scenario(
        tracks: Vec<Vec<ObjectState>>,
        lanes: Vec<MapFeature>,
        signals: Vec<DynamicMapState>,
    ) -> Scenario {
        Scenario {
            tracks: tracks
                .into_iter()
                .enumerate()
                .map(|(i, states)| Track {
                    id: Some(i as i32),
                    object_type: Some(ObjectType::TypeVehicle as i32),
                    states,
                })
                .collect(),
            sdc_track_index: Some(0),
            current_time_index: Some(0),
            map_features: lanes,
            dynamic_map_states: signals,
            ..Default::default()
        }
    }

    #[test]
    fn constant_velocity_conflict_by_hand() {
        // SDC (5 m long) at 10 m/s toward a parked 4 m car 30 m ahead: the boxes meet once the
        // plan has covered 30 − 4.5 = 25.5 m, i.e. after 2.6 s, inside the 5 s horizon.
        let sdc: Vec<ObjectState> = (0..60).map(|t| state(t as f64, 0.0, 10.0, 5.0)).collect();
        let ahead: Vec<ObjectState> = (0..60).map(|_| state(30.0, 0.0, 0.0, 4.0)).collect();
        let mut f = Figures::default();
        f.add(
            &scenario(vec![sdc.clone(), ahead], vec![lane(1, &[(0.0, 0.0), (100.0, 0.0)])], vec![]),
            None,
        );
        assert_eq!(f.cv_conflict_scenes, 1);
        // 2.1 m to the side (widths 2 + 2 → 2 m) is clear.
        let beside: Vec<ObjectState> = (0..60).map(|_| state(30.0, 2.1, 0.0, 4.0)).collect();
        let mut g = Figures::default();
        g.add(
            &scenario(vec![sdc, beside], vec![lane(1, &[(0.0, 0.0), (100.0, 0.0)])], vec![]),
            None,
        );
        assert_eq!(g.cv_conflict_scenes, 0);
        assert_eq!(g.any_overlaps, 0);
    }

    #[test]
    fn speed_acceleration_overlap_by_hand() {
        // Limit 25 mph = 11.176 m/s; 13 m/s is x1.163. 10 → 10.7 m/s in 0.1 s is 7 m/s².
        let a = vec![
            state(0.0, 0.0, 10.0, 4.0),
            state(1.0, 0.0, 10.7, 4.0),
            state(2.0, 0.0, 13.0, 4.0),
        ];
        let b =
            vec![state(50.0, 0.0, 0.0, 4.0), state(50.0, 0.0, 0.0, 4.0), state(5.5, 0.5, 0.0, 4.0)];
        let mut f = Figures::default();
        f.add(&scenario(vec![a, b], vec![lane(1, &[(0.0, 0.0), (100.0, 0.0)])], vec![]), None);
        assert_eq!(f.speed_violations, 1);
        assert!((f.worst_speed_ratio - 13.0 / (25.0 * MPH)).abs() < 1e-6);
        // |13.0 − 10.7| / 0.1 = 23 m/s² also counts.
        assert_eq!(f.hard_accels, 2);
        assert!((f.worst_accel - 23.0).abs() < 1e-3);
        // At step 2 the boxes [0, 4] and [3.5, 7.5] overlap by 0.5 m.
        assert_eq!((f.vehicle_overlaps, f.any_overlaps), (1, 1));
    }

    #[test]
    fn red_light_running_by_hand() {
        // A 4 m car drives along lane 1 at 10 m/s; its front passes the stop point (0, 0)
        // between steps 2 and 3.
        let car: Vec<ObjectState> =
            (0..30).map(|t| state(-4.5 + t as f64, 0.0, 10.0, 4.0)).collect();
        let sdc: Vec<ObjectState> = (0..30).map(|_| state(-50.0, 20.0, 0.0, 5.0)).collect();
        let lanes = vec![
            lane(1, &[(0.0, 0.0), (30.0, 0.0)]),
            lane(2, &[(0.0, 0.0), (5.0, 1.0), (8.0, 6.0), (9.0, 20.0)]),
        ];
        let signals = |s1: State, s2: State| -> Vec<DynamicMapState> {
            (0..30)
                .map(|_| DynamicMapState {
                    lane_states: vec![
                        TrafficSignalLaneState {
                            lane: Some(1),
                            state: Some(s1 as i32),
                            stop_point: Some(MapPoint::new(0.0, 0.0, 0.0)),
                        },
                        TrafficSignalLaneState {
                            lane: Some(2),
                            state: Some(s2 as i32),
                            stop_point: Some(MapPoint::new(0.0, 0.0, 0.0)),
                        },
                    ],
                })
                .collect()
        };
        let runs = |s1, s2| {
            let mut f = Figures::default();
            f.add(&scenario(vec![sdc.clone(), car.clone()], lanes.clone(), signals(s1, s2)), None);
            f.red_light_runs
        };
        assert_eq!(runs(State::LaneStateStop, State::LaneStateArrowStop), 1);
        assert_eq!(runs(State::LaneStateGo, State::LaneStateGo), 0);
        // Only the left-turn arrow is red: the car goes straight, so it runs nothing.
        assert_eq!(runs(State::LaneStateGo, State::LaneStateArrowStop), 0);
    }
}
