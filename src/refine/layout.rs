//! `#[repr(C)]` bytemuck mirrors of every WGSL struct of the refiner kernels.
//!
//! Keep in sync with `shaders/common.wgsl` (same field order, names and types). The test
//! `layout_sizes_match_naga` in `tests/gpu/gpu_refine.rs` compares each `size_of` here with the
//! span naga reflects from the WGSL, so drift fails on CPU-only CI too. The CPU twins in
//! [`crate::refine::cpu`] take these same structs, so both sides read one definition of the
//! inputs.

use bytemuck::{Pod, Zeroable};

/// Parameters of `frenet_gather` and `occupancy_cost` (a uniform).
/// Keep in sync with `struct FrenetParams` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct FrenetParams {
    /// Problems in this dispatch.
    pub n_problems: u32,
    /// Index of the dispatch's first problem in the batch: geometry, problems and outputs
    /// are indexed by `problem_offset + local`, the chunked occupancy buffer by `local`.
    pub problem_offset: u32,
    /// Stations S.
    pub n_stations: u32,
    /// Lateral cells D of the corridor (their spacing is per problem,
    /// [`GnProblem::lateral_spacing_m`]).
    pub n_lateral: u32,
    /// Station spacing, metres.
    pub station_spacing_m: f32,
    /// Occupancy grid side in pixels (128).
    pub grid_size: u32,
    /// Frames F (current + predicted = 6).
    pub n_frames: u32,
    /// Pixels per metre (1.6).
    pub pixels_per_m: f32,
    /// Row of the SDC (96).
    pub sdc_row: f32,
    /// Column of the SDC (64).
    pub sdc_col: f32,
    /// ε: a station is confident when its column mass exceeds it.
    pub epsilon: f32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}
const _: () = assert!(core::mem::size_of::<FrenetParams>() == 48);

/// Parameters of `gauss_newton` (a uniform). Keep in sync with `struct GnParams` in
/// `shaders/common.wgsl`; the meaning of each field is documented on
/// [`crate::refine::RefinerConfig`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
#[allow(missing_docs, reason = "fields are documented on RefinerConfig")]
pub struct GnParams {
    pub n_problems: u32,
    pub max_iterations: u32,
    pub n_stations: u32,
    pub n_frames: u32,
    pub dt: f32,
    pub frame_dt: f32,
    pub station_spacing_m: f32,
    /// safety_margin_m + safety_slack_m.
    pub safety_offset_m: f32,
    pub w_progress: f32,
    pub w_accel: f32,
    pub w_jerk: f32,
    pub w_lat_accel: f32,
    pub w_route: f32,
    pub w_red_light: f32,
    pub w_safety: f32,
    pub w_imitation_s: f32,
    pub w_imitation_d: f32,
    pub w_reverse: f32,
    /// red_light_margin_m + red_light_slack_m.
    pub red_light_offset_m: f32,
    /// The safety gap grows by this times `max(v0, 0)` (a constant per problem).
    pub safety_headway_s: f32,
    pub lambda_init: f32,
    pub lambda_up: f32,
    pub lambda_down: f32,
    pub lambda_min: f32,
    pub lambda_max: f32,
    pub cost_tol_rel: f32,
    pub cost_tol_abs: f32,
    pub grad_tol: f32,
    /// Phase of the `gauss_newton` dispatch: 0 init, 1 one iteration, 2 finish (set by the host
    /// kernel; ignored by the CPU twin, which loops).
    pub phase: u32,
    pub rear_margin_m: f32,
    pub rear_weight: f32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}
const _: () = assert!(core::mem::size_of::<GnParams>() == 128);

/// One problem: the ego's Frenet state, its size and the scalars of the costs.
/// Keep in sync with `struct GnProblem` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GnProblem {
    /// Ego station s_0 (usually 0: stations start at the ego's projection), metres.
    pub s0: f32,
    /// Ego lateral offset d_0, metres (left positive).
    pub d0: f32,
    /// ṡ_{-1}: current speed along the route, m/s.
    pub v0: f32,
    /// s̈_{-1}: current acceleration along the route, m/s².
    pub a0: f32,
    /// ḋ_{-1}: current lateral speed, m/s.
    pub dd0: f32,
    /// Speed limit for the progress residual, m/s.
    pub v_limit: f32,
    /// Station of the red light's stop line, metres (read only when `has_red` is 1).
    pub s_red: f32,
    /// Distance from the ego's reference point to its front bumper, metres.
    pub ego_front_m: f32,
    /// Distance from the ego's reference point to its rear bumper, metres: occupancy counts
    /// for the safety cost from the planned rear onwards.
    pub ego_rear_m: f32,
    /// Spacing of the corridor's lateral cells, metres: the corridor spans the ego's width
    /// plus the configured margin.
    pub lateral_spacing_m: f32,
    /// 1 when a red light applies, else 0.
    pub has_red: u32,
    /// 0 when the host accepted the inputs; otherwise a [`crate::refine::Termination`] code,
    /// and the kernels leave the problem untouched.
    pub status: u32,
}
const _: () = assert!(core::mem::size_of::<GnProblem>() == 48);

/// Per-problem result of `gauss_newton`. Keep in sync with `struct GnSummary` in
/// `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GnSummary {
    /// ½‖r‖² per residual block at the returned iterate, in [`crate::refine::Block`] order.
    pub costs: [f32; 10],
    /// Total cost at the initial iterate.
    pub initial_cost: f32,
    /// Damped Gauss-Newton iterations of the s-part (the d-part is linear: one solve).
    pub iterations: u32,
    /// [`crate::refine::Termination`] code.
    pub termination: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 3],
}
const _: () = assert!(core::mem::size_of::<GnSummary>() == 64);

/// Parameters of `stage2_occupancy` (a uniform): the published post-processing of the
/// network's outputs into the refiner's u8 grid (`eval::stage2::stage2_occupancy` is the CPU
/// twin; the thresholds are [`crate::eval::EvalConfig`]'s). Keep in sync with
/// `struct Stage2Params` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Stage2Params {
    /// Problems in this dispatch.
    pub n_problems: u32,
    /// Index of the dispatch's first problem in the [`Stage2Problem`] array; the output is
    /// indexed by the local problem.
    pub problem_offset: u32,
    /// Grid side H = W (128).
    pub grid_size: u32,
    /// Channels C of the bound current-occupancy planes `[B][C][H][W]` (3 where
    /// `eval::stage2_device` binds the current step's class planes alone).
    pub n_channels: u32,
    /// Channel of the current step's vehicle plane in them (pedestrian and cyclist follow):
    /// 0 for those three planes, `3·(T − 1)` for the whole visual input.
    pub current_channel: u32,
    /// 1: flow-warp the prediction (the model has a flow head and the config asks for it).
    pub flow_warp: u32,
    /// 0: the per-problem class-presence flags; 1: the grid (set by the host kernel).
    pub phase: u32,
    /// Padding to 16 bytes.
    pub _pad0: u32,
    /// Vehicle + occluded kept where at least this.
    pub threshold: f32,
    /// Pedestrian and cyclist gain where the class is present now.
    pub vru_gain: f32,
    /// Values below this (after gain and clamp) dropped.
    pub floor: f32,
    /// Padding to 16 bytes.
    pub _pad1: f32,
}
const _: () = assert!(core::mem::size_of::<Stage2Params>() == 48);

/// One refine problem's view of the network batch for `stage2_occupancy`. Keep in sync with
/// `struct Stage2Problem` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Stage2Problem {
    /// Index of the problem's sample in the network batch (skipped samples have none).
    pub sample: u32,
    /// First row of the bounding box of the SDC's own cells at the current step.
    pub ego_row0: u32,
    /// First column of that box.
    pub ego_col0: u32,
    /// Rows of the box (0: no SDC cells).
    pub ego_rows: u32,
    /// Columns of the box.
    pub ego_cols: u32,
    /// Index of the box's first word in the ego-bits array: bit `r·cols + c` (row-major in
    /// the box, 32 per word, least significant first) is set where the SDC is.
    pub ego_bits: u32,
    /// Written by the kernel's phase 0: bit c set where class c (vehicle, pedestrian,
    /// cyclist) is present now.
    pub present: u32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}
const _: () = assert!(core::mem::size_of::<Stage2Problem>() == 32);

/// Workgroup size of every refiner kernel; mirrors `const WG_SIZE` in `shaders/common.wgsl`.
pub const WG_SIZE: u32 = 64;
