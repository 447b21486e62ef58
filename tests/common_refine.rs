//! Refiner fixtures shared by `tests/refine.rs` and `tests/gpu_refine.rs`.

use opgp::refine::{N_STEPS, RefineProblem};

/// A straight route along +x, a plan at constant speed `v` (no acceleration), limit 12 m/s,
/// no red light, a 4.8 m SDC.
pub fn straight_scene(v: f32) -> RefineProblem {
    let mut plan = [[0.0f32; 3]; N_STEPS];
    for (k, p) in plan.iter_mut().enumerate() {
        *p = [v * (k + 1) as f32 * 0.1, 0.0, 0.0];
    }
    RefineProblem {
        route: vec![[-10.0, 0.0], [150.0, 0.0]],
        plan,
        speed_mps: v,
        accel_mps2: 0.0,
        speed_limit_mps: 12.0,
        red_light_station_m: None,
        ego_length_m: 4.8,
    }
}
