//! What the scene families build and the helpers they share for placing agents: [`Scene`],
//! [`Knobs`], [`Placer`], platoons, the SDC. Every family module imports this one and none
//! imports another family's module.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::agents::{Kind, SDC_DIMS, Spec, idm_driver, vehicle_dims};
use super::map::{MPH, Map};

/// A scene before simulation: map, agents, which one is the SDC.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The map.
    pub map: Map,
    /// Agents; index `sdc` is the self-driving car.
    pub specs: Vec<Spec>,
    /// The SDC's index.
    pub sdc: usize,
    /// Agent staged to interact with the SDC (braking lead, cut-in, pedestrian), if any.
    pub interaction: Option<usize>,
    /// Apply line-of-sight occlusion from the SDC (the `occluded` family).
    pub occlusion: bool,
}

/// Knobs the families read.
#[derive(Clone, Copy, Debug)]
pub struct Knobs {
    /// Probability of a staged interaction.
    pub interaction_prob: f64,
    /// Simulation time of the current step, s (warm-up plus 1 s of history).
    pub t_current: f64,
}

/// Remembers occupied stretches `[lo, hi]` of lane chains (keyed by their first lane id) so
/// that placed vehicles never start overlapping.
#[derive(Default)]
pub struct Placer {
    taken: Vec<(i64, f64, f64)>,
}

impl Placer {
    /// Claims `[lo, hi]` on `key` if free.
    pub fn claim(&mut self, key: i64, lo: f64, hi: f64) -> bool {
        if self.taken.iter().any(|&(k, a, b)| k == key && lo < b && hi > a) {
            return false;
        }
        self.taken.push((key, lo, hi));
        true
    }
}

/// Places a platoon on a lane chain from `from` to `to` (arc length of the box centre),
/// spacing by a random headway; `route_for` gives each vehicle's route (starting with
/// `chain`). Returns the agents added.
#[allow(clippy::too_many_arguments)]
pub fn platoon(
    map: &Map,
    rng: &mut ChaCha8Rng,
    placer: &mut Placer,
    specs: &mut Vec<Spec>,
    chain: &[i64],
    from: f64,
    to: f64,
    density: f64,
    route_for: &mut dyn FnMut(&mut ChaCha8Rng) -> Vec<i64>,
) -> Vec<usize> {
    let mut out = Vec::new();
    let Some(&key) = chain.first() else { return out };
    let limit = map.lane(key).limit_mph * MPH;
    let mut s = from + rng.random_range(0.0..20.0) / density;
    while s < to {
        let dims = vehicle_dims(rng);
        let idm = idm_driver(rng);
        let v = limit * idm.limit_factor * rng.random_range(0.85..1.0);
        let (lo, hi) = (s - dims[0] / 2.0 - 1.0, s + dims[0] / 2.0 + 1.0);
        if placer.claim(key, lo, hi) {
            let route = route_for(rng);
            out.push(specs.len());
            specs.push(Spec::on_lanes(map, &route, Kind::Vehicle, dims, s, v, idm));
        }
        s += dims[0] + idm.s0 + v * idm.headway * rng.random_range(1.0..3.0) / density;
    }
    out
}

/// The SDC on `route` at arc length `s`, speed `v`.
pub fn sdc(map: &Map, rng: &mut ChaCha8Rng, route: &[i64], s: f64, v: f64) -> Spec {
    let mut idm = idm_driver(rng);
    idm.headway = rng.random_range(1.2..1.6);
    idm.limit_factor = rng.random_range(0.9..1.0);
    Spec::on_lanes(map, route, Kind::Vehicle, SDC_DIMS, s, v, idm)
}

/// A passenger-car box (parking stalls, kerbside parking).
pub fn vehicle_dims_car(rng: &mut ChaCha8Rng) -> [f64; 3] {
    [rng.random_range(4.2..5.0), rng.random_range(1.75..2.0), rng.random_range(1.4..1.8)]
}
