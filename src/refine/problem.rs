//! The stage-2 optimisation problem: variables, residual blocks and their closed-form
//! Jacobians (DESIGN.md "Stage 2 math"). This module is the readable f64 reference used by the
//! tests (finite differences, dense normal equations); the fast f32 solver that mirrors the
//! WGSL is [`crate::refine::cpu::gauss_newton`].
//!
//! # Variables: positions
//! x = (p_0..p_49, q_0..q_49) with p_k = s_k and q_k = d_k, the Frenet position of the ego at
//! t_k = (k + 1)·dt, dt = 0.1 s. Speeds and their derivatives are differences:
//! ṡ_k = (p_k − p_{k−1})/dt with p_{−1} = s_0; s̈_k = (ṡ_k − ṡ_{k−1})/dt with ṡ_{−1} = v_0;
//! s⃛_k = (s̈_k − s̈_{k−1})/dt with s̈_{−1} = a_0; ḋ_k and d̈_k likewise from q, d_0 and ḋ_0.
//! The cost is ½·Σ r². In positions every residual touches at most four consecutive variables,
//! so JᵀJ is banded (half-bandwidth 3 for p, 2 for q) and each Gauss-Newton step is a banded
//! Cholesky solve, O(n) instead of the O(n³) of the speed variables (p = C·u with C the
//! cumulative sum is a linear change of variables, so the Gauss-Newton step is the same).
//!
//! # Residual blocks (50 rows each, weight w multiplies the residual)
//! | block | r_k | variables |
//! |---|---|---|
//! | progress | w_p·(ṡ_k − v_limit) | p_{k−1}, p_k |
//! | accel | w_a·s̈_k | p_{k−2}..p_k |
//! | jerk | w_j·s⃛_k | p_{k−3}..p_k |
//! | lat_accel | w_la·d̈_k | q_{k−2}..q_k |
//! | route | w_r·d_k | q_k |
//! | red_light | w_rl·max(0, s_k + ℓ_front − (s_red − m_rl)), active when a red light is at or ahead of the front at t = 0 | p_k |
//! | safety | w_sf·c_safe(t_k, s_k) | p_k |
//! | imitation_s | w_is·(s_k − ŝ_k) | p_k |
//! | imitation_d | w_id·(d_k − d̂_k) | q_k |
//! | reverse | w_rv·min(ṡ_k, 0) | p_{k−1}, p_k |
//!
//! The d-part (lat_accel, route, imitation_d) is linear in q: one solve gives its optimum.
//!
//! # Occupancy safety, ahead of the planned ego
//! Per frame f the occupancy kernel gives the column masses C_f(i) of the corridor, their
//! exclusive prefix sums P_f(n) = Σ_{i<n} C_f(i), Q_f(n) = Σ_{i<n} s_i·C_f(i), and the next
//! confident station N_f(n) = min{i ≥ n : C_f(i) > ε} (S if none), n = 0..S. With σ_k =
//! max(s_k, s_0) the planned position (the ego cannot escape occupancy by reversing):
//! - frame f counts from i₀(f) = N_f(min(n(σ(t_f) − ℓ_rear), i₀(f−1))), the first
//!   confident station at or ahead of the planned rear *at the frame's own time*
//!   t_f = f·Δt_frame (σ(t_0) = s_0; σ(t_f) = σ_{k_f} with t_{k_f} = t_f), but never past
//!   where the previous frame's obstacle started: a plan that drives through an obstacle
//!   (the network plan often does) has its rear beyond it at later frames and would
//!   otherwise stop seeing it. Re-evaluated at every iterate. Counted from the
//!   ego's *current* position instead (the paper's formula read literally), a follower
//!   entering the corridor behind the planned ego reads as an obstacle ahead: with logged
//!   (oracle) occupancy that collided in 31 % of held-out scenes against 4.4 % counted from
//!   the plan. And the rear at the frame's time, not at t_k: steps between frames blend two
//!   frames, and a follower 1 s later (frame f₀ + 1) is ahead of where the planned rear is
//!   at t_k, though behind it at t_{f₀+1};
//! - the front plus the margin at t_k, x_k = σ_k + ℓ_front + m_safe, is penalised past it:
//!   c_f = Σ_{i ≥ i₀, s_i < x} (x − s_i)·C_f(i) = x·(P_f(n(x)) − P_f(i₀)) − (Q_f(n(x)) − Q_f(i₀))
//!   when n(x) > i₀, else 0, with n(s) = clamp(⌈s/Δs⌉, 0, S) the stations strictly behind s;
//! - its slope is P_f(n(x)) − P_f(i₀) (i₀ is piecewise constant in the positions: a
//!   generalised Jacobian), 0 behind the start. Each Jacobian row is O(1) and touches s_k only.
//!
//! Frames are 1 Hz, steps 10 Hz: with τ = t_k/Δt_frame, f₀ = min(⌊τ⌋, F − 2) and α = τ − f₀,
//! c_safe = (1−α)·c_{f₀} + α·c_{f₀+1}.

use crate::refine::layout::{GnParams, GnProblem};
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
    /// N per frame, `n_frames x (n_stations + 1)`.
    pub next: &'a [u32],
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

/// How far past the ego front the safety cost starts counting, metres: margin plus slack plus
/// the time headway at the current speed (`RefinerConfig::safety_headway_s`; a reversing ego
/// counts no headway). A constant of the problem (mirrored in `shaders/gauss_newton.wgsl`).
pub fn safety_offset(p: &GnParams, q: &GnProblem) -> f32 {
    p.safety_offset_m + p.safety_headway_s * q.v0.max(0.0)
}

/// The plan step at frame `f`'s time (t_{k_f} = f·Δt_frame), or `None` for frame 0 (now, the
/// ego's current position) and frames past the plan (f32, mirrored in `shaders/common.wgsl`
/// `frame_step`).
pub fn frame_step(f: usize, dt: f32, frame_dt: f32) -> Option<usize> {
    let k = crate::refine::cpu::floor_f32(f as f32 * frame_dt / dt + 0.5) as isize - 1;
    (f > 0 && k >= 0 && (k as usize) < N_STEPS).then_some(k as usize)
}

/// Where each frame's obstacle starts (station index) at positions `x`: the first confident
/// station at or ahead of the planned rear at the frame's time, never past where the previous
/// frame's started (f64 reference).
pub fn frame_starts_f64(v: &ProblemView<'_>, x: &[f64; N_VARS]) -> Vec<usize> {
    let p = v.params;
    let q = v.problem;
    let s_n = p.n_stations as usize;
    let ds = f64::from(p.station_spacing_m);
    let mut prev = s_n;
    (0..p.n_frames as usize)
        .map(|f| {
            let sigma = frame_step(f, p.dt, p.frame_dt)
                .map_or(f64::from(q.s0), |k| x[k].max(f64::from(q.s0)));
            let from = stations_behind_f64(sigma - f64::from(q.ego_rear_m), ds, s_n).min(prev);
            prev = v.next[f * (s_n + 1) + from] as usize;
            prev
        })
        .collect()
}

/// Stations strictly behind arc length `s`: clamp(⌈s/Δs⌉, 0, S) (f64 reference).
fn stations_behind_f64(s: f64, ds: f64, n_stations: usize) -> usize {
    (s / ds).ceil().clamp(0.0, n_stations as f64) as usize
}

/// The rear window of one frame (f64 reference): with the planned rear at `b` and the window
/// `[a, b)`, `a = b − rear_margin_m`, the confident mass in it counted from the first confident
/// station at or after `a` (`next`) and before station `ahead` (where the obstacle ahead
/// starts, so no station counts in both windows), each station's penetration `s_i − a`:
/// (c, dc/ds), the slope negative (moving forward relieves it), unweighted. Zero when the
/// window is empty or off.
pub fn rear_frame_f64(
    pq: &[[f32; 2]],
    next: &[u32],
    b: f64,
    ahead: usize,
    margin: f64,
    ds: f64,
) -> (f64, f64) {
    if margin <= 0.0 {
        return (0.0, 0.0);
    }
    let s_n = pq.len() - 1;
    let a = b - margin;
    let i0 = next[stations_behind_f64(a, ds, s_n)] as usize;
    let n = stations_behind_f64(b, ds, s_n).min(ahead);
    if n <= i0 {
        return (0.0, 0.0);
    }
    let dp = f64::from(pq[n][0]) - f64::from(pq[i0][0]);
    let dq = f64::from(pq[n][1]) - f64::from(pq[i0][1]);
    (dq - a * dp, -dp)
}

/// c_f and dc_f/dx of one frame at front position `x`, the obstacle counted from station `i0`
/// (f64 reference).
pub fn safety_frame_f64(pq: &[[f32; 2]], i0: usize, x: f64, ds: f64) -> (f64, f64) {
    let n = stations_behind_f64(x, ds, pq.len() - 1);
    if n <= i0 {
        return (0.0, 0.0);
    }
    let dp = f64::from(pq[n][0]) - f64::from(pq[i0][0]);
    let dq = f64::from(pq[n][1]) - f64::from(pq[i0][1]);
    (x * dp - dq, dp)
}

/// Residuals of every block at `x` (f64): `[block][k]`.
pub fn residuals(v: &ProblemView<'_>, x: &[f64; N_VARS]) -> [[f64; N_STEPS]; N_BLOCKS] {
    residuals_and_slopes(v, x).0
}

/// Residuals and, for the one-variable blocks, g_k = ∂r_k/∂p_k (or ∂r_k/∂q_k).
fn residuals_and_slopes(
    v: &ProblemView<'_>,
    x: &[f64; N_VARS],
) -> ([[f64; N_STEPS]; N_BLOCKS], [[f64; N_STEPS]; N_BLOCKS]) {
    let p = v.params;
    let q = v.problem;
    let dt = f64::from(p.dt);
    let f = |v: f32| f64::from(v);
    let mut r = [[0.0; N_STEPS]; N_BLOCKS];
    let mut g = [[0.0; N_STEPS]; N_BLOCKS];
    let stride = p.n_stations as usize + 1;
    let front = f(q.ego_front_m);
    let red = red_light_active(q);
    let s_stop = f(q.s_red) - f(p.red_light_offset_m);
    let ds = f(p.station_spacing_m);
    let pos = |k: isize| if k < 0 { f(q.s0) } else { x[k as usize] };
    let lat = |k: isize| if k < 0 { f(q.d0) } else { x[N_STEPS + k as usize] };
    let speed = |k: isize| if k < 0 { f(q.v0) } else { (pos(k) - pos(k - 1)) / dt };
    let accel = |k: isize| if k < 0 { f(q.a0) } else { (speed(k) - speed(k - 1)) / dt };
    let lat_speed = |k: isize| if k < 0 { f(q.dd0) } else { (lat(k) - lat(k - 1)) / dt };
    let starts = frame_starts_f64(v, x);
    for k in 0..N_STEPS {
        let ki = k as isize;
        let s = pos(ki);
        let d = lat(ki);
        r[Block::Progress as usize][k] = f(p.w_progress) * (speed(ki) - f(q.v_limit));
        r[Block::Accel as usize][k] = f(p.w_accel) * accel(ki);
        r[Block::Jerk as usize][k] = f(p.w_jerk) * (accel(ki) - accel(ki - 1)) / dt;
        r[Block::LatAccel as usize][k] =
            f(p.w_lat_accel) * (lat_speed(ki) - lat_speed(ki - 1)) / dt;
        r[Block::Route as usize][k] = f(p.w_route) * d;
        g[Block::Route as usize][k] = f(p.w_route);
        let pen = s + front - s_stop;
        if red && pen > 0.0 {
            r[Block::RedLight as usize][k] = f(p.w_red_light) * pen;
            g[Block::RedLight as usize][k] = f(p.w_red_light);
        }
        let (f0, alpha) = frame_weight(k, p.dt, p.frame_dt, p.n_frames);
        let alpha = f64::from(alpha);
        let sigma = s.max(f(q.s0));
        let xf = sigma + front + f(safety_offset(p, q));
        let rear = sigma - f(q.ego_rear_m);
        let frame = |i: usize| {
            let rows = i * stride..(i + 1) * stride;
            let (pq, next) = (&v.pq[rows.clone()], &v.next[rows]);
            let (c, dc) = safety_frame_f64(pq, starts[i], xf, ds);
            let (cr, dcr) = rear_frame_f64(pq, next, rear, starts[i], f(p.rear_margin_m), ds);
            let w = f(p.rear_weight);
            (c + w * cr, dc + w * dcr)
        };
        let ((c0, dc0), (c1, dc1)) = (frame(f0), frame(f0 + 1));
        r[Block::Safety as usize][k] = f(p.w_safety) * ((1.0 - alpha) * c0 + alpha * c1);
        g[Block::Safety as usize][k] =
            if s >= f(q.s0) { f(p.w_safety) * ((1.0 - alpha) * dc0 + alpha * dc1) } else { 0.0 };
        r[Block::ImitationS as usize][k] = f(p.w_imitation_s) * (s - f(v.targets[k][0]));
        g[Block::ImitationS as usize][k] = f(p.w_imitation_s);
        r[Block::ImitationD as usize][k] = f(p.w_imitation_d) * (d - f(v.targets[k][1]));
        g[Block::ImitationD as usize][k] = f(p.w_imitation_d);
        r[Block::Reverse as usize][k] = f(p.w_reverse) * speed(ki).min(0.0);
    }
    (r, g)
}

/// Coefficients of the difference operators on the variables k − 3..=k (index 3 is k): the
/// rows of progress (ṡ), accel (s̈) and jerk (s⃛) before their weights, per 1/dt, 1/dt², 1/dt³.
pub const SPEED_STENCIL: [f64; 4] = [0.0, 0.0, -1.0, 1.0];
/// s̈ stencil (see [`SPEED_STENCIL`]).
pub const ACCEL_STENCIL: [f64; 4] = [0.0, 1.0, -2.0, 1.0];
/// s⃛ stencil (see [`SPEED_STENCIL`]).
pub const JERK_STENCIL: [f64; 4] = [-1.0, 3.0, -3.0, 1.0];

/// Closed-form Jacobian of every block at `x` (f64), row-major `[block][k][i]`, length
/// `N_BLOCKS * N_STEPS * N_VARS`.
pub fn jacobian(v: &ProblemView<'_>, x: &[f64; N_VARS]) -> Vec<f64> {
    let p = v.params;
    let dt = f64::from(p.dt);
    let (_, g) = residuals_and_slopes(v, x);
    let mut j = vec![0.0; N_BLOCKS * N_STEPS * N_VARS];
    let at = |b: Block, k: usize, i: usize| (b as usize * N_STEPS + k) * N_VARS + i;
    let stencil = |j: &mut Vec<f64>, b: Block, k: usize, offset: usize, c: &[f64; 4], w: f64| {
        for (lag, coef) in c.iter().rev().enumerate() {
            if *coef != 0.0 && lag <= k {
                j[at(b, k, offset + k - lag)] = w * coef;
            }
        }
    };
    for k in 0..N_STEPS {
        stencil(&mut j, Block::Progress, k, 0, &SPEED_STENCIL, f64::from(p.w_progress) / dt);
        stencil(&mut j, Block::Accel, k, 0, &ACCEL_STENCIL, f64::from(p.w_accel) / (dt * dt));
        stencil(&mut j, Block::Jerk, k, 0, &JERK_STENCIL, f64::from(p.w_jerk) / (dt * dt * dt));
        let la = f64::from(p.w_lat_accel) / (dt * dt);
        stencil(&mut j, Block::LatAccel, k, N_STEPS, &ACCEL_STENCIL, la);
        j[at(Block::Route, k, N_STEPS + k)] = g[Block::Route as usize][k];
        j[at(Block::RedLight, k, k)] = g[Block::RedLight as usize][k];
        j[at(Block::Safety, k, k)] = g[Block::Safety as usize][k];
        j[at(Block::ImitationS, k, k)] = g[Block::ImitationS as usize][k];
        j[at(Block::ImitationD, k, N_STEPS + k)] = g[Block::ImitationD as usize][k];
        let prev = if k >= 1 { x[k - 1] } else { f64::from(v.problem.s0) };
        if x[k] - prev < 0.0 {
            stencil(&mut j, Block::Reverse, k, 0, &SPEED_STENCIL, f64::from(p.w_reverse) / dt);
        }
    }
    j
}

/// ½‖r‖² per block (f64).
pub fn block_costs(v: &ProblemView<'_>, x: &[f64; N_VARS]) -> [f64; N_BLOCKS] {
    let r = residuals(v, x);
    let mut c = [0.0; N_BLOCKS];
    for (cb, rb) in c.iter_mut().zip(&r) {
        *cb = 0.5 * rb.iter().map(|x| x * x).sum::<f64>();
    }
    c
}

/// Dense JᵀJ (100 x 100, row-major) and Jᵀr from [`jacobian`] (f64): the reference for the
/// banded normal equations of the fast solver.
pub fn normal_equations(v: &ProblemView<'_>, x: &[f64; N_VARS]) -> (Vec<f64>, Vec<f64>) {
    let j = jacobian(v, x);
    let r = residuals(v, x);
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

/// c_safe of one frame by brute force over the stations (f64): Σ (x − s_i)·C(i) over the
/// stations i with s_i < x from the first confident station at or after station `from`.
/// The test reference of the prefix-sum form ([`safety_frame_f64`]); returns that first
/// confident station too (S if none).
pub fn safety_brute_force(
    mass: &[f32],
    epsilon: f32,
    x: f64,
    from: usize,
    ds: f64,
) -> (f64, usize) {
    let s_n = mass.len();
    let Some(i0) = (from..s_n).find(|&i| mass[i] > epsilon) else { return (0.0, s_n) };
    let c = (i0..s_n)
        .filter(|&i| (i as f64) * ds < x)
        .map(|i| (x - i as f64 * ds) * f64::from(mass[i]))
        .sum();
    (c, i0)
}
