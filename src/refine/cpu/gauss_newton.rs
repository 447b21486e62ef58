//! CPU twin of `shaders/gauss_newton.wgsl`: the damped Gauss-Newton solver, one problem per
//! invocation, all iterations without leaving the kernel.
//!
//! The cost splits into an s-part (progress, accel, jerk, red light, safety, imitation_s,
//! reverse; variables ṡ) and a d-part (lat_accel, route, imitation_d; variables ḋ), so each
//! iteration solves two independent 50 x 50 systems, each with its own Marquardt damping and
//! convergence flag: the d-part is linear and converges in a couple of steps, after which only
//! the s-part costs anything. JᵀJ is assembled from suffix sums (see [`crate::refine::problem`])
//! and factored by a right-looking Cholesky whose inner loop is contiguous (it vectorises here and
//! is the same operation order as the WGSL). A step is accepted only if its subsystem's cost
//! falls, so the last accepted iterate is the best one.
//!
//! # Shapes
//! `problems: [B]`, `targets: [B][50]` (ŝ, d̂), `u_init` and `u_out: [B][100]`,
//! `pq: [B][F][S+1]`, `flags: [B][F]`, `summary: [B]`.

use crate::gpu::layout::{GnParams, GnProblem, GnSummary};
use crate::refine::cpu::ceil_f32;
use crate::refine::problem::{ProblemView, frame_weight, red_light_active};
use crate::refine::{Block, N_BLOCKS, N_VARS, Termination};
use crate::shapes::N_STEPS;

const N: usize = N_STEPS;

/// Runs `gauss_newton` for `params.n_problems` problems (the kernel's invocations).
#[allow(clippy::too_many_arguments, reason = "mirrors the kernel's bindings")]
pub fn gauss_newton(
    params: &GnParams,
    problems: &[GnProblem],
    targets: &[[f32; 2]],
    u_init: &[f32],
    pq: &[[f32; 2]],
    flags: &[u32],
    u_out: &mut [f32],
    summary: &mut [GnSummary],
) {
    let f_n = params.n_frames as usize;
    let stride = f_n * (params.n_stations as usize + 1);
    for b in 0..params.n_problems as usize {
        let t: &[[f32; 2]; N] =
            targets[b * N..(b + 1) * N].try_into().expect("targets has B*50 rows");
        let u0: &[f32; N_VARS] =
            u_init[b * N_VARS..(b + 1) * N_VARS].try_into().expect("u_init has B*100");
        let view = ProblemView {
            params,
            problem: &problems[b],
            targets: t,
            pq: &pq[b * stride..(b + 1) * stride],
        };
        let out: &mut [f32; N_VARS] =
            (&mut u_out[b * N_VARS..(b + 1) * N_VARS]).try_into().expect("u_out has B*100");
        summary[b] = solve(&view, &flags[b * f_n..(b + 1) * f_n], u0, out);
    }
}

/// Scratch of one subsystem solve (kept off the stack frame of the hot loop).
struct Scratch {
    h: [f32; N * N],
    b: [f32; N],
    col: [f32; N],
    x: [f32; N],
    trial: [f32; N],
}

impl Scratch {
    fn new() -> Box<Self> {
        Box::new(Scratch {
            h: [0.0; N * N],
            b: [0.0; N],
            col: [0.0; N],
            x: [0.0; N],
            trial: [0.0; N],
        })
    }
}

/// Damping state of one subsystem.
#[derive(Clone, Copy)]
struct Sub {
    lambda: f32,
    cost: f32,
    done: bool,
}

/// Solves one problem; writes the final variables to `out`.
pub fn solve(
    v: &ProblemView<'_>,
    flags: &[u32],
    u_init: &[f32; N_VARS],
    out: &mut [f32; N_VARS],
) -> GnSummary {
    let p = v.params;
    let q = v.problem;
    out.copy_from_slice(u_init);
    let mut summary = GnSummary::default();
    let scalars = [q.s0, q.d0, q.v0, q.a0, q.dd0, q.v_limit, q.s_red, q.ego_front_m];
    let finite = scalars.iter().all(|x| x.is_finite())
        && u_init.iter().all(|x| x.is_finite())
        && v.targets.iter().all(|t| t[0].is_finite() && t[1].is_finite())
        && flags.iter().all(|&f| f == 0);
    if q.status != 0 || !finite {
        summary.termination =
            if q.status != 0 { q.status } else { Termination::NonFiniteInput.code() };
        return summary;
    }
    let mut us = [0.0f32; N];
    let mut ud = [0.0f32; N];
    us.copy_from_slice(&u_init[..N]);
    ud.copy_from_slice(&u_init[N..]);
    let mut costs = [0.0f32; N_BLOCKS];
    let cs = eval_s(v, &us, &mut costs, None);
    let cd = eval_d(v, &ud, &mut costs, None);
    summary.initial_cost = cs + cd;
    let mut sub_s = Sub { lambda: p.lambda_init, cost: cs, done: false };
    let mut sub_d = Sub { lambda: p.lambda_init, cost: cd, done: false };
    let mut sc = Scratch::new();
    let mut iterations = 0;
    for _ in 0..p.max_iterations {
        if sub_s.done && sub_d.done {
            break;
        }
        iterations += 1;
        if !sub_s.done {
            step(v, &mut us, &mut sub_s, &mut sc, true);
        }
        if !sub_d.done {
            step(v, &mut ud, &mut sub_d, &mut sc, false);
        }
    }
    out[..N].copy_from_slice(&us);
    out[N..].copy_from_slice(&ud);
    let mut costs = [0.0f32; N_BLOCKS];
    eval_s(v, &us, &mut costs, None);
    eval_d(v, &ud, &mut costs, None);
    summary.costs = costs;
    summary.iterations = iterations;
    summary.termination =
        if sub_s.done && sub_d.done { Termination::Converged } else { Termination::MaxIterations }
            .code();
    summary
}

/// One damped Gauss-Newton step of the s (`is_s`) or d subsystem.
fn step(v: &ProblemView<'_>, u: &mut [f32; N], sub: &mut Sub, sc: &mut Scratch, is_s: bool) {
    let p = v.params;
    let mut scratch_costs = [0.0f32; N_BLOCKS];
    if is_s {
        linearize_s(v, u, &mut sc.h, &mut sc.b);
    } else {
        linearize_d(v, u, &mut sc.h, &mut sc.b);
    }
    let gmax = sc.b.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    if gmax < p.grad_tol {
        sub.done = true;
        return;
    }
    let ok = damped_solve(&mut sc.h, &sc.b, sub.lambda, &mut sc.col, &mut sc.x);
    let mut new_cost = f32::INFINITY;
    if ok {
        for ((t, ui), xi) in sc.trial.iter_mut().zip(u.iter()).zip(&sc.x) {
            *t = ui - xi;
        }
        new_cost = if is_s {
            eval_s(v, &sc.trial, &mut scratch_costs, None)
        } else {
            eval_d(v, &sc.trial, &mut scratch_costs, None)
        };
    }
    // `new_cost < cost` is false for NaN, so a non-finite trial is a rejected step.
    if new_cost < sub.cost {
        let decrease = sub.cost - new_cost;
        u.copy_from_slice(&sc.trial);
        sub.cost = new_cost;
        sub.lambda = (sub.lambda * p.lambda_down).max(p.lambda_min);
        if decrease <= p.cost_tol_rel * new_cost + p.cost_tol_abs {
            sub.done = true;
        }
    } else {
        sub.lambda *= p.lambda_up;
        if sub.lambda > p.lambda_max {
            sub.done = true;
        }
    }
}

/// Cholesky of (H with H_ii·(1+λ) + 1e-6) in the lower triangle of `h` (destroyed), then
/// x = A⁻¹ b. Returns false if a pivot is not positive and finite.
fn damped_solve(
    h: &mut [f32; N * N],
    b: &[f32; N],
    lambda: f32,
    col: &mut [f32; N],
    x: &mut [f32; N],
) -> bool {
    for i in 0..N {
        h[i * N + i] = h[i * N + i] * (1.0 + lambda) + 1e-6;
    }
    for k in 0..N {
        let d = h[k * N + k];
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let l = d.sqrt();
        h[k * N + k] = l;
        for i in k + 1..N {
            let v = h[i * N + k] / l;
            h[i * N + k] = v;
            col[i] = v;
        }
        for i in k + 1..N {
            let lik = col[i];
            let row = &mut h[i * N + k + 1..i * N + i + 1];
            for (a, c) in row.iter_mut().zip(&col[k + 1..=i]) {
                *a -= lik * c;
            }
        }
    }
    // L y = b, then Lᵀ x = y.
    for i in 0..N {
        let mut s = b[i];
        for j in 0..i {
            s -= h[i * N + j] * x[j];
        }
        x[i] = s / h[i * N + i];
    }
    for i in (0..N).rev() {
        let mut s = x[i];
        for j in i + 1..N {
            s -= h[j * N + i] * x[j];
        }
        x[i] = s / h[i * N + i];
    }
    true
}

/// Per-step linearisation terms of one subsystem: suffix slopes G_k = Σ g², GR_k = Σ g·r,
/// diagonal terms (D_k, Db_k), and the banded residuals' values.
pub(crate) struct Lin {
    g2: [f32; N],
    gr: [f32; N],
    diag: [f32; N],
    diag_b: [f32; N],
    band1: [f32; N],
    band2: [f32; N],
}

impl Lin {
    fn new() -> Self {
        Lin {
            g2: [0.0; N],
            gr: [0.0; N],
            diag: [0.0; N],
            diag_b: [0.0; N],
            band1: [0.0; N],
            band2: [0.0; N],
        }
    }
}

/// s-part residuals at `us`: adds ½r² per block to `costs`, returns their sum, and fills `lin`.
pub(crate) fn eval_s(
    v: &ProblemView<'_>,
    us: &[f32; N],
    costs: &mut [f32; N_BLOCKS],
    mut lin: Option<&mut Lin>,
) -> f32 {
    let p = v.params;
    let q = v.problem;
    let dt = p.dt;
    let stride = p.n_stations as usize + 1;
    let red = red_light_active(q);
    let s_stop = q.s_red - p.red_light_margin_m;
    let mut s = q.s0;
    let mut c = [0.0f32; N_BLOCKS];
    for k in 0..N {
        let sd = us[k];
        s += dt * sd;
        let sd1 = if k >= 1 { us[k - 1] } else { q.v0 };
        let acc = (sd - sd1) / dt;
        let acc1 = if k >= 1 { (sd1 - if k >= 2 { us[k - 2] } else { q.v0 }) / dt } else { q.a0 };
        let r0 = p.w_progress * (sd - q.v_limit);
        let r1 = p.w_accel * acc;
        let r2 = p.w_jerk * (acc - acc1) / dt;
        let pen = s + q.ego_front_m - s_stop;
        let (r5, g5) =
            if red && pen > 0.0 { (p.w_red_light * pen, p.w_red_light) } else { (0.0, 0.0) };
        let (f0, alpha) = frame_weight(k, dt, p.frame_dt, p.n_frames);
        let sf = s.max(q.s0) + q.ego_front_m + p.safety_offset_m;
        let (c0, dc0) = safety_frame(v.pq, f0 * stride, stride, sf, p.station_spacing_m);
        let (c1, dc1) = safety_frame(v.pq, (f0 + 1) * stride, stride, sf, p.station_spacing_m);
        let r6 = p.w_safety * ((1.0 - alpha) * c0 + alpha * c1);
        let g6 = if s >= q.s0 { p.w_safety * ((1.0 - alpha) * dc0 + alpha * dc1) } else { 0.0 };
        let r7 = p.w_imitation_s * (s - v.targets[k][0]);
        let g7 = p.w_imitation_s;
        let (r9, g9) = if sd < 0.0 { (p.w_reverse * sd, p.w_reverse) } else { (0.0, 0.0) };
        c[Block::Progress as usize] += r0 * r0;
        c[Block::Accel as usize] += r1 * r1;
        c[Block::Jerk as usize] += r2 * r2;
        c[Block::RedLight as usize] += r5 * r5;
        c[Block::Safety as usize] += r6 * r6;
        c[Block::ImitationS as usize] += r7 * r7;
        c[Block::Reverse as usize] += r9 * r9;
        if let Some(l) = lin.as_deref_mut() {
            l.g2[k] = g5 * g5 + g6 * g6 + g7 * g7;
            l.gr[k] = g5 * r5 + g6 * r6 + g7 * r7;
            l.diag[k] = p.w_progress * p.w_progress + g9 * g9;
            l.diag_b[k] = p.w_progress * r0 + g9 * r9;
            l.band1[k] = r1;
            l.band2[k] = r2;
        }
    }
    let mut total = 0.0;
    for blk in Block::S_PART {
        let i = blk as usize;
        costs[i] += 0.5 * c[i];
        total += 0.5 * c[i];
    }
    total
}

/// d-part residuals at `ud`; see [`eval_s`].
pub(crate) fn eval_d(
    v: &ProblemView<'_>,
    ud: &[f32; N],
    costs: &mut [f32; N_BLOCKS],
    mut lin: Option<&mut Lin>,
) -> f32 {
    let p = v.params;
    let q = v.problem;
    let dt = p.dt;
    let mut d = q.d0;
    let mut c = [0.0f32; N_BLOCKS];
    for k in 0..N {
        let dd = ud[k];
        d += dt * dd;
        let dd1 = if k >= 1 { ud[k - 1] } else { q.dd0 };
        let r3 = p.w_lat_accel * (dd - dd1) / dt;
        let r4 = p.w_route * d;
        let r8 = p.w_imitation_d * (d - v.targets[k][1]);
        c[Block::LatAccel as usize] += r3 * r3;
        c[Block::Route as usize] += r4 * r4;
        c[Block::ImitationD as usize] += r8 * r8;
        if let Some(l) = lin.as_deref_mut() {
            l.g2[k] = p.w_route * p.w_route + p.w_imitation_d * p.w_imitation_d;
            l.gr[k] = p.w_route * r4 + p.w_imitation_d * r8;
            l.diag[k] = 0.0;
            l.diag_b[k] = 0.0;
            l.band1[k] = r3;
            l.band2[k] = 0.0;
        }
    }
    let mut total = 0.0;
    for blk in Block::D_PART {
        let i = blk as usize;
        costs[i] += 0.5 * c[i];
        total += 0.5 * c[i];
    }
    total
}

/// ½‖r‖² per block at `u` (f32, the solver's own arithmetic).
pub fn block_costs(v: &ProblemView<'_>, u: &[f32; N_VARS]) -> [f32; N_BLOCKS] {
    let mut costs = [0.0f32; N_BLOCKS];
    let us: &[f32; N] = u[..N].try_into().expect("N_VARS = 2N");
    let ud: &[f32; N] = u[N..].try_into().expect("N_VARS = 2N");
    eval_s(v, us, &mut costs, None);
    eval_d(v, ud, &mut costs, None);
    costs
}

/// c_f(s) and its slope from the prefix sums of one frame starting at `base` (f32; mirrors
/// `safety_frame` in `shaders/gauss_newton.wgsl`).
#[inline]
pub fn safety_frame(pq: &[[f32; 2]], base: usize, stride: usize, s: f32, ds: f32) -> (f32, f32) {
    let n = ceil_f32(s / ds).clamp(0.0, (stride - 1) as f32) as usize;
    let e = pq[base + n];
    (s * e[0] - e[1], e[0])
}

/// Normal equations of the s-part at `us`: lower triangle of JᵀJ (row-major 50 x 50) and Jᵀr.
pub fn linearize_s(v: &ProblemView<'_>, us: &[f32; N], h: &mut [f32; N * N], b: &mut [f32; N]) {
    let mut lin = Lin::new();
    let mut costs = [0.0; N_BLOCKS];
    eval_s(v, us, &mut costs, Some(&mut lin));
    let dt = v.params.dt;
    let a = v.params.w_accel / dt;
    let c = v.params.w_jerk / (dt * dt);
    assemble(&lin, dt, h, b);
    for k in 0..N {
        add_band(h, b, k, &[(0, a), (1, -a)], lin.band1[k]);
        add_band(h, b, k, &[(0, c), (1, -2.0 * c), (2, c)], lin.band2[k]);
    }
}

/// Normal equations of the d-part at `ud`; see [`linearize_s`].
pub fn linearize_d(v: &ProblemView<'_>, ud: &[f32; N], h: &mut [f32; N * N], b: &mut [f32; N]) {
    let mut lin = Lin::new();
    let mut costs = [0.0; N_BLOCKS];
    eval_d(v, ud, &mut costs, Some(&mut lin));
    let dt = v.params.dt;
    let la = v.params.w_lat_accel / dt;
    assemble(&lin, dt, h, b);
    for k in 0..N {
        add_band(h, b, k, &[(0, la), (1, -la)], lin.band1[k]);
    }
}

/// Suffix-sum and diagonal part: H_ij = dt²·Σ_{k≥i} G_k for j ≤ i, b_i = dt·Σ_{k≥i} GR_k.
fn assemble(lin: &Lin, dt: f32, h: &mut [f32; N * N], b: &mut [f32; N]) {
    let (mut sg, mut sr) = (0.0f32, 0.0f32);
    for i in (0..N).rev() {
        sg += lin.g2[i];
        sr += lin.gr[i];
        let hv = dt * dt * sg;
        h[i * N..i * N + i + 1].fill(hv);
        h[i * N + i] += lin.diag[i];
        b[i] = dt * sr + lin.diag_b[i];
    }
}

/// Adds one banded residual row k (coefficients on variables k − lag) to the lower triangle.
#[inline]
fn add_band(h: &mut [f32; N * N], b: &mut [f32; N], k: usize, coefs: &[(usize, f32)], r: f32) {
    for &(lp, cp) in coefs {
        if lp > k {
            continue;
        }
        let pcol = k - lp;
        b[pcol] += cp * r;
        for &(lq, cq) in coefs {
            // Lower triangle only: row pcol ≥ column qcol, i.e. lq ≥ lp.
            if lq > k || lq < lp {
                continue;
            }
            h[pcol * N + (k - lq)] += cp * cq;
        }
    }
}
