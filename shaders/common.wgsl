// Shared structs and helpers of the refiner kernels (prepended to each kernel's source).
// Keep in sync with src/refine/layout.rs (structs) and src/refine/cpu/* (helpers of the same
// names).

const WG_SIZE: u32 = 64u;
const N_STEPS: u32 = 50u;
const N_BLOCKS: u32 = 10u;

// Keep in sync with FrenetParams in src/refine/layout.rs.
struct FrenetParams {
    n_problems: u32,
    problem_offset: u32,
    n_stations: u32,
    n_lateral: u32,
    station_spacing_m: f32,
    grid_size: u32,
    n_frames: u32,
    pixels_per_m: f32,
    sdc_row: f32,
    sdc_col: f32,
    epsilon: f32,
    _pad: u32,
}

// Keep in sync with GnParams in src/refine/layout.rs.
struct GnParams {
    n_problems: u32,
    max_iterations: u32,
    n_stations: u32,
    n_frames: u32,
    dt: f32,
    frame_dt: f32,
    station_spacing_m: f32,
    safety_offset_m: f32,
    w_progress: f32,
    w_accel: f32,
    w_jerk: f32,
    w_lat_accel: f32,
    w_route: f32,
    w_red_light: f32,
    w_safety: f32,
    w_imitation_s: f32,
    w_imitation_d: f32,
    w_reverse: f32,
    red_light_offset_m: f32,
    safety_headway_s: f32,
    lambda_init: f32,
    lambda_up: f32,
    lambda_down: f32,
    lambda_min: f32,
    lambda_max: f32,
    cost_tol_rel: f32,
    cost_tol_abs: f32,
    grad_tol: f32,
    phase: u32,
    rear_margin_m: f32,
    rear_weight: f32,
    _pad0: u32,
}

// Keep in sync with GnProblem in src/refine/layout.rs.
struct GnProblem {
    s0: f32,
    d0: f32,
    v0: f32,
    a0: f32,
    dd0: f32,
    v_limit: f32,
    s_red: f32,
    ego_front_m: f32,
    ego_rear_m: f32,
    lateral_spacing_m: f32,
    has_red: u32,
    status: u32,
}

// Keep in sync with GnSummary in src/refine/layout.rs.
struct GnSummary {
    costs: array<f32, 10>,
    initial_cost: f32,
    iterations: u32,
    termination: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Keep in sync with Stage2Params in src/refine/layout.rs.
struct Stage2Params {
    n_problems: u32,
    problem_offset: u32,
    grid_size: u32,
    n_channels: u32,
    current_channel: u32,
    flow_warp: u32,
    phase: u32,
    _pad0: u32,
    threshold: f32,
    vru_gain: f32,
    floor: f32,
    _pad1: f32,
}

// Keep in sync with Stage2Problem in src/refine/layout.rs.
struct Stage2Problem {
    sample: u32,
    ego_row0: u32,
    ego_col0: u32,
    ego_rows: u32,
    ego_cols: u32,
    ego_bits: u32,
    present: u32,
    _pad: u32,
}

// Lateral offset of cell j in a corridor of `spacing`. Mirrors
// refine::cpu::frenet_gather::lateral_offset.
fn lateral_offset(p: FrenetParams, spacing: f32, j: u32) -> f32 {
    return (f32(j) - 0.5 * (f32(p.n_lateral) - 1.0)) * spacing;
}

// NaN or ±inf, tested on the bits so that no fast-math assumption can fold it away.
fn is_nonfinite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

// NaN, tested on the bits.
fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

// Rust's f32::min: the other operand where one is NaN.
fn rust_min(a: f32, b: f32) -> f32 {
    if (is_nan(a)) {
        return b;
    }
    if (is_nan(b)) {
        return a;
    }
    return min(a, b);
}

// Rust's f32::clamp(lo, hi): NaN stays NaN.
fn rust_clamp(x: f32, lo: f32, hi: f32) -> f32 {
    if (is_nan(x)) {
        return x;
    }
    return min(max(x, lo), hi);
}
