//! The parking-lot family: two-way aisles between rows of nose-in stalls, cars crawling along
//! the aisles, many pedestrians walking between cars and across aisles, and (when staged) one
//! stepping out from between parked cars in front of the SDC.

use std::f64::consts::FRAC_PI_2;

use glam::DVec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::agents::{self, Crossing, Kind, Spec};
use super::geom::Path;
use super::map::{MPH, Map};
use super::scene::{Knobs, Placer, Scene, sdc, vehicle_dims_car};
use crate::womd::proto::{lane_center::LaneType, road_edge::RoadEdgeType};

/// Aisle centre lines (y), m.
const AISLES: [f64; 2] = [0.0, -22.0];
/// Half the aisle width (two 3.6 m lanes), m.
const AISLE_HALF: f64 = 3.6;
/// Stall width and depth, m; stalls start `STALL_GAP` beyond the aisle edge.
const STALL: (f64, f64) = (2.7, 5.5);
/// Strip between the aisle edge and the stalls where people walk, m.
const STALL_GAP: f64 = 1.2;
/// Aisle ends (x), m.
const X_END: f64 = 70.0;

/// Builds a parking-lot scene.
pub fn parking(rng: &mut ChaCha8Rng, k: Knobs) -> Scene {
    let limit = [10.0, 15.0][rng.random_range(0..2)];
    let mut map = Map::new(rng.random_range(100..400));
    let mut lanes = Vec::new();
    for &ya in &AISLES {
        let east = map.add_lane(
            &[DVec2::new(-X_END, ya - 1.8), DVec2::new(X_END, ya - 1.8)],
            limit,
            LaneType::TypeSurfaceStreet,
            false,
        );
        let west = map.add_lane(
            &[DVec2::new(X_END, ya + 1.8), DVec2::new(-X_END, ya + 1.8)],
            limit,
            LaneType::TypeSurfaceStreet,
            false,
        );
        lanes.push((east, west));
        for _ in 0..2 {
            let x = rng.random_range(-50.0..50.0);
            map.add_speed_bump(vec![
                DVec2::new(x - 0.3, ya - AISLE_HALF),
                DVec2::new(x + 0.3, ya - AISLE_HALF),
                DVec2::new(x + 0.3, ya + AISLE_HALF),
                DVec2::new(x - 0.3, ya + AISLE_HALF),
            ]);
        }
    }
    let (y_lo, y_hi) = (
        AISLES[1] - AISLE_HALF - STALL_GAP - STALL.1 - 1.0,
        AISLES[0] + AISLE_HALF + STALL_GAP + STALL.1 + 1.0,
    );
    map.add_edge(
        vec![
            DVec2::new(-X_END - 3.0, y_lo),
            DVec2::new(X_END + 3.0, y_lo),
            DVec2::new(X_END + 3.0, y_hi),
            DVec2::new(-X_END - 3.0, y_hi),
            DVec2::new(-X_END - 3.0, y_lo),
        ],
        RoadEdgeType::TypeRoadEdgeBoundary,
    );
    let cw_x = rng.random_range(-30.0..30.0);
    map.add_crosswalk(vec![
        DVec2::new(cw_x - 1.5, -AISLE_HALF),
        DVec2::new(cw_x + 1.5, -AISLE_HALF),
        DVec2::new(cw_x + 1.5, AISLE_HALF),
        DVec2::new(cw_x - 1.5, AISLE_HALF),
    ]);

    let mut specs = Vec::new();
    let mut placer = Placer::default();
    // The SDC crawls east along the first aisle.
    let v_lim = limit * MPH;
    let s0 = rng.random_range(5.0..30.0);
    let mut car = sdc(&map, rng, &[lanes[0].0], s0, 0.0);
    let v_sdc = v_lim * car.idm.limit_factor;
    car.v = v_sdc;
    specs.push(car);
    placer.claim(lanes[0].0, s0 - 4.0, s0 + 4.0);
    let mut keep_empty: Vec<(usize, f64)> = Vec::new();
    let mut interaction = None;
    if rng.random_bool(k.interaction_prob) {
        // A pedestrian standing between parked cars steps out across the SDC's path.
        let vp = rng.random_range(1.4..1.6);
        let y0 = AISLE_HALF + 0.6;
        let (t_in, t_out) = ((y0 + 1.8 - 1.17 - 0.4) / vp, (y0 + 1.8 + 1.17 + 0.4) / vp);
        let d_trig = v_sdc * (t_in + 0.35 * (t_out - t_in));
        let delta = rng.random_range(0.0..0.8);
        let s_c = s0 + v_sdc * (k.t_current + delta) + d_trig;
        let x_c = -X_END + s_c;
        keep_empty.push((0, x_c));
        let path = Path::new(&super::geom::resample(
            &[DVec2::new(x_c, y0), DVec2::new(x_c, -AISLE_HALF - 3.0)],
            0.5,
        ));
        let mut idm = agents::idm_walker(rng);
        idm.cap = vp;
        let mut ped =
            Spec::walk(path, Kind::Pedestrian, agents::pedestrian_dims(rng), 0.0, 0.0, idm);
        ped.crossings.push(Crossing { s0: 0.0, s1: 2.0 * AISLE_HALF, forced: true });
        ped.trigger = Some((0, s_c - d_trig));
        interaction = Some(specs.len());
        specs.push(ped);
        // Keep oncoming cars away from the crossing point.
        placer.claim(lanes[0].1, X_END - x_c - 40.0, X_END - x_c + 40.0);
        placer.claim(lanes[0].0, s0, s_c + 20.0);
    }
    // Parked cars: nose-in or reversed in, random occupancy, a few staged gaps left empty.
    let occupancy = rng.random_range(0.5..0.92);
    let mut empties: Vec<DVec2> = Vec::new();
    for (ai, &ya) in AISLES.iter().enumerate() {
        for side in [1.0, -1.0] {
            let yc = ya + side * (AISLE_HALF + STALL_GAP + STALL.1 / 2.0);
            let mut x = -X_END + 4.0;
            while x < X_END - 4.0 {
                let blocked = keep_empty.iter().any(|&(a, xe)| a == ai && (x - xe).abs() < STALL.0);
                if !blocked && rng.random_bool(occupancy) {
                    let dims = vehicle_dims_car(rng);
                    let h = side * FRAC_PI_2
                        + if rng.random_bool(0.8) { 0.0 } else { std::f64::consts::PI }
                        + rng.random_range(-0.03..0.03);
                    specs.push(Spec::parked(
                        DVec2::new(x + rng.random_range(-0.15..0.15), yc),
                        h,
                        dims,
                    ));
                } else {
                    empties.push(DVec2::new(x, yc));
                }
                x += STALL.0;
            }
        }
    }
    // Other moving cars on the aisles.
    for (ai, &(east, west)) in lanes.iter().enumerate() {
        for lane in [east, west] {
            if lane == lanes[0].0 && ai == 0 && rng.random_bool(0.5) {
                continue;
            }
            let mut s = rng.random_range(5.0..40.0);
            while s < 2.0 * X_END - 20.0 {
                let dims = vehicle_dims_car(rng);
                if placer.claim(lane, s - 10.0, s + 10.0) {
                    let idm = agents::idm_driver(rng);
                    specs.push(Spec::on_lanes(
                        &map,
                        &[lane],
                        Kind::Vehicle,
                        dims,
                        s,
                        v_lim * idm.limit_factor,
                        idm,
                    ));
                }
                s += rng.random_range(25.0..70.0);
            }
        }
    }
    // Pedestrians: crossing aisles from an empty stall, or walking along aisle edges.
    let n_peds = rng.random_range(10..26);
    for _ in 0..n_peds {
        let dims = agents::pedestrian_dims(rng);
        let idm = agents::idm_walker(rng);
        let ai = rng.random_range(0..AISLES.len());
        let ya = AISLES[ai];
        let near: Vec<DVec2> =
            empties.iter().copied().filter(|e| (e.y - ya).abs() < 12.0).collect();
        if rng.random_bool(0.5) && !near.is_empty() {
            let e = near[rng.random_range(0..near.len())];
            let side = (e.y - ya).signum();
            let to =
                DVec2::new(e.x + rng.random_range(-10.0..10.0), ya - side * (AISLE_HALF + 3.0));
            let p = [
                e,
                DVec2::new(e.x, ya + side * (AISLE_HALF + 0.3)),
                DVec2::new(to.x, ya - side * (AISLE_HALF + 0.3)),
                to,
            ];
            let path = Path::new(&super::geom::resample(&p, 0.5));
            let a = (e.y - (ya + side * (AISLE_HALF + 0.3))).abs();
            let cross = p[1].distance(p[2]);
            let mut ped = Spec::walk(path, Kind::Pedestrian, dims, 0.0, idm.cap, idm);
            ped.crossings.push(Crossing { s0: a - 0.2, s1: a + cross, forced: false });
            specs.push(ped);
        } else {
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let y = ya + side * (AISLE_HALF + 0.6);
            let x0 = rng.random_range(-60.0..60.0);
            let x1 = x0 + if rng.random_bool(0.5) { 40.0 } else { -40.0 };
            let mut walk_idm = idm;
            if rng.random_bool(0.15) {
                walk_idm.cap = 0.0;
            }
            specs.push(Spec::walk(
                Path::new(&[DVec2::new(x0, y), DVec2::new(x1, y)]),
                Kind::Pedestrian,
                dims,
                0.0,
                walk_idm.cap,
                walk_idm,
            ));
        }
    }
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction, occlusion: false }
}
