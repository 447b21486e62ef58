// gauss_newton: damped Gauss-Newton on (s_dot, d_dot), every iteration on the device.
// Dispatch (ceil(B / WG_SIZE), 1, 1) once per phase (see main), one invocation per problem; mirrors
// refine::cpu::gauss_newton (same loops, same operation order; see that module for the math).
// The two 50 x 50 subsystems (s and d) are solved one after the other with their own damping.

@group(0) @binding(0) var<uniform> params: GnParams;
@group(0) @binding(1) var<storage, read_write> problems: array<GnProblem>;
@group(0) @binding(2) var<storage, read_write> targets: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> u_init: array<f32>;
@group(0) @binding(4) var<storage, read_write> pq: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read_write> flags: array<u32>;
@group(0) @binding(6) var<storage, read_write> u_out: array<f32>;
@group(0) @binding(7) var<storage, read_write> summary: array<GnSummary>;
// [B][SCRATCH] per-problem working memory: the 50 x 50 normal-equation matrix, the 50-vectors
// below and the solver state, which must survive between the per-iteration dispatches. (On
// hardware GPUs 12 KB of private arrays per invocation would spill to memory anyway.)
@group(0) @binding(8) var<storage, read_write> sc: array<f32>;
const SCRATCH: u32 = 3160u;
// Solver state per problem: λ_s, cost_s, done_s, λ_d, cost_d, done_d, iterations, initial cost, active.
const O_STATE: u32 = 3150u;
const O_BV: u32 = 2500u;
const O_COL: u32 = 2550u;
const O_XV: u32 = 2600u;
const O_TRIAL: u32 = 2650u;
const O_US: u32 = 2700u;
const O_UD: u32 = 2750u;
const O_EV: u32 = 2800u;
const O_L_G2: u32 = 2850u;
const O_L_GR: u32 = 2900u;
const O_L_DIAG: u32 = 2950u;
const O_L_DIAG_B: u32 = 3000u;
const O_L_BAND1: u32 = 3050u;
const O_L_BAND2: u32 = 3100u;

const N: u32 = 50u;

var<private> hb: u32;
var<private> costs: array<f32, 10>;
var<private> prob: GnProblem;
var<private> tgt_base: u32;
var<private> pq_base: u32;

fn frame_weight(k: u32) -> vec2<f32> {
    let tau = (f32(k + 1u) * params.dt) / params.frame_dt;
    let f0 = min(u32(max(floor(tau), 0.0)), params.n_frames - 2u);
    return vec2<f32>(f32(f0), tau - f32(f0));
}

fn red_light_active() -> bool {
    return prob.has_red != 0u && prob.s_red >= prob.s0 + prob.ego_front_m;
}

fn safety_frame(base: u32, stride: u32, s: f32) -> vec2<f32> {
    // Float → u32 of NaN or out-of-range values is undefined in SPIR-V, so clamp with NaN
    // going to 0 first, as Rust's saturating `as` does in the twin.
    var x = ceil(s / params.station_spacing_m);
    if (!(x > 0.0)) { x = 0.0; }
    x = min(x, f32(stride - 1u));
    let n = u32(x);
    let e = pq[base + n];
    return vec2<f32>(s * e.x - e.y, e.x);
}

// s-part residuals of `u` (us or trial); fills l_* when `lin`, adds to `costs` when `write`.
fn eval_s(lin: bool, write: bool) -> f32 {
    let dt = params.dt;
    let stride = params.n_stations + 1u;
    let red = red_light_active();
    let s_stop = prob.s_red - params.red_light_margin_m;
    var s = prob.s0;
    var c0 = 0.0; var c1 = 0.0; var c2 = 0.0; var c5 = 0.0; var c6 = 0.0; var c7 = 0.0; var c9 = 0.0;
    for (var k = 0u; k < N; k++) {
        let sd = sc[hb + O_EV + k];
        s += dt * sd;
        var sd1 = prob.v0;
        if (k >= 1u) { sd1 = sc[hb + O_EV + k - 1u]; }
        let acc = (sd - sd1) / dt;
        var acc1 = prob.a0;
        if (k >= 1u) {
            var sd2 = prob.v0;
            if (k >= 2u) { sd2 = sc[hb + O_EV + k - 2u]; }
            acc1 = (sd1 - sd2) / dt;
        }
        let r0 = params.w_progress * (sd - prob.v_limit);
        let r1 = params.w_accel * acc;
        let r2 = params.w_jerk * (acc - acc1) / dt;
        let pen = s + prob.ego_front_m - s_stop;
        var r5 = 0.0; var g5 = 0.0;
        if (red && pen > 0.0) { r5 = params.w_red_light * pen; g5 = params.w_red_light; }
        let fw = frame_weight(k);
        let f0 = u32(fw.x);
        let alpha = fw.y;
        let sf = max(s, prob.s0) + prob.ego_front_m + params.safety_offset_m;
        let e0 = safety_frame(pq_base + f0 * stride, stride, sf);
        let e1 = safety_frame(pq_base + (f0 + 1u) * stride, stride, sf);
        let r6 = params.w_safety * ((1.0 - alpha) * e0.x + alpha * e1.x);
        var g6 = 0.0;
        if (s >= prob.s0) { g6 = params.w_safety * ((1.0 - alpha) * e0.y + alpha * e1.y); }
        let r7 = params.w_imitation_s * (s - targets[tgt_base + k].x);
        let g7 = params.w_imitation_s;
        var r9 = 0.0; var g9 = 0.0;
        if (sd < 0.0) { r9 = params.w_reverse * sd; g9 = params.w_reverse; }
        c0 += r0 * r0; c1 += r1 * r1; c2 += r2 * r2; c5 += r5 * r5; c6 += r6 * r6; c7 += r7 * r7; c9 += r9 * r9;
        if (lin) {
            sc[hb + O_L_G2 + k] = g5 * g5 + g6 * g6 + g7 * g7;
            sc[hb + O_L_GR + k] = g5 * r5 + g6 * r6 + g7 * r7;
            sc[hb + O_L_DIAG + k] = params.w_progress * params.w_progress + g9 * g9;
            sc[hb + O_L_DIAG_B + k] = params.w_progress * r0 + g9 * r9;
            sc[hb + O_L_BAND1 + k] = r1;
            sc[hb + O_L_BAND2 + k] = r2;
        }
    }
    var total = 0.0;
    total += 0.5 * c0; total += 0.5 * c1; total += 0.5 * c2; total += 0.5 * c5;
    total += 0.5 * c6; total += 0.5 * c7; total += 0.5 * c9;
    if (write) {
        costs[0] += 0.5 * c0; costs[1] += 0.5 * c1; costs[2] += 0.5 * c2; costs[5] += 0.5 * c5;
        costs[6] += 0.5 * c6; costs[7] += 0.5 * c7; costs[9] += 0.5 * c9;
    }
    return total;
}

// d-part residuals; see eval_s.
fn eval_d(lin: bool, write: bool) -> f32 {
    let dt = params.dt;
    var d = prob.d0;
    var c3 = 0.0; var c4 = 0.0; var c8 = 0.0;
    for (var k = 0u; k < N; k++) {
        let dd = sc[hb + O_EV + k];
        d += dt * dd;
        var dd1 = prob.dd0;
        if (k >= 1u) { dd1 = sc[hb + O_EV + k - 1u]; }
        let r3 = params.w_lat_accel * (dd - dd1) / dt;
        let r4 = params.w_route * d;
        let r8 = params.w_imitation_d * (d - targets[tgt_base + k].y);
        c3 += r3 * r3; c4 += r4 * r4; c8 += r8 * r8;
        if (lin) {
            sc[hb + O_L_G2 + k] = params.w_route * params.w_route + params.w_imitation_d * params.w_imitation_d;
            sc[hb + O_L_GR + k] = params.w_route * r4 + params.w_imitation_d * r8;
            sc[hb + O_L_DIAG + k] = 0.0;
            sc[hb + O_L_DIAG_B + k] = 0.0;
            sc[hb + O_L_BAND1 + k] = r3;
            sc[hb + O_L_BAND2 + k] = 0.0;
        }
    }
    var total = 0.0;
    total += 0.5 * c3; total += 0.5 * c4; total += 0.5 * c8;
    if (write) {
        costs[3] += 0.5 * c3; costs[4] += 0.5 * c4; costs[8] += 0.5 * c8;
    }
    return total;
}


fn load_ev(which: u32) {
    for (var i = 0u; i < N; i++) {
        if (which == 0u) { sc[hb + O_EV + i] = sc[hb + O_US + i]; } else if (which == 1u) { sc[hb + O_EV + i] = sc[hb + O_UD + i]; } else { sc[hb + O_EV + i] = sc[hb + O_TRIAL + i]; }
    }
}
fn eval_s_of_us(lin: bool, write: bool) -> f32 { load_ev(0u); return eval_s(lin, write); }
fn eval_d_of_ud(lin: bool, write: bool) -> f32 { load_ev(1u); return eval_d(lin, write); }
fn eval_s_of_trial(lin: bool, write: bool) -> f32 { load_ev(2u); return eval_s(lin, write); }
fn eval_d_of_trial(lin: bool, write: bool) -> f32 { load_ev(2u); return eval_d(lin, write); }

fn assemble() {
    let dt = params.dt;
    var sg = 0.0;
    var sr = 0.0;
    for (var ii = 0u; ii < N; ii++) {
        let i = N - 1u - ii;
        sg += sc[hb + O_L_G2 + i];
        sr += sc[hb + O_L_GR + i];
        let hv = dt * dt * sg;
        for (var j = 0u; j <= i; j++) { sc[hb + i * N + j] = hv; }
        sc[hb + i * N + i] += sc[hb + O_L_DIAG + i];
        sc[hb + O_BV + i] = dt * sr + sc[hb + O_L_DIAG_B + i];
    }
}

// One banded residual row k with coefficients c (lags 0, 1, 2; `nc` of them) and value r.
fn add_band(k: u32, c: vec3<f32>, nc: u32, r: f32) {
    for (var lp = 0u; lp < nc; lp++) {
        if (lp <= k) {
            let pcol = k - lp;
            sc[hb + O_BV + pcol] += c[lp] * r;
            for (var lq = lp; lq < nc; lq++) {
                if (lq <= k) {
                    sc[hb + pcol * N + (k - lq)] += c[lp] * c[lq];
                }
            }
        }
    }
}

fn linearize(is_s: bool) {
    let dt = params.dt;
    if (is_s) {
        _ = eval_s_of_us(true, false);
        assemble();
        let a = params.w_accel / dt;
        let c = params.w_jerk / (dt * dt);
        for (var k = 0u; k < N; k++) {
            add_band(k, vec3<f32>(a, -a, 0.0), 2u, sc[hb + O_L_BAND1 + k]);
            add_band(k, vec3<f32>(c, -2.0 * c, c), 3u, sc[hb + O_L_BAND2 + k]);
        }
    } else {
        _ = eval_d_of_ud(true, false);
        assemble();
        let la = params.w_lat_accel / dt;
        for (var k = 0u; k < N; k++) {
            add_band(k, vec3<f32>(la, -la, 0.0), 2u, sc[hb + O_L_BAND1 + k]);
        }
    }
}

// Structured control flow only (no return from inside the loops): it keeps the inlined
// code simple for software compilers; the result equals the twin's early return.
fn damped_solve(lambda: f32) -> bool {
    for (var i = 0u; i < N; i++) {
        sc[hb + i * N + i] = sc[hb + i * N + i] * (1.0 + lambda) + 1e-6;
    }
    var ok = true;
    for (var k = 0u; k < N; k++) {
        let d = sc[hb + k * N + k];
        if (!(d > 0.0) || is_nonfinite(d)) { ok = false; }
        if (ok) {
            let l = sqrt(d);
            sc[hb + k * N + k] = l;
            for (var i = k + 1u; i < N; i++) {
                let v = sc[hb + i * N + k] / l;
                sc[hb + i * N + k] = v;
                sc[hb + O_COL + i] = v;
            }
            for (var i = k + 1u; i < N; i++) {
                let lik = sc[hb + O_COL + i];
                for (var j = k + 1u; j <= i; j++) {
                    sc[hb + i * N + j] -= lik * sc[hb + O_COL + j];
                }
            }
        }
    }
    if (ok) {
        for (var i = 0u; i < N; i++) {
            var s = sc[hb + O_BV + i];
            for (var j = 0u; j < i; j++) { s -= sc[hb + i * N + j] * sc[hb + O_XV + j]; }
            sc[hb + O_XV + i] = s / sc[hb + i * N + i];
        }
        for (var ii = 0u; ii < N; ii++) {
            let i = N - 1u - ii;
            var s = sc[hb + O_XV + i];
            for (var j = i + 1u; j < N; j++) { s -= sc[hb + j * N + i] * sc[hb + O_XV + j]; }
            sc[hb + O_XV + i] = s / sc[hb + i * N + i];
        }
    }
    return ok;
}

// One damped step of a subsystem; state = (lambda, cost, done) in and out.
fn gn_step(is_s: bool, state: vec3<f32>) -> vec3<f32> {
    var lambda = state.x;
    var cost = state.y;
    var done = state.z;
    linearize(is_s);
    var gmax = 0.0;
    for (var i = 0u; i < N; i++) { gmax = max(gmax, abs(sc[hb + O_BV + i])); }
    // Structured (no early return): see damped_solve.
    if (gmax < params.grad_tol) {
        done = 1.0;
    } else {
        let ok = damped_solve(lambda);
        // No infinity sentinel (a constant infinity is a shader-creation error in WGSL):
        // a failed factorisation is a rejected step through `ok`.
        var new_cost = cost;
        if (ok) {
            if (is_s) {
                for (var i = 0u; i < N; i++) { sc[hb + O_TRIAL + i] = sc[hb + O_US + i] - sc[hb + O_XV + i]; }
                new_cost = eval_s_of_trial(false, false);
            } else {
                for (var i = 0u; i < N; i++) { sc[hb + O_TRIAL + i] = sc[hb + O_UD + i] - sc[hb + O_XV + i]; }
                new_cost = eval_d_of_trial(false, false);
            }
        }
        if (ok && new_cost < cost) {
            let decrease = cost - new_cost;
            if (is_s) {
                for (var i = 0u; i < N; i++) { sc[hb + O_US + i] = sc[hb + O_TRIAL + i]; }
            } else {
                for (var i = 0u; i < N; i++) { sc[hb + O_UD + i] = sc[hb + O_TRIAL + i]; }
            }
            cost = new_cost;
            lambda = max(lambda * params.lambda_down, params.lambda_min);
            if (decrease <= params.cost_tol_rel * new_cost + params.cost_tol_abs) { done = 1.0; }
        } else {
            lambda *= params.lambda_up;
            if (lambda > params.lambda_max) { done = 1.0; }
        }
    }
    return vec3<f32>(lambda, cost, done);
}

// Phases (GnParams.phase): 0 = checks and initial cost, 1 = one iteration of both subsystems
// (dispatched max_iterations times in the same submission), 2 = final costs and summary.
// One iteration per dispatch rather than a loop inside one invocation: llvmpipe 15 miscompiled
// the 50-iteration loop around this body (it left the loop after two iterations).
@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let b = gid.x;
    if (b >= params.n_problems) {
        return;
    }
    prob = problems[b];
    tgt_base = b * N;
    pq_base = b * params.n_frames * (params.n_stations + 1u);
    hb = b * SCRATCH;
    let ub = b * 2u * N;
    let st = hb + O_STATE;
    if (params.phase == 0u) {
        var out: GnSummary;
        for (var i = 0u; i < 2u * N; i++) { u_out[ub + i] = u_init[ub + i]; }
        var finite = !(is_nonfinite(prob.s0) || is_nonfinite(prob.d0) || is_nonfinite(prob.v0) || is_nonfinite(prob.a0)
            || is_nonfinite(prob.dd0) || is_nonfinite(prob.v_limit) || is_nonfinite(prob.s_red) || is_nonfinite(prob.ego_front_m));
        for (var i = 0u; i < 2u * N; i++) { if (is_nonfinite(u_init[ub + i])) { finite = false; } }
        for (var k = 0u; k < N; k++) {
            let t = targets[tgt_base + k];
            if (is_nonfinite(t.x) || is_nonfinite(t.y)) { finite = false; }
        }
        for (var f = 0u; f < params.n_frames; f++) { if (flags[b * params.n_frames + f] != 0u) { finite = false; } }
        if (prob.status != 0u || !finite) {
            out.termination = select(2u, prob.status, prob.status != 0u);
            summary[b] = out;
            sc[st + 8u] = 0.0;
            return;
        }
        for (var k = 0u; k < N; k++) {
            sc[hb + O_US + k] = u_init[ub + k];
            sc[hb + O_UD + k] = u_init[ub + N + k];
        }
        let cs = eval_s_of_us(false, false);
        let cd = eval_d_of_ud(false, false);
        sc[st + 0u] = params.lambda_init;
        sc[st + 1u] = cs;
        sc[st + 2u] = 0.0;
        sc[st + 3u] = params.lambda_init;
        sc[st + 4u] = cd;
        sc[st + 5u] = 0.0;
        sc[st + 6u] = 0.0;
        sc[st + 7u] = cs + cd;
        sc[st + 8u] = 1.0;
        return;
    }
    if (sc[st + 8u] == 0.0) {
        return;
    }
    var st_s = vec3<f32>(sc[st + 0u], sc[st + 1u], sc[st + 2u]);
    var st_d = vec3<f32>(sc[st + 3u], sc[st + 4u], sc[st + 5u]);
    if (params.phase == 1u) {
        if (st_s.z != 0.0 && st_d.z != 0.0) {
            return;
        }
        sc[st + 6u] += 1.0;
        if (st_s.z == 0.0) {
            st_s = gn_step(true, st_s);
            sc[st + 0u] = st_s.x;
            sc[st + 1u] = st_s.y;
            sc[st + 2u] = st_s.z;
        }
        if (st_d.z == 0.0) {
            st_d = gn_step(false, st_d);
            sc[st + 3u] = st_d.x;
            sc[st + 4u] = st_d.y;
            sc[st + 5u] = st_d.z;
        }
        return;
    }
    var out: GnSummary;
    for (var k = 0u; k < N; k++) {
        u_out[ub + k] = sc[hb + O_US + k];
        u_out[ub + N + k] = sc[hb + O_UD + k];
    }
    for (var i = 0u; i < N_BLOCKS; i++) { costs[i] = 0.0; }
    _ = eval_s_of_us(false, true);
    _ = eval_d_of_ud(false, true);
    out.costs = costs;
    out.initial_cost = sc[st + 7u];
    out.iterations = u32(sc[st + 6u]);
    out.termination = select(1u, 0u, st_s.z != 0.0 && st_d.z != 0.0);
    summary[b] = out;
}
