//! The six scene families, chosen by name; the types and helpers they share are in
//! [`super::scene`].
//!
//! | CLI name | scene |
//! |---|---|
//! | `straight` | multi-lane road (freeway or two-way street), lane changes, a lead vehicle braking or a cut-in |
//! | `intersection` | signalised 4-way intersection, 4-phase plan with protected left arrows, pedestrians on crosswalks |
//! | `t-junction` | T-junction, stop sign on the stem, merging turns, left turns yielding |
//! | `fork` | road forking in two, bike lane with cyclists, a cyclist swerving around a parked car into the lane |
//! | `parking` | parking-lot aisles between rows of parked cars, many pedestrians, one stepping out |
//! | `occluded` | stop-controlled intersection behind buildings: cross traffic seen only after the current step |

use std::fmt;
use std::str::FromStr;

use glam::DVec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::SynthError;
use super::agents::{
    self, Brake, Kind, LaneChange, SDC_DIMS, Shift, Spec, idm_driver, vehicle_dims,
};
use super::geom::arcs;
use super::map::{MPH, Map};
use super::roads::{LANE_W, RoadSpec, road};
use super::scene::{Knobs, Placer, Scene, platoon, sdc, vehicle_dims_car};
use crate::womd::proto::lane_center::LaneType;

/// A scene family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    /// `straight`: multi-lane road with lane changes.
    Straight,
    /// `intersection`: signalised 4-way intersection.
    Intersection,
    /// `t-junction`: T-junction with merging.
    TJunction,
    /// `fork`: fork road with adjacent cyclists.
    Fork,
    /// `parking`: parking lot with many pedestrians.
    Parking,
    /// `occluded`: occluded intersection, agents appearing after the current step.
    Occluded,
}

impl Family {
    /// All families, in the default round-robin order.
    pub const ALL: [Family; 6] = [
        Family::Straight,
        Family::Intersection,
        Family::TJunction,
        Family::Fork,
        Family::Parking,
        Family::Occluded,
    ];

    /// The CLI / config name.
    pub fn name(self) -> &'static str {
        match self {
            Family::Straight => "straight",
            Family::Intersection => "intersection",
            Family::TJunction => "t-junction",
            Family::Fork => "fork",
            Family::Parking => "parking",
            Family::Occluded => "occluded",
        }
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Family {
    type Err = SynthError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase().replace('_', "-");
        Family::ALL
            .into_iter()
            .find(|f| f.name() == t || (t == "tjunction" && *f == Family::TJunction))
            .ok_or_else(|| SynthError::UnknownFamily {
                name: s.to_string(),
                known: Family::ALL.iter().map(|f| f.name()).collect::<Vec<_>>().join(", "),
            })
    }
}

/// Builds one scene of `family`.
pub fn build(family: Family, rng: &mut ChaCha8Rng, k: Knobs) -> Scene {
    match family {
        Family::Straight => straight(rng, k),
        Family::Fork => fork(rng, k),
        Family::Parking => super::parking::parking(rng, k),
        Family::Intersection => super::junctions::intersection(rng, k),
        Family::TJunction => super::junctions::t_junction(rng, k),
        Family::Occluded => super::junctions::occluded(rng, k),
    }
}

fn straight(rng: &mut ChaCha8Rng, k: Knobs) -> Scene {
    let freeway = rng.random_bool(0.5);
    let (n_fwd, n_bwd) = if freeway {
        (rng.random_range(2..=4), 0)
    } else {
        (rng.random_range(2..=3), rng.random_range(1..=2))
    };
    let limit = if freeway {
        [55.0, 60.0, 65.0][rng.random_range(0..3)]
    } else {
        [30.0, 35.0, 40.0, 45.0][rng.random_range(0..4)]
    };
    let len = 650.0;
    let kappa = if rng.random_bool(0.5) { 0.0 } else { rng.random_range(-1.0..1.0) / 700.0 };
    let reference = arcs(DVec2::new(-200.0, 0.0), 0.0, &[(len, kappa)], 0.5);
    let mut map = Map::new(rng.random_range(100..400));
    let kind = if freeway { LaneType::TypeFreeway } else { LaneType::TypeSurfaceStreet };
    let r = road(
        &mut map,
        &reference,
        RoadSpec { n_fwd, n_bwd, limit_mph: limit, kind, bike: false, pieces: 3, edges: true },
    );
    let mut specs = Vec::new();
    let mut placer = Placer::default();
    let v_lim = limit * MPH;
    // The SDC: any forward lane, starting 150–200 m in.
    let lane_k = rng.random_range(0..n_fwd);
    let s0 = rng.random_range(150.0..200.0);
    let v_sdc = v_lim * rng.random_range(0.8..0.95);
    specs.push(sdc(&map, rng, &r.fwd[lane_k], s0, v_sdc));
    placer.claim(r.fwd[lane_k][0], s0 - 4.0, s0 + 4.0);
    let mut interaction = None;
    if rng.random_bool(k.interaction_prob) {
        let neighbour = [lane_k.wrapping_sub(1), lane_k + 1]
            .into_iter()
            .filter(|&j| j < n_fwd)
            .collect::<Vec<_>>();
        if !neighbour.is_empty() && rng.random_bool(0.45) {
            // Cut-in: a slower car just ahead in the next lane moves into the SDC's lane.
            let j = neighbour[rng.random_range(0..neighbour.len())];
            let dims = vehicle_dims(rng);
            let mut idm = idm_driver(rng);
            let v = v_sdc - rng.random_range(3.0..5.0);
            idm.cap = v;
            let s = s0 + k.t_current * v_sdc - k.t_current * v + rng.random_range(17.0..25.0);
            placer.claim(r.fwd[j][0], s - 30.0, s + 40.0);
            placer.claim(r.fwd[lane_k][0], s0, s + 40.0);
            let mut spec = Spec::on_lanes(&map, &r.fwd[j], Kind::Vehicle, dims, s, v, idm);
            let side = if j < lane_k { -1.0 } else { 1.0 };
            spec.lane_change = Some(LaneChange {
                earliest: k.t_current + rng.random_range(0.0..1.0),
                latest: k.t_current + 3.0,
                offset: side * LANE_W,
                gap_ahead: 3.0,
                gap_behind: 2.0,
                duration: rng.random_range(2.5..3.5),
            });
            interaction = Some(specs.len());
            specs.push(spec);
        } else {
            // Lead vehicle braking hard after the current step.
            let dims = vehicle_dims(rng);
            let idm = idm_driver(rng);
            let gap = v_sdc * rng.random_range(0.9..1.4) + 3.0;
            let s = s0 + gap + dims[0] / 2.0 + SDC_DIMS[0] / 2.0;
            placer.claim(r.fwd[lane_k][0], s0, s + 4.0);
            let mut spec = Spec::on_lanes(&map, &r.fwd[lane_k], Kind::Vehicle, dims, s, v_sdc, idm);
            spec.brakes.push(Brake {
                t0: k.t_current + rng.random_range(0.0..0.8),
                dur: rng.random_range(3.5..6.0),
                decel: rng.random_range(3.0..4.0),
            });
            interaction = Some(specs.len());
            specs.push(spec);
        }
    }
    let density = rng.random_range(0.6..1.6);
    for (j, chain) in r.fwd.iter().enumerate() {
        let chain2 = chain.clone();
        let added = platoon(
            &map,
            rng,
            &mut placer,
            &mut specs,
            chain,
            20.0,
            len - 250.0,
            density,
            &mut |_| chain2.clone(),
        );
        for i in added {
            if rng.random_bool(0.2) {
                let sides: Vec<f64> = [(j > 0, 1.0), (j + 1 < n_fwd, -1.0)]
                    .into_iter()
                    .filter(|x| x.0)
                    .map(|x| x.1)
                    .collect();
                if let Some(&side) = sides.get(rng.random_range(0..sides.len().max(1))) {
                    let t = rng.random_range(0.0..8.0);
                    specs[i].lane_change = Some(LaneChange {
                        earliest: t,
                        latest: t + 4.0,
                        offset: side * LANE_W,
                        gap_ahead: 10.0,
                        gap_behind: 10.0,
                        duration: rng.random_range(4.0..6.0),
                    });
                }
            }
        }
    }
    for chain in &r.bwd {
        let chain2 = chain.clone();
        platoon(&map, rng, &mut placer, &mut specs, chain, 40.0, len - 20.0, density, &mut |_| {
            chain2.clone()
        });
    }
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction, occlusion: false }
}

fn fork(rng: &mut ChaCha8Rng, k: Knobs) -> Scene {
    let limit = [30.0, 35.0, 40.0][rng.random_range(0..3)];
    let v_lim = limit * MPH;
    let mut map = Map::new(rng.random_range(100..400));
    let main_len = 260.0;
    let main_ref = arcs(DVec2::new(-main_len, 0.0), 0.0, &[(main_len, 0.0)], 0.5);
    let spec = |bike| RoadSpec {
        n_fwd: 1,
        n_bwd: 0,
        limit_mph: limit,
        kind: LaneType::TypeSurfaceStreet,
        bike,
        pieces: 2,
        edges: true,
    };
    let main = road(&mut map, &main_ref, RoadSpec { n_fwd: 2, ..spec(true) });
    let kl = rng.random_range(1.0..1.6) / 120.0;
    let kr = -rng.random_range(1.0..1.6) / 100.0;
    let left_ref = arcs(DVec2::ZERO, 0.0, &[(40.0, kl), (180.0, 0.0)], 0.5);
    let right_ref = arcs(DVec2::new(0.0, -LANE_W), 0.0, &[(40.0, kr), (180.0, 0.0)], 0.5);
    let lb = road(&mut map, &left_ref, spec(false));
    let rb = road(&mut map, &right_ref, spec(true));
    let link = |map: &mut Map, a: &[i64], b: &[i64]| {
        if let (Some(&x), Some(&y)) = (a.last(), b.first()) {
            map.connect(x, y);
        }
    };
    link(&mut map, &main.fwd[0], &lb.fwd[0]);
    link(&mut map, &main.fwd[1], &rb.fwd[0]);
    link(&mut map, &main.bike, &rb.bike);
    let join = |a: &[i64], b: &[i64]| a.iter().chain(b).copied().collect::<Vec<i64>>();
    let routes = [join(&main.fwd[0], &lb.fwd[0]), join(&main.fwd[1], &rb.fwd[0])];
    let bike_route = join(&main.bike, &rb.bike);
    let mut specs = Vec::new();
    let mut placer = Placer::default();
    let v_sdc = v_lim * rng.random_range(0.85..0.97);
    let mut interaction = None;
    let staged = rng.random_bool(k.interaction_prob);
    // The SDC rides next to the bike lane when a cyclist is staged to swerve into its lane.
    let lane_k = if staged { 1 } else { rng.random_range(0..2) };
    let s0 = rng.random_range(10.0..40.0);
    specs.push(sdc(&map, rng, &routes[lane_k], s0, v_sdc));
    placer.claim(routes[lane_k][0], s0 - 4.0, s0 + 4.0);
    if staged {
        // A car parked in the bike lane; a cyclist swerves into the SDC's lane around it
        // about `t_c` seconds into the simulation, ~22 m ahead of the SDC.
        let vc = rng.random_range(4.0..5.5);
        let t_c = k.t_current + rng.random_range(0.0..1.5);
        let s_obs = s0 + 34.0 + v_sdc * t_c;
        let c0 = s_obs - 12.0 - vc * t_c;
        let dims = vehicle_dims_car(rng);
        let (pc, hc) = agents::chain(&map, &bike_route).0.pose(s_obs);
        specs.push(Spec::parked(pc, hc, dims));
        let mut idm = agents::idm_cyclist(rng);
        idm.cap = vc;
        let mut cyc = Spec::on_lanes(
            &map,
            &bike_route,
            Kind::Cyclist,
            agents::cyclist_dims(rng),
            c0,
            vc,
            idm,
        );
        let off = rng.random_range(2.0..2.4);
        cyc.shifts = vec![
            Shift { s0: s_obs - 18.0, s1: s_obs - 7.0, d0: 0.0, d1: off },
            Shift { s0: s_obs + 5.0, s1: s_obs + 15.0, d0: off, d1: 0.0 },
        ];
        interaction = Some(specs.len());
        specs.push(cyc);
        placer.claim(routes[1][0], s0, s_obs + 40.0);
        placer.claim(bike_route[0], c0 - 3.0, s_obs + 30.0);
    }
    // Other cyclists on the bike lane around the SDC, other cars on both lanes.
    let want = rng.random_range(2..5);
    let mut placed = 0;
    for _ in 0..4 * want {
        if placed >= want {
            break;
        }
        let s = rng.random_range((s0 - 30.0).max(3.0)..s0 + 120.0);
        let dims = agents::cyclist_dims(rng);
        if placer.claim(bike_route[0], s - 4.0, s + 4.0) {
            let idm = agents::idm_cyclist(rng);
            specs.push(Spec::on_lanes(&map, &bike_route, Kind::Cyclist, dims, s, idm.cap, idm));
            placed += 1;
        }
    }
    let density = rng.random_range(0.6..1.4);
    for route in &routes {
        let r2 = route.clone();
        platoon(
            &map,
            rng,
            &mut placer,
            &mut specs,
            route,
            5.0,
            main_len + 120.0,
            density,
            &mut |_| r2.clone(),
        );
    }
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction, occlusion: false }
}
