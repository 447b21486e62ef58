//! The stage-2 optimisation problem: variables, residual blocks and their closed-form
//! Jacobians (DESIGN.md "Stage 2 math"). This module is the readable f64 reference used by the
//! tests (finite differences, normal equations); the fast f32 solver that mirrors the WGSL is
//! [`crate::refine::cpu::gauss_newton`].
//!
//! # Variables
//! u = (ṡ_0..ṡ_49, ḋ_0..ḋ_49), dt = 0.1 s. Rollout s_k = s_0 + dt·Σ_{i≤k} ṡ_i, d_k likewise.
//! s̈_k = (ṡ_k − ṡ_{k−1})/dt with ṡ_{−1} = v_0; s⃛_k = (s̈_k − s̈_{k−1})/dt with s̈_{−1} = a_0;
//! d̈_k = (ḋ_k − ḋ_{k−1})/dt with ḋ_{−1} = ḋ_0. The cost is ½·Σ r².
//!
//! # Residual blocks (50 rows each, weight w multiplies the residual)
//! | block | r_k | depends on |
//! |---|---|---|
//! | progress | w_p·(ṡ_k − v_limit) | ṡ_k |
//! | accel | w_a·s̈_k | ṡ_k, ṡ_{k−1} |
//! | jerk | w_j·s⃛_k | ṡ_k, ṡ_{k−1}, ṡ_{k−2} |
//! | lat_accel | w_la·d̈_k | ḋ_k, ḋ_{k−1} |
//! | route | w_r·d_k | ḋ_0..ḋ_k |
//! | red_light | w_rl·max(0, s_k + ℓ_front − (s_red − m_rl)), active when a red light is at or ahead of the front at t = 0 | ṡ_0..ṡ_k |
//! | safety | w_sf·c_safe(t_k, max(s_k, s_0) + ℓ_front + m_safe) | ṡ_0..ṡ_k |
//! | imitation_s | w_is·(s_k − ŝ_k) | ṡ_0..ṡ_k |
//! | imitation_d | w_id·(d_k − d̂_k) | ḋ_0..ḋ_k |
//! | reverse | w_rv·min(ṡ_k, 0) | ṡ_k |
//!
//! # Occupancy safety
//! Per frame f the occupancy kernel gives the masked column mass M_f(i) = C_f(i)·1(i ≥ i_safe_f)
//! and exclusive prefix sums P_f(n) = Σ_{i<n} M_f(i), Q_f(n) = Σ_{i<n} s_i·M_f(i) (n = 0..S).
//! With n(s) = clamp(⌈s/Δs⌉, 0, S), the number of stations strictly behind s,
//! c_f(s) = Σ_{i ≥ i_safe, s_i < s} (s − s_i)·C_f(i) = s·P_f(n(s)) − Q_f(n(s)), and
//! dc_f/ds = P_f(n(s)): O(1) per step. c_f is continuous and piecewise linear in s (a new term
//! enters at s = s_i with value 0). Step k is at t_k = (k+1)·dt; with τ = t_k/Δt_frame,
//! f_0 = min(⌊τ⌋, F − 2) and α = τ − f_0, c_safe(t_k, s) = (1−α)·c_{f_0}(s) + α·c_{f_0+1}(s).
//!
//! The station is clamped at the start, max(s_k, s_0): the ego cannot escape occupancy by
//! reversing, so occupancy already within the margin at t = 0 (a fully blocked corridor) holds
//! the ego still (the reverse block then keeps ṡ at 0) instead of pushing it backwards. The
//! slope is 0 behind the start.
//!
//! # Jacobian structure
//! Every residual depends on ṡ alone or on ḋ alone, so JᵀJ is block diagonal: two independent
//! 50 x 50 SPD systems, and the cost is the sum of an s-part and a d-part, each minimised with
//! its own damping. A residual of s_k with slope g_k = ∂r_k/∂s_k has ∂r_k/∂ṡ_i = g_k·dt for
//! i ≤ k, so its share of JᵀJ is dt²·Σ_{k ≥ max(i,j)} g_k² and of Jᵀr is dt·Σ_{k≥i} g_k·r_k:
//! suffix sums, without forming J. Progress and reverse are diagonal, accel/jerk/lat_accel banded.
//! The hinges (red light, safety, reverse) give piecewise-constant slopes (generalised Jacobian).

use crate::gpu::layout::{GnParams, GnProblem};
use crate::refine::{Block, N_BLOCKS, N_VARS};
use crate::shapes::N_STEPS;

/// Everything one problem's residuals read, besides the variables.
#[derive(Clone, Copy, Debug)]
pub struct ProblemView<'a> {
    /// Solver parameters.
    pub params: &'a GnParams,
    /// Ego state and cost scalars.
    pub problem: &'a GnProblem,
    /// (ŝ_k, d̂_k) of the network plan.
    pub targets: &'a [[f32; 2]; N_STEPS],
    /// (P, Q) per frame, `n_frames x (n_stations + 1)`.
    pub pq: &'a [[f32; 2]],
}

/// Occupancy frame and interpolation weight of plan step `k` (f32, mirrored in
/// `shaders/common.wgsl` `frame_weight`). Returns (f_0, α).
pub fn frame_weight(k: usize, dt: f32, frame_dt: f32, n_frames: u32) -> (usize, f32) {
    let tau = ((k + 1) as f32 * dt) / frame_dt;
    let f0 = (crate::refine::cpu::floor_f32(tau).max(0.0) as usize).min(n_frames as usize - 2);
    (f0, tau - f0 as f32)
}

/// Whether the red-light block applies: a red light whose stop line is at or ahead of the
/// ego front at t = 0. A line already under or behind the bumper cannot be stopped for; the
/// cost would only make the ego reverse.
pub fn red_light_active(q: &GnProblem) -> bool {
    q.has_red != 0 && q.s_red >= q.s0 + q.ego_front_m
}

/// c_f(s) and dc_f/ds from one frame's prefix sums (f64 reference).
pub fn safety_frame_f64(pq: &[[f32; 2]], s: f64, ds: f64) -> (f64, f64) {
    let n_max = pq.len() - 1;
    let n = (s / ds).ceil().clamp(0.0, n_max as f64) as usize;
    let p = f64::from(pq[n][0]);
    let q = f64::from(pq[n][1]);
    (s * p - q, p)
}

/// Residuals of every block at `u` (f64): `[block][k]`.
pub fn residuals(v: &ProblemView<'_>, u: &[f64; N_VARS]) -> [[f64; N_STEPS]; N_BLOCKS] {
    residuals_and_slopes(v, u).0
}

/// Residuals and, for the rollout-dependent blocks, g_k = ∂r_k/∂s_k (or ∂r_k/∂d_k).
fn residuals_and_slopes(
    v: &ProblemView<'_>,
    u: &[f64; N_VARS],
) -> ([[f64; N_STEPS]; N_BLOCKS], [[f64; N_STEPS]; N_BLOCKS]) {
    let p = v.params;
    let q = v.problem;
    let dt = f64::from(p.dt);
    let mut r = [[0.0; N_STEPS]; N_BLOCKS];
    let mut g = [[0.0; N_STEPS]; N_BLOCKS];
    let (mut s, mut d) = (f64::from(q.s0), f64::from(q.d0));
    let stride = p.n_stations as usize + 1;
    let front = f64::from(q.ego_front_m);
    let red = red_light_active(q);
    let s_stop = f64::from(q.s_red) - f64::from(p.red_light_margin_m);
    for k in 0..N_STEPS {
        let sd = u[k];
        let dd = u[N_STEPS + k];
        s += dt * sd;
        d += dt * dd;
        let sd1 = if k >= 1 { u[k - 1] } else { f64::from(q.v0) };
        let acc = (sd - sd1) / dt;
        let acc1 = if k >= 1 {
            let sd2 = if k >= 2 { u[k - 2] } else { f64::from(q.v0) };
            (sd1 - sd2) / dt
        } else {
            f64::from(q.a0)
        };
        let dd1 = if k >= 1 { u[N_STEPS + k - 1] } else { f64::from(q.dd0) };
        r[Block::Progress as usize][k] = f64::from(p.w_progress) * (sd - f64::from(q.v_limit));
        r[Block::Accel as usize][k] = f64::from(p.w_accel) * acc;
        r[Block::Jerk as usize][k] = f64::from(p.w_jerk) * (acc - acc1) / dt;
        r[Block::LatAccel as usize][k] = f64::from(p.w_lat_accel) * (dd - dd1) / dt;
        r[Block::Route as usize][k] = f64::from(p.w_route) * d;
        g[Block::Route as usize][k] = f64::from(p.w_route);
        let pen = s + front - s_stop;
        if red && pen > 0.0 {
            r[Block::RedLight as usize][k] = f64::from(p.w_red_light) * pen;
            g[Block::RedLight as usize][k] = f64::from(p.w_red_light);
        }
        let (f0, alpha) = frame_weight(k, p.dt, p.frame_dt, p.n_frames);
        let alpha = f64::from(alpha);
        let sf = s.max(f64::from(q.s0)) + front + f64::from(p.safety_offset_m);
        let ds = f64::from(p.station_spacing_m);
        let (c0, dc0) = safety_frame_f64(&v.pq[f0 * stride..(f0 + 1) * stride], sf, ds);
        let (c1, dc1) = safety_frame_f64(&v.pq[(f0 + 1) * stride..(f0 + 2) * stride], sf, ds);
        r[Block::Safety as usize][k] = f64::from(p.w_safety) * ((1.0 - alpha) * c0 + alpha * c1);
        g[Block::Safety as usize][k] = if s >= f64::from(q.s0) {
            f64::from(p.w_safety) * ((1.0 - alpha) * dc0 + alpha * dc1)
        } else {
            0.0
        };
        r[Block::ImitationS as usize][k] =
            f64::from(p.w_imitation_s) * (s - f64::from(v.targets[k][0]));
        g[Block::ImitationS as usize][k] = f64::from(p.w_imitation_s);
        r[Block::ImitationD as usize][k] =
            f64::from(p.w_imitation_d) * (d - f64::from(v.targets[k][1]));
        g[Block::ImitationD as usize][k] = f64::from(p.w_imitation_d);
        r[Block::Reverse as usize][k] = f64::from(p.w_reverse) * sd.min(0.0);
    }
    (r, g)
}

/// Closed-form Jacobian of every block at `u` (f64), row-major `[block][k][i]`, length
/// `N_BLOCKS * N_STEPS * N_VARS`.
pub fn jacobian(v: &ProblemView<'_>, u: &[f64; N_VARS]) -> Vec<f64> {
    let p = v.params;
    let dt = f64::from(p.dt);
    let (_, g) = residuals_and_slopes(v, u);
    let mut j = vec![0.0; N_BLOCKS * N_STEPS * N_VARS];
    let at = |b: Block, k: usize, i: usize| (b as usize * N_STEPS + k) * N_VARS + i;
    for k in 0..N_STEPS {
        j[at(Block::Progress, k, k)] = f64::from(p.w_progress);
        let a = f64::from(p.w_accel) / dt;
        j[at(Block::Accel, k, k)] = a;
        if k >= 1 {
            j[at(Block::Accel, k, k - 1)] = -a;
        }
        let c = f64::from(p.w_jerk) / (dt * dt);
        j[at(Block::Jerk, k, k)] = c;
        if k >= 1 {
            j[at(Block::Jerk, k, k - 1)] = -2.0 * c;
        }
        if k >= 2 {
            j[at(Block::Jerk, k, k - 2)] = c;
        }
        let la = f64::from(p.w_lat_accel) / dt;
        j[at(Block::LatAccel, k, N_STEPS + k)] = la;
        if k >= 1 {
            j[at(Block::LatAccel, k, N_STEPS + k - 1)] = -la;
        }
        for i in 0..=k {
            j[at(Block::Route, k, N_STEPS + i)] = g[Block::Route as usize][k] * dt;
            j[at(Block::RedLight, k, i)] = g[Block::RedLight as usize][k] * dt;
            j[at(Block::Safety, k, i)] = g[Block::Safety as usize][k] * dt;
            j[at(Block::ImitationS, k, i)] = g[Block::ImitationS as usize][k] * dt;
            j[at(Block::ImitationD, k, N_STEPS + i)] = g[Block::ImitationD as usize][k] * dt;
        }
        if u[k] < 0.0 {
            j[at(Block::Reverse, k, k)] = f64::from(p.w_reverse);
        }
    }
    j
}

/// ½‖r‖² per block (f64).
pub fn block_costs(v: &ProblemView<'_>, u: &[f64; N_VARS]) -> [f64; N_BLOCKS] {
    let r = residuals(v, u);
    let mut c = [0.0; N_BLOCKS];
    for (cb, rb) in c.iter_mut().zip(&r) {
        *cb = 0.5 * rb.iter().map(|x| x * x).sum::<f64>();
    }
    c
}

/// Dense JᵀJ (100 x 100, row-major) and Jᵀr from [`jacobian`] (f64): the reference for the
/// suffix-sum normal equations of the fast solver.
pub fn normal_equations(v: &ProblemView<'_>, u: &[f64; N_VARS]) -> (Vec<f64>, Vec<f64>) {
    let j = jacobian(v, u);
    let r = residuals(v, u);
    let mut h = vec![0.0; N_VARS * N_VARS];
    let mut b = vec![0.0; N_VARS];
    for blk in 0..N_BLOCKS {
        for k in 0..N_STEPS {
            let row = &j[(blk * N_STEPS + k) * N_VARS..(blk * N_STEPS + k + 1) * N_VARS];
            for a in 0..N_VARS {
                if row[a] == 0.0 {
                    continue;
                }
                b[a] += row[a] * r[blk][k];
                for c in 0..N_VARS {
                    h[a * N_VARS + c] += row[a] * row[c];
                }
            }
        }
    }
    (h, b)
}
