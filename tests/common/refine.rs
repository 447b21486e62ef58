//! Refiner fixtures shared by the CPU refiner tests and the GPU kernel tests.

use opgp::refine::{RefineBatch, RefineProblem};
use opgp::shapes::{
    GRID_PIXELS, GRID_SIZE, N_FRAMES, N_STEPS, PIXELS_PER_M, REFINE_OCCUPANCY_LEN, SDC_COL, SDC_ROW,
};

/// A straight route along +x, a plan at constant speed `v` (no acceleration), limit 12 m/s,
/// no red light, a 4.8 m x 2.0 m SDC.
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
        ego_width_m: 2.0,
    }
}

/// An empty-occupancy batch of `problems`.
pub fn batch_of(problems: Vec<RefineProblem>) -> RefineBatch {
    let n = problems.len();
    RefineBatch { problems, occupancy: vec![0; n * REFINE_OCCUPANCY_LEN] }
}

/// The pixel (row, column) of an ego-frame point, the refiner's own rounding.
pub fn pixel(x: f32, y: f32) -> (usize, usize) {
    (
        (SDC_ROW + 0.5 - PIXELS_PER_M * x).floor() as usize,
        (SDC_COL + 0.5 - PIXELS_PER_M * y).floor() as usize,
    )
}

/// Sets to `value` the pixels of problem `b` whose centres lie in x ∈ [x0, x1], |y| ≤ half_w in
/// `frames` (0 is now, 1..5 the prediction at t = 1..5 s). Returns the near edge in metres of
/// the painted pixels (pixel row r covers x in ((row_sdc + ½ − r − 1)/ppm, (row_sdc + ½ − r)/ppm]).
pub fn paint(
    batch: &mut RefineBatch,
    b: usize,
    frames: std::ops::Range<usize>,
    x0: f32,
    x1: f32,
    half_w: f32,
    value: u8,
) -> f32 {
    let (r_far, _) = pixel(x1, 0.0);
    let (r_near, _) = pixel(x0, 0.0);
    let (_, c_l) = pixel(0.0, half_w);
    let (_, c_r) = pixel(0.0, -half_w);
    let size = GRID_SIZE as usize;
    let occ = &mut batch.occupancy[b * REFINE_OCCUPANCY_LEN..(b + 1) * REFINE_OCCUPANCY_LEN];
    for f in frames {
        assert!(f < N_FRAMES);
        for r in r_far..=r_near.min(size - 1) {
            for c in c_l..=c_r.min(size - 1) {
                occ[f * GRID_PIXELS + r * size + c] = value;
            }
        }
    }
    (SDC_ROW + 0.5 - r_near as f32 - 1.0) / PIXELS_PER_M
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
    /// A zero-width SDC: rejected (no corridor).
    pub const ZERO_WIDTH: usize = 5;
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
    let mut thin = straight_scene(6.0);
    thin.ego_width_m = 0.0;
    let mut batch = batch_of(vec![still, red0, short, straight_scene(0.0), nan, thin]);
    let b = edge::BLOCKED;
    batch.occupancy[b * REFINE_OCCUPANCY_LEN..(b + 1) * REFINE_OCCUPANCY_LEN].fill(255);
    batch
}
