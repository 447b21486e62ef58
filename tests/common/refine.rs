//! Refiner fixtures shared by the CPU refiner tests and the GPU kernel tests.

use opgp::refine::{RefineBatch, RefineProblem};
use opgp::shapes::{CURRENT_LEN, N_STEPS, OCCUPANCY_LEN};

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

/// An empty-occupancy batch of `problems`.
pub fn batch_of(problems: Vec<RefineProblem>) -> RefineBatch {
    let n = problems.len();
    RefineBatch {
        problems,
        occupancy: vec![0.0; n * OCCUPANCY_LEN],
        current_occupancy: vec![0.0; n * CURRENT_LEN],
    }
}

/// Indices of [`edge_case_batch`]'s problems.
pub mod edge {
    /// Standstill, speed limit 0, a plan that stays put.
    pub const STANDSTILL: usize = 0;
    /// A red light at 0 m: under the bumper, so the block must stay inactive.
    pub const RED_AT_ZERO: usize = 1;
    /// A route shorter than the 100 m of stations.
    pub const SHORT_ROUTE: usize = 2;
    /// Standstill in a corridor occupied everywhere, now and in every frame.
    pub const BLOCKED: usize = 3;
    /// A NaN in the plan: rejected.
    pub const NAN_PLAN: usize = 4;
    /// A NaN occupancy pixel inside the corridor: rejected.
    pub const NAN_OCCUPANCY: usize = 5;
    /// Problems in the batch.
    pub const COUNT: usize = 6;
}

/// The edge cases both refiner paths must handle (indices in [`edge`]).
pub fn edge_case_batch() -> RefineBatch {
    let mut still = straight_scene(0.0);
    still.speed_limit_mps = 0.0;
    let mut red0 = straight_scene(5.0);
    red0.red_light_station_m = Some(0.0);
    let mut short = straight_scene(10.0);
    short.route = vec![[-2.0, 0.0], [20.0, 0.0]];
    let mut nan = straight_scene(3.0);
    nan.plan[3][1] = f32::NAN;
    let mut batch =
        batch_of(vec![still, red0, short, straight_scene(0.0), nan, straight_scene(8.0)]);
    let b = edge::BLOCKED;
    batch.occupancy[b * OCCUPANCY_LEN..(b + 1) * OCCUPANCY_LEN].fill(1.0);
    batch.current_occupancy[b * CURRENT_LEN..(b + 1) * CURRENT_LEN].fill(1.0);
    // Vehicle class, frame t = 1 s, 5 m ahead of the SDC (row 88, column 64).
    batch.occupancy[edge::NAN_OCCUPANCY * OCCUPANCY_LEN + 128 * 88 + 64] = f32::NAN;
    batch
}
