// gauss_newton: damped Gauss-Newton in positions (p = s_k, q = d_k), banded normal equations.
// Dispatch (ceil(B / WG_SIZE), 1, 1) once per phase: 0 init (the linear d-part's one solve and
// the s-part's start), 1 one damped s-iteration (dispatched max_iterations times), 2 finish.
// One invocation per problem; mirrors refine::cpu::gauss_newton (same loops, same operation
// order; see that module and refine::problem for the math). The solver state that survives
// between dispatches is a structure of arrays in `sc` (value v of problem b at v * B + b, so a
// warp's loads are coalesced); the band, gradient and trial live in private memory.

@group(0) @binding(0) var<uniform> params: GnParams;
@group(0) @binding(1) var<storage, read_write> problems: array<GnProblem>;
@group(0) @binding(2) var<storage, read_write> targets: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> pq: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read_write> next: array<u32>;
@group(0) @binding(5) var<storage, read_write> x_init: array<f32>;
@group(0) @binding(6) var<storage, read_write> x_out: array<f32>;
@group(0) @binding(7) var<storage, read_write> summary: array<GnSummary>;
// [2N] rows of the constant bands (s part, then d part): (H[i][i], H[i][i-1], H[i][i-2], H[i][i-3]).
@group(0) @binding(8) var<storage, read_write> hconst: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> sc: array<f32>;

const N: u32 = 50u;
// Slots of the state: p (N), q (N), then scalars. Keep in sync with GN_SLOTS in
// src/refine/gpu/gauss_newton.rs.
const S_P: u32 = 0u;
const S_Q: u32 = 50u;
const S_LAMBDA: u32 = 100u;
const S_COST: u32 = 101u;
const S_ACTIVE: u32 = 102u;
const S_TERM: u32 = 103u;
const S_ITER: u32 = 104u;
const S_INIT_COST: u32 = 105u;
const S_COST_D: u32 = 106u;

// Termination codes (refine::Termination::code).
const T_CONVERGED: u32 = 0u;
const T_MAX_ITERATIONS: u32 = 1u;
const T_NON_FINITE: u32 = 2u;
const T_STALLED: u32 = 3u;

var<private> prob: GnProblem;
var<private> tgt_base: u32;
var<private> tab_base: u32;
// The iterate being evaluated, its gradient and band, a factor, and the step.
var<private> ev: array<f32, 50>;
var<private> grad: array<f32, 50>;
var<private> band: array<vec4<f32>, 50>;
var<private> fac: array<vec4<f32>, 50>;
var<private> step: array<f32, 50>;
var<private> scosts: array<f32, 7>;
// The s-part's residuals per block and step, the slopes of red light and safety, and where
// the reverse block is active (eval_s).
var<private> res: array<array<f32, 50>, 7>;
var<private> slopes: array<array<f32, 50>, 2>;
var<private> backs: array<bool, 50>;
var<private> dcosts: array<f32, 3>;

fn slot(v: u32, b: u32) -> u32 {
    return v * params.n_problems + b;
}

fn frame_weight(k: u32) -> vec2<f32> {
    let tau = (f32(k + 1u) * params.dt) / params.frame_dt;
    let f0 = min(u32(max(floor(tau), 0.0)), params.n_frames - 2u);
    return vec2<f32>(f32(f0), tau - f32(f0));
}

// The plan step at frame f's time (t_k = f * frame_dt), -1 for frame 0 (now) and frames past
// the plan. Mirrors refine::problem::frame_step.
fn frame_step(f: u32) -> i32 {
    let k = i32(floor(f32(f) * params.frame_dt / params.dt + 0.5)) - 1;
    if (f == 0u || k < 0 || k >= i32(N)) {
        return -1;
    }
    return k;
}

// Mirrors `safety_offset` in src/refine/problem.rs: margin + slack + headway · max(v0, 0).
fn safety_offset() -> f32 {
    return params.safety_offset_m + params.safety_headway_s * max(prob.v0, 0.0);
}

fn red_light_active() -> bool {
    return prob.has_red != 0u && prob.s_red >= prob.s0 + prob.ego_front_m;
}

// clamp(ceil(s / ds), 0, S). Float -> u32 of NaN or out-of-range values is undefined in SPIR-V,
// so NaN goes to 0 first, as Rust's saturating `as` does in the twin.
fn stations_behind(s: f32) -> u32 {
    var x = ceil(s / params.station_spacing_m);
    if (!(x > 0.0)) { x = 0.0; }
    x = min(x, f32(params.n_stations));
    return u32(x);
}

// (c_f, dc_f/dx) of the frame whose tables start at `base`: front at x, the obstacle counted
// from station i0. Mirrors refine::cpu::gauss_newton::safety_frame.
fn safety_frame(base: u32, x: f32, i0: u32) -> vec2<f32> {
    let n = stations_behind(x);
    if (n <= i0) {
        return vec2<f32>(0.0, 0.0);
    }
    let a = pq[base + n];
    let b = pq[base + i0];
    let dp = a.x - b.x;
    return vec2<f32>(x * dp - (a.y - b.y), dp);
}

// (c, dc/ds) of the rear window of the frame whose tables start at `base`, the planned rear at
// b: confident mass within rear_margin_m behind it and before station `ahead` (where the
// obstacle ahead starts), penetration s_i - a, weighted. Mirrors
// refine::cpu::gauss_newton::rear_frame.
fn rear_frame(base: u32, b: f32, ahead: u32) -> vec2<f32> {
    if (params.rear_margin_m <= 0.0) {
        return vec2<f32>(0.0, 0.0);
    }
    let a = b - params.rear_margin_m;
    let i0 = next[base + stations_behind(a)];
    let n = min(stations_behind(b), ahead);
    if (n <= i0) {
        return vec2<f32>(0.0, 0.0);
    }
    let hi = pq[base + n];
    let lo = pq[base + i0];
    let dp = hi.x - lo.x;
    return params.rear_weight * vec2<f32>((hi.y - lo.y) - a * dp, -dp);
}

// Stencils on the variables k - 3..k, weights included (refine::cpu::gauss_newton::Stencils).
fn st_speed(w: f32) -> vec4<f32> {
    return vec4<f32>(0.0, 0.0, -w / params.dt, w / params.dt);
}
fn st_accel(w: f32) -> vec4<f32> {
    let c = w / (params.dt * params.dt);
    return vec4<f32>(0.0, c, -2.0 * c, c);
}
fn st_jerk() -> vec4<f32> {
    let c = params.w_jerk / (params.dt * params.dt * params.dt);
    return vec4<f32>(-c, 3.0 * c, -3.0 * c, c);
}

fn add_grad(k: u32, c: vec4<f32>, r: f32) {
    for (var m = 0u; m < 4u; m++) {
        if (k + m >= 3u && c[m] != 0.0) {
            grad[k + m - 3u] += c[m] * r;
        }
    }
}

fn add_row(k: u32, c: vec4<f32>) {
    for (var m1 = 0u; m1 < 4u; m1++) {
        if (k + m1 < 3u || c[m1] == 0.0) {
            continue;
        }
        let row = k + m1 - 3u;
        for (var m2 = 0u; m2 <= m1; m2++) {
            if (k + m2 >= 3u && c[m2] != 0.0) {
                band[row][m1 - m2] += c[m1] * c[m2];
            }
        }
    }
}

// The s-part at `ev`: ½Σr² per block into scosts, the total returned; with `lin`, Jᵀr into
// grad and JᵀJ into band, from the residuals after the loop (the transposed stencils).
// Mirrors refine::cpu::gauss_newton::eval_s, operation for operation.
fn eval_s(lin: bool) -> f32 {
    let dt = params.dt;
    let stride = params.n_stations + 1u;
    let red = red_light_active();
    let s_stop = prob.s_red - params.red_light_offset_m;
    // Where each frame's obstacle starts: the first confident station at or ahead of the
    // planned rear at the frame's own time, never past where the previous frame's started
    // (see refine::problem).
    var starts: array<u32, 8>;
    var prev = params.n_stations;
    for (var f = 0u; f < min(params.n_frames, 8u); f++) {
        let kf = frame_step(f);
        var sigma = prob.s0;
        if (kf >= 0) {
            sigma = max(ev[u32(kf)], prob.s0);
        }
        let first = min(stations_behind(sigma - prob.ego_rear_m), prev);
        prev = next[tab_base + f * stride + first];
        starts[f] = prev;
    }
    var prev_p = prob.s0;
    var prev_v = prob.v0;
    var prev_a = prob.a0;
    var c = array<f32, 7>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (var k = 0u; k < N; k++) {
        let s = ev[k];
        let sd = (s - prev_p) / dt;
        let acc = (sd - prev_v) / dt;
        let jerk = (acc - prev_a) / dt;
        let pen = s + prob.ego_front_m - s_stop;
        var r3 = 0.0;
        var g3 = 0.0;
        if (red && pen > 0.0) {
            r3 = params.w_red_light * pen;
            g3 = params.w_red_light;
        }
        let fw = frame_weight(k);
        let f0 = u32(fw.x);
        let alpha = fw.y;
        let sigma = max(s, prob.s0);
        let x = sigma + prob.ego_front_m + safety_offset();
        let rear = sigma - prob.ego_rear_m;
        let b0 = tab_base + f0 * stride;
        let b1 = tab_base + (f0 + 1u) * stride;
        let e0 = rear_frame(b0, rear, starts[f0]) + safety_frame(b0, x, starts[f0]);
        let e1 = rear_frame(b1, rear, starts[f0 + 1u]) + safety_frame(b1, x, starts[f0 + 1u]);
        var g4 = 0.0;
        if (s >= prob.s0) {
            g4 = params.w_safety * ((1.0 - alpha) * e0.y + alpha * e1.y);
        }
        backs[k] = sd < 0.0;
        var r6 = 0.0;
        if (backs[k]) {
            r6 = params.w_reverse * sd;
        }
        var rows = array<f32, 7>(
            params.w_progress * (sd - prob.v_limit),
            params.w_accel * acc,
            params.w_jerk * jerk,
            r3,
            params.w_safety * ((1.0 - alpha) * e0.x + alpha * e1.x),
            params.w_imitation_s * (s - targets[tgt_base + k].x),
            r6,
        );
        for (var i = 0u; i < 7u; i++) {
            c[i] += rows[i] * rows[i];
            res[i][k] = rows[i];
        }
        slopes[0][k] = g3;
        slopes[1][k] = g4;
        prev_p = s;
        prev_v = sd;
        prev_a = acc;
    }
    if (lin) {
        let progress = st_speed(params.w_progress);
        let accel = st_accel(params.w_accel);
        let jerk_st = st_jerk();
        let reverse = st_speed(params.w_reverse);
        let w_is = params.w_imitation_s;
        for (var i = 0u; i < N; i++) {
            band[i] = hconst[i];
        }
        for (var i = 0u; i < N; i++) {
            var gi = slopes[0][i] * res[3][i] + slopes[1][i] * res[4][i] + w_is * res[5][i];
            // Residual k touches p_i through stencil coefficient k - i from the end.
            for (var k = i; k < min(N, i + 4u); k++) {
                let m = 3u - (k - i);
                gi += progress[m] * res[0][k] + accel[m] * res[1][k] + jerk_st[m] * res[2][k];
                if (backs[k]) {
                    gi += reverse[m] * res[6][k];
                }
            }
            grad[i] = gi;
            band[i][0] += slopes[0][i] * slopes[0][i] + slopes[1][i] * slopes[1][i] + w_is * w_is;
        }
        for (var k = 0u; k < N; k++) {
            if (backs[k]) {
                add_row(k, reverse);
            }
        }
    }
    var total = 0.0;
    for (var i = 0u; i < 7u; i++) {
        scosts[i] = 0.5 * c[i];
        total += scosts[i];
    }
    return total;
}

// The d-part at `ev`: ½Σr² per block into dcosts, the total returned; with `lin`, Jᵀr into
// grad. Mirrors refine::cpu::gauss_newton::eval_d.
fn eval_d(lin: bool) -> f32 {
    let dt = params.dt;
    let lat = st_accel(params.w_lat_accel);
    var prev_q = prob.d0;
    var prev_v = prob.dd0;
    var c = array<f32, 3>(0.0, 0.0, 0.0);
    if (lin) {
        for (var k = 0u; k < N; k++) {
            grad[k] = 0.0;
        }
    }
    for (var k = 0u; k < N; k++) {
        let d = ev[k];
        let dd = (d - prev_q) / dt;
        let r0 = params.w_lat_accel * (dd - prev_v) / dt;
        let r1 = params.w_route * d;
        let r2 = params.w_imitation_d * (d - targets[tgt_base + k].y);
        c[0] += r0 * r0;
        c[1] += r1 * r1;
        c[2] += r2 * r2;
        if (lin) {
            add_grad(k, lat, r0);
            grad[k] += params.w_route * r1 + params.w_imitation_d * r2;
        }
        prev_q = d;
        prev_v = dd;
    }
    var total = 0.0;
    for (var i = 0u; i < 3u; i++) {
        dcosts[i] = 0.5 * c[i];
        total += dcosts[i];
    }
    return total;
}

// Banded Cholesky of fac in place; false if a pivot is not positive and finite.
// Mirrors refine::cpu::gauss_newton::band_cholesky.
fn band_cholesky() -> bool {
    for (var i = 0u; i < N; i++) {
        for (var o = 0u; o < min(4u, i + 1u); o++) {
            let off = min(3u, i) - o;
            let j = i - off;
            var sum = fac[i][off];
            var c = 0u;
            if (i >= 3u) { c = i - 3u; }
            for (; c < j; c++) {
                sum -= fac[i][i - c] * fac[j][j - c];
            }
            if (off == 0u) {
                if (!(sum > 0.0) || is_nonfinite(sum)) {
                    return false;
                }
                fac[i][0] = sqrt(sum);
            } else {
                fac[i][off] = sum / fac[j][0];
            }
        }
    }
    return true;
}

// Solves fac·facᵀ·x = step in place. Mirrors refine::cpu::gauss_newton::band_solve.
fn band_solve() {
    for (var i = 0u; i < N; i++) {
        var s = step[i];
        for (var off = 1u; off < min(4u, i + 1u); off++) {
            s -= fac[i][off] * step[i - off];
        }
        step[i] = s / fac[i][0];
    }
    for (var k = 0u; k < N; k++) {
        let i = N - 1u - k;
        var s = step[i];
        for (var off = 1u; off < min(4u, N - i); off++) {
            s -= fac[i + off][off] * step[i + off];
        }
        step[i] = s / fac[i][0];
    }
}

fn inputs_finite(b: u32) -> bool {
    var sc_in = array<f32, 9>(prob.s0, prob.d0, prob.v0, prob.a0, prob.dd0, prob.v_limit,
        prob.s_red, prob.ego_front_m, prob.ego_rear_m);
    for (var i = 0u; i < 9u; i++) {
        if (is_nonfinite(sc_in[i])) { return false; }
    }
    for (var i = 0u; i < 2u * N; i++) {
        if (is_nonfinite(x_init[b * 2u * N + i])) { return false; }
    }
    for (var k = 0u; k < N; k++) {
        let t = targets[tgt_base + k];
        if (is_nonfinite(t.x) || is_nonfinite(t.y)) { return false; }
    }
    return true;
}

fn init(b: u32) {
    for (var i = 0u; i < N; i++) {
        sc[slot(S_P + i, b)] = x_init[b * 2u * N + i];
        sc[slot(S_Q + i, b)] = x_init[b * 2u * N + N + i];
    }
    sc[slot(S_ITER, b)] = 0.0;
    sc[slot(S_INIT_COST, b)] = 0.0;
    if (prob.status != 0u || !inputs_finite(b)) {
        sc[slot(S_ACTIVE, b)] = 0.0;
        var code = T_NON_FINITE;
        if (prob.status != 0u) { code = prob.status; }
        sc[slot(S_TERM, b)] = f32(code);
        return;
    }
    // d-part: linear least squares, one Newton step from the network plan.
    for (var k = 0u; k < N; k++) {
        ev[k] = x_init[b * 2u * N + N + k];
    }
    let cost_d0 = eval_d(true);
    for (var k = 0u; k < N; k++) {
        fac[k] = hconst[N + k];
        fac[k][0] += 1e-6;
        step[k] = grad[k];
    }
    if (band_cholesky()) {
        band_solve();
        var q0 = array<f32, 50>();
        for (var k = 0u; k < N; k++) {
            q0[k] = ev[k];
            ev[k] = ev[k] - step[k];
        }
        if (eval_d(false) <= cost_d0) {
            for (var k = 0u; k < N; k++) {
                sc[slot(S_Q + k, b)] = ev[k];
            }
        } else {
            for (var k = 0u; k < N; k++) {
                ev[k] = q0[k];
            }
        }
    }
    // s-part start.
    for (var k = 0u; k < N; k++) {
        ev[k] = x_init[b * 2u * N + k];
    }
    let cost = eval_s(false);
    sc[slot(S_COST, b)] = cost;
    sc[slot(S_COST_D, b)] = cost_d0;
    sc[slot(S_INIT_COST, b)] = cost + cost_d0;
    sc[slot(S_LAMBDA, b)] = params.lambda_init;
    sc[slot(S_ACTIVE, b)] = 1.0;
    sc[slot(S_TERM, b)] = f32(T_MAX_ITERATIONS);
}

fn stop(b: u32, code: u32) {
    sc[slot(S_ACTIVE, b)] = 0.0;
    sc[slot(S_TERM, b)] = f32(code);
}

fn iterate(b: u32) {
    if (sc[slot(S_ACTIVE, b)] == 0.0) {
        return;
    }
    sc[slot(S_ITER, b)] = sc[slot(S_ITER, b)] + 1.0;
    let cost = sc[slot(S_COST, b)];
    var lambda = sc[slot(S_LAMBDA, b)];
    for (var k = 0u; k < N; k++) {
        ev[k] = sc[slot(S_P + k, b)];
    }
    eval_s(true);
    var gmax = 0.0;
    for (var k = 0u; k < N; k++) {
        gmax = max(gmax, abs(grad[k]));
    }
    if (gmax < params.grad_tol) {
        stop(b, T_CONVERGED);
        return;
    }
    for (var k = 0u; k < N; k++) {
        fac[k] = band[k];
        fac[k][0] = fac[k][0] * (1.0 + lambda) + 1e-6;
        step[k] = grad[k];
    }
    var accepted = false;
    if (band_cholesky()) {
        band_solve();
        // The step's predicted decrease (refine::cpu::gauss_newton::solve).
        var pred = 0.0;
        for (var k = 0u; k < N; k++) {
            pred += grad[k] * step[k] + (lambda * band[k][0] + 1e-6) * step[k] * step[k];
        }
        pred *= 0.5;
        if (!is_nonfinite(pred) && pred <= params.cost_tol_rel * cost + params.cost_tol_abs) {
            sc[slot(S_LAMBDA, b)] = lambda;
            stop(b, T_CONVERGED);
            return;
        }
        for (var k = 0u; k < N; k++) {
            ev[k] = ev[k] - step[k];
        }
        let tc = eval_s(false);
        // `<` is false for NaN, so a non-finite trial is a rejected step.
        if (tc < cost) {
            let decrease = cost - tc;
            for (var k = 0u; k < N; k++) {
                sc[slot(S_P + k, b)] = ev[k];
            }
            sc[slot(S_COST, b)] = tc;
            lambda = max(lambda * params.lambda_down, params.lambda_min);
            accepted = true;
            if (decrease <= params.cost_tol_rel * tc + params.cost_tol_abs) {
                sc[slot(S_LAMBDA, b)] = lambda;
                stop(b, T_CONVERGED);
                return;
            }
        }
    }
    if (!accepted) {
        lambda = lambda * params.lambda_up;
        if (lambda > params.lambda_max) {
            sc[slot(S_LAMBDA, b)] = lambda;
            stop(b, T_STALLED);
            return;
        }
    }
    sc[slot(S_LAMBDA, b)] = lambda;
}

fn finish(b: u32) {
    var out: GnSummary;
    for (var k = 0u; k < N; k++) {
        x_out[b * 2u * N + k] = sc[slot(S_P + k, b)];
        x_out[b * 2u * N + N + k] = sc[slot(S_Q + k, b)];
    }
    out.iterations = u32(sc[slot(S_ITER, b)]);
    out.termination = u32(sc[slot(S_TERM, b)]);
    out.initial_cost = sc[slot(S_INIT_COST, b)];
    if (out.termination == T_NON_FINITE || prob.status != 0u) {
        summary[b] = out;
        return;
    }
    for (var k = 0u; k < N; k++) {
        ev[k] = sc[slot(S_P + k, b)];
    }
    eval_s(false);
    for (var k = 0u; k < N; k++) {
        ev[k] = sc[slot(S_Q + k, b)];
    }
    eval_d(false);
    // Block order: progress, accel, jerk, lat_accel, route, red_light, safety, imitation_s,
    // imitation_d, reverse.
    out.costs[0] = scosts[0];
    out.costs[1] = scosts[1];
    out.costs[2] = scosts[2];
    out.costs[3] = dcosts[0];
    out.costs[4] = dcosts[1];
    out.costs[5] = scosts[3];
    out.costs[6] = scosts[4];
    out.costs[7] = scosts[5];
    out.costs[8] = dcosts[2];
    out.costs[9] = scosts[6];
    summary[b] = out;
}

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let b = gid.x;
    if (b >= params.n_problems) {
        return;
    }
    prob = problems[b];
    tgt_base = b * N;
    tab_base = b * params.n_frames * (params.n_stations + 1u);
    if (params.phase == 0u) {
        init(b);
    } else if (params.phase == 1u) {
        iterate(b);
    } else {
        finish(b);
    }
}
