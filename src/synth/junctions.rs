//! The junction families: signalised 4-way intersection, T-junction with a stop-controlled
//! stem (merging turns), and the occluded stop-controlled intersection behind buildings.

use std::f64::consts::{FRAC_PI_2, PI};

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::agents::{self, Crossing, Kind, SDC_DIMS, Shift, Spec};
use super::geom::{Path, left};
use super::map::{MPH, Map};
use super::roads::{Junction, Leg, Turn, four_phase, junction};
use super::scene::{Knobs, Placer, Scene, platoon, sdc};

/// Signalised 4-way intersection.
pub fn intersection(rng: &mut ChaCha8Rng, _k: Knobs) -> Scene {
    let n = rng.random_range(1..=2);
    let limit = [25.0, 30.0, 35.0, 40.0][rng.random_range(0..4)];
    let legs: Vec<Leg> = (0..4)
        .map(|m| Leg {
            angle: m as f64 * FRAC_PI_2,
            n,
            limit_mph: limit,
            len: 150.0,
            stop_sign: false,
        })
        .collect();
    let phases = four_phase(rng.random_range(8.0..14.0), rng.random_range(4.0..7.0));
    let cycle: f64 = phases.iter().map(|p| p.green + p.yellow + p.all_red).sum();
    let mut map = Map::new(rng.random_range(100..400));
    let j = junction(&mut map, &legs, Some(phases), rng.random_range(0.0..cycle));
    let mut specs = Vec::new();
    let mut placer = Placer::default();
    let v = limit * MPH * rng.random_range(0.7..0.95);
    place_sdc(&map, &j, rng, &mut placer, &mut specs, 0, (15.0, 70.0), v);
    let nc = rng.random_range(0..3);
    kerb_cyclists(&map, &j, rng, &mut placer, &mut specs, nc, &[0, 1, 2, 3]);
    let density = rng.random_range(0.6..1.5);
    fill(&map, &j, rng, &mut placer, &mut specs, density, &[0, 1, 2, 3]);
    let nw = rng.random_range(2..7);
    walkers(&j, rng, &mut specs, nw);
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction: None, occlusion: false }
}

/// T-junction: major road east–west, stop-controlled stem to the south.
pub fn t_junction(rng: &mut ChaCha8Rng, _k: Knobs) -> Scene {
    let n = rng.random_range(1..=2);
    let limit = [30.0, 35.0, 40.0, 45.0][rng.random_range(0..4)];
    let legs = vec![
        Leg { angle: 0.0, n, limit_mph: limit, len: 160.0, stop_sign: false },
        Leg { angle: PI, n, limit_mph: limit, len: 160.0, stop_sign: false },
        Leg { angle: 3.0 * FRAC_PI_2, n: 1, limit_mph: 25.0, len: 150.0, stop_sign: true },
    ];
    let mut map = Map::new(rng.random_range(100..400));
    let j = junction(&mut map, &legs, None, 0.0);
    let mut specs = Vec::new();
    let mut placer = Placer::default();
    let on_minor = rng.random_bool(0.55);
    let (leg, v) = if on_minor {
        (2, 25.0 * MPH * rng.random_range(0.6..0.9))
    } else {
        (rng.random_range(0..2), limit * MPH * rng.random_range(0.8..0.95))
    };
    place_sdc(&map, &j, rng, &mut placer, &mut specs, leg, (15.0, 60.0), v);
    if !on_minor {
        // Someone waiting at the stop line, about to merge in front of the SDC.
        let chain = &j.roads[2].bwd[0];
        let len = agents::chain_length(&map, chain);
        let dims = agents::vehicle_dims(rng);
        let s = len - dims[0] / 2.0 - 0.4;
        if placer.claim(chain[0], s - dims[0], s + dims[0]) {
            let mv = pick(&j, rng, 2, 0);
            specs.push(Spec::on_lanes(
                &map,
                &j.route(&mv),
                Kind::Vehicle,
                dims,
                s,
                0.0,
                agents::idm_driver(rng),
            ));
        }
    }
    let nc = rng.random_range(0..3);
    kerb_cyclists(&map, &j, rng, &mut placer, &mut specs, nc, &[0, 1]);
    let density = rng.random_range(0.5..1.3);
    fill(&map, &j, rng, &mut placer, &mut specs, density, &[0, 1, 2]);
    let nw = rng.random_range(0..4);
    walkers(&j, rng, &mut specs, nw);
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction: None, occlusion: false }
}

/// Stop-controlled intersection whose near corners are built up: cross traffic on the major
/// road is hidden from the SDC until it is close.
pub fn occluded(rng: &mut ChaCha8Rng, _k: Knobs) -> Scene {
    let n = rng.random_range(1..=2);
    let limit = [30.0, 35.0, 40.0][rng.random_range(0..3)];
    let legs: Vec<Leg> = (0..4)
        .map(|m| {
            let minor = m % 2 == 1;
            Leg {
                angle: m as f64 * FRAC_PI_2,
                n: if minor { 1 } else { n },
                limit_mph: if minor { 25.0 } else { limit },
                len: 150.0,
                stop_sign: minor,
            }
        })
        .collect();
    let mut map = Map::new(rng.random_range(100..400));
    let j = junction(&mut map, &legs, None, 0.0);
    // Buildings on the two corners beside the SDC's approach (leg 3, from the south).
    for (a, b) in [(3usize, 0usize), (2, 3)] {
        let (ua, ub) = (j.u(a), j.u(b));
        let x0 = legs[b].n as f64 * super::roads::LANE_W + rng.random_range(3.0..4.5);
        let y0 = legs[a].n as f64 * super::roads::LANE_W + rng.random_range(3.0..4.5);
        let (w, d) = (rng.random_range(25.0..40.0), rng.random_range(25.0..40.0));
        map.occluders.push([
            ua * x0 + ub * y0,
            ua * (x0 + w) + ub * y0,
            ua * (x0 + w) + ub * (y0 + d),
            ua * x0 + ub * (y0 + d),
        ]);
    }
    let mut specs = Vec::new();
    let mut placer = Placer::default();
    let v = 25.0 * MPH * rng.random_range(0.7..0.95);
    place_sdc(&map, &j, rng, &mut placer, &mut specs, 3, (20.0, 45.0), v);
    // Cross traffic approaching from behind the buildings, on both major approaches.
    let density = rng.random_range(0.6..1.3);
    for m in [0usize, 2] {
        for kk in 0..legs[m].n {
            let chain = j.roads[m].bwd[kk].clone();
            let len = agents::chain_length(&map, &chain);
            let jj = &j;
            platoon(
                &map,
                rng,
                &mut placer,
                &mut specs,
                &chain,
                len - 110.0,
                len - 35.0,
                density,
                &mut |r| jj.route(&pick(jj, r, m, kk)),
            );
        }
    }
    fill(&map, &j, rng, &mut placer, &mut specs, density * 0.6, &[0, 1, 2]);
    let nw = rng.random_range(0..3);
    walkers(&j, rng, &mut specs, nw);
    map.finish(3.0);
    Scene { map, specs, sdc: 0, interaction: None, occlusion: true }
}

/// A random movement from approach lane `kk` of leg `m` (straight preferred).
fn pick(j: &Junction, rng: &mut ChaCha8Rng, m: usize, kk: usize) -> super::roads::Move {
    let opts: Vec<&super::roads::Move> =
        j.moves.iter().filter(|mv| mv.from == m && mv.k_from == kk).collect();
    let weights: Vec<f64> =
        opts.iter().map(|mv| if mv.turn == Turn::Straight { 2.0 } else { 1.0 }).collect();
    let total: f64 = weights.iter().sum();
    let mut x = rng.random_range(0.0..total.max(1e-9));
    for (mv, w) in opts.iter().zip(&weights) {
        if x < *w {
            return **mv;
        }
        x -= w;
    }
    *opts.last().copied().unwrap_or(&j.moves[0])
}

/// The SDC on leg `m`, front `d` metres before the stop line (`d` drawn from `d_range`).
#[allow(clippy::too_many_arguments)]
fn place_sdc(
    map: &Map,
    j: &Junction,
    rng: &mut ChaCha8Rng,
    placer: &mut Placer,
    specs: &mut Vec<Spec>,
    m: usize,
    d_range: (f64, f64),
    v: f64,
) {
    let kk = rng.random_range(0..j.legs[m].n);
    let mv = pick(j, rng, m, kk);
    let chain = &j.roads[m].bwd[kk];
    let len = agents::chain_length(map, chain);
    let d = rng.random_range(d_range.0..d_range.1);
    let s = len - d - SDC_DIMS[0] / 2.0;
    placer.claim(chain[0], s - SDC_DIMS[0] / 2.0 - 1.0, s + SDC_DIMS[0] / 2.0 + 1.0);
    specs.push(sdc(map, rng, &j.route(&mv), s, v));
}

/// Platoons on every approach lane of `legs` (random movements) and on every exit lane.
fn fill(
    map: &Map,
    j: &Junction,
    rng: &mut ChaCha8Rng,
    placer: &mut Placer,
    specs: &mut Vec<Spec>,
    density: f64,
    legs: &[usize],
) {
    for &m in legs {
        for kk in 0..j.legs[m].n {
            let chain = j.roads[m].bwd[kk].clone();
            let len = agents::chain_length(map, &chain);
            platoon(map, rng, placer, specs, &chain, 5.0, len - 3.0, density, &mut |r| {
                j.route(&pick(j, r, m, kk))
            });
            let out = j.roads[m].fwd[kk].clone();
            let olen = agents::chain_length(map, &out);
            let o2 = out.clone();
            platoon(map, rng, placer, specs, &out, 8.0, olen - 20.0, density * 0.5, &mut |_| {
                o2.clone()
            });
        }
    }
}

/// Cyclists riding the kerb side of the outer approach lane of a random leg, straight on or
/// turning right; vehicles behind them follow.
fn kerb_cyclists(
    map: &Map,
    j: &Junction,
    rng: &mut ChaCha8Rng,
    placer: &mut Placer,
    specs: &mut Vec<Spec>,
    count: usize,
    legs: &[usize],
) {
    for _ in 0..count {
        let m = legs[rng.random_range(0..legs.len())];
        let kk = j.legs[m].n - 1;
        let opts: Vec<&super::roads::Move> = j
            .moves
            .iter()
            .filter(|mv| mv.from == m && mv.k_from == kk && mv.turn != Turn::Left)
            .collect();
        let Some(mv) = opts.get(rng.random_range(0..opts.len().max(1))).copied() else { continue };
        let chain = &j.roads[m].bwd[kk];
        let len = agents::chain_length(map, chain);
        let s = rng.random_range(10.0..(len - 10.0).max(11.0));
        if !placer.claim(chain[0], s - 6.0, s + 6.0) {
            continue;
        }
        let idm = agents::idm_cyclist(rng);
        let mut spec = Spec::on_lanes(
            map,
            &j.route(mv),
            Kind::Cyclist,
            agents::cyclist_dims(rng),
            s,
            idm.cap,
            idm,
        );
        spec.shifts.push(Shift::constant(-1.1));
        specs.push(spec);
    }
}

/// Pedestrians walking a sidewalk toward the junction, crossing a leg at its crosswalk and
/// walking back out on the other side (or just strolling along a sidewalk).
fn walkers(j: &Junction, rng: &mut ChaCha8Rng, specs: &mut Vec<Spec>, count: usize) {
    for _ in 0..count {
        let m = rng.random_range(0..j.legs.len());
        let (u, n) = (j.u(m), left(j.u(m)));
        let wo = j.walk_offset(m);
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let r0 = j.r_cross + rng.random_range(3.0..40.0);
        let r1 = j.r_cross + rng.random_range(20.0..60.0);
        let dims = agents::pedestrian_dims(rng);
        let idm = agents::idm_walker(rng);
        if rng.random_bool(0.7) {
            let p = [
                u * r0 + n * (side * wo),
                u * j.r_cross + n * (side * wo),
                u * j.r_cross - n * (side * wo),
                u * r1 - n * (side * wo),
            ];
            let path = Path::new(&super::geom::resample(&p, 0.5));
            let a = r0 - j.r_cross;
            let mut spec = Spec::walk(path, Kind::Pedestrian, dims, 0.0, idm.cap, idm);
            // The kerb is 1.5 m inside the walkway on both sides.
            spec.crossings.push(Crossing { s0: a + 1.2, s1: a + 2.0 * wo - 1.2, forced: false });
            specs.push(spec);
        } else {
            let r_end = if rng.random_bool(0.5) { r0 + 80.0 } else { j.r_cross + 1.0 };
            let p = [u * r0 + n * (side * wo), u * r_end + n * (side * wo)];
            let path = Path::new(&p);
            specs.push(Spec::walk(path, Kind::Pedestrian, dims, 0.0, idm.cap, idm));
        }
    }
}
