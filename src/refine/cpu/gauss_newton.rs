//! CPU twin of `shaders/gauss_newton.wgsl`: the damped Gauss-Newton solver in positions, one
//! problem per invocation.
//!
//! The cost splits into an s-part (progress, accel, jerk, red light, safety, imitation_s,
//! reverse; variables p = s_0..s_49) and a d-part (lat_accel, route, imitation_d; variables
//! q = d_0..d_49), see [`crate::refine::problem`]. In positions every residual touches at most
//! four consecutive variables, so the normal equations are banded: half-bandwidth 3 for p
//! (jerk), 2 for q, each solved by a banded Cholesky in O(n) (about 50·3² multiply-adds instead
//! of the 50³/3 of the dense speed formulation).
//!
//! - The d-part is linear: one undamped solve from the network plan gives its optimum.
//! - The s-part is damped (Marquardt: H_ii·(1 + λ)) with accept/reject, so the last accepted
//!   iterate is the best one. The rows of progress, accel and jerk have constant coefficients,
//!   so their share of JᵀJ ([`ConstBand`]) is built once per batch; an iteration adds the
//!   diagonal of the one-variable blocks (red light, safety, imitation) and the reverse rows
//!   where active, factors, solves, and evaluates the trial, whose residuals and slopes become
//!   the next linearisation when it is accepted (one evaluation per iteration).
//! - It stops as [`Termination::Converged`] when ‖Jᵀr‖∞ < grad_tol, when an accepted step
//!   lowers the cost by less than cost_tol_rel·cost + cost_tol_abs, or when the damped step's
//!   predicted decrease is below that before it is tried, as [`Termination::Stalled`] when
//!   λ exceeds λ_max (no descent left at f32 precision), and as
//!   [`Termination::MaxIterations`] at the iteration limit.
//!
//! # Shapes
//! `problems: [B]`, `targets: [B][50]` (ŝ, d̂), `x_init` and `x_out: [B][100]` (p then q),
//! `pq: [B][F][S+1]`, `next: [B][F][S+1]`, `summary: [B]`.

use crate::refine::cpu::ceil_f32;
use crate::refine::layout::{GnParams, GnProblem, GnSummary};
use crate::refine::problem::{
    ProblemView, frame_step, frame_weight, red_light_active, safety_offset,
};
use crate::refine::{Block, N_BLOCKS, N_VARS, Termination};
use crate::shapes::N_STEPS;

const N: usize = N_STEPS;
/// Most occupancy frames the solver handles (the stage-2 grid has 6).
const MAX_FRAMES: usize = 8;
/// Stored diagonals of a banded matrix: the main one and three below it.
pub const BAND: usize = 4;

/// A symmetric banded matrix by rows: `m[i][k]` = H[i][i − k], k = 0..BAND.
pub type Band = [[f32; BAND]; N];

/// The p-stencil coefficients of progress, accel and jerk on variables k − 3..=k, weights
/// included (see [`crate::refine::problem::SPEED_STENCIL`] and the others).
#[derive(Clone, Copy, Debug)]
pub struct Stencils {
    /// w_p/dt·(0, 0, −1, 1).
    pub progress: [f32; BAND],
    /// w_a/dt²·(0, 1, −2, 1).
    pub accel: [f32; BAND],
    /// w_j/dt³·(−1, 3, −3, 1).
    pub jerk: [f32; BAND],
    /// w_rv/dt·(0, 0, −1, 1).
    pub reverse: [f32; BAND],
    /// w_la/dt²·(0, 1, −2, 1), on q.
    pub lat_accel: [f32; BAND],
}

impl Stencils {
    /// The stencils of `p`'s weights.
    pub fn new(p: &GnParams) -> Self {
        let dt = p.dt;
        let speed = |w: f32| [0.0, 0.0, -w / dt, w / dt];
        let accel = |w: f32| {
            let c = w / (dt * dt);
            [0.0, c, -2.0 * c, c]
        };
        let c = p.w_jerk / (dt * dt * dt);
        Self {
            progress: speed(p.w_progress),
            accel: accel(p.w_accel),
            jerk: [-c, 3.0 * c, -3.0 * c, c],
            reverse: speed(p.w_reverse),
            lat_accel: accel(p.w_lat_accel),
        }
    }
}

/// Adds the outer product of one stencil row (residual k) to the band.
#[inline]
fn add_row(h: &mut Band, k: usize, c: &[f32; BAND]) {
    for m1 in 0..BAND {
        let Some(row) = (k + m1).checked_sub(BAND - 1) else { continue };
        if c[m1] == 0.0 {
            continue;
        }
        for m2 in 0..=m1 {
            if (k + m2) >= BAND - 1 && c[m2] != 0.0 {
                h[row][m1 - m2] += c[m1] * c[m2];
            }
        }
    }
}

/// Adds stencil row k times residual `r` to the gradient.
#[inline]
fn add_grad(g: &mut [f32; N], k: usize, c: &[f32; BAND], r: f32) {
    for (m, cm) in c.iter().enumerate() {
        if let Some(i) = (k + m).checked_sub(BAND - 1)
            && *cm != 0.0
        {
            g[i] += cm * r;
        }
    }
}

/// The constant parts of the normal equations: progress + accel + jerk for p, and the whole
/// (linear) d-part for q.
#[derive(Clone, Copy, Debug)]
pub struct ConstBand {
    /// Stencils of the weights.
    pub stencils: Stencils,
    /// JᵀJ of progress, accel and jerk (p).
    pub s: Band,
    /// JᵀJ of lat_accel, route and imitation_d (q).
    pub d: Band,
    /// Per step, the occupancy frame and weight of its cost ([`frame_weight`]).
    pub frames: [(usize, f32); N],
}

impl ConstBand {
    /// Builds both bands for `p`'s weights.
    pub fn new(p: &GnParams) -> Self {
        let st = Stencils::new(p);
        let (mut s, mut d) = ([[0.0f32; BAND]; N], [[0.0f32; BAND]; N]);
        for k in 0..N {
            add_row(&mut s, k, &st.progress);
            add_row(&mut s, k, &st.accel);
            add_row(&mut s, k, &st.jerk);
            add_row(&mut d, k, &st.lat_accel);
            d[k][0] += p.w_route * p.w_route + p.w_imitation_d * p.w_imitation_d;
        }
        let frames = std::array::from_fn(|k| frame_weight(k, p.dt, p.frame_dt, p.n_frames));
        Self { stencils: st, s, d, frames }
    }
}

/// Banded Cholesky of `a` in place (lower factor, `a[i][k]` = L[i][i − k]); false if a pivot
/// is not positive and finite. Row by row, each entry as
/// L[i][j] = (A[i][j] − Σ_{c<j} L[i][c]·L[j][c]) / L[j][j] with the sum in ascending c, the
/// order of the shader's loop (rows from the fourth on are unrolled; the same operations).
pub fn band_cholesky(a: &mut Band) -> bool {
    let pivot = |sum: f32| (sum > 0.0 && sum.is_finite()).then(|| sum.sqrt());
    for i in 0..N.min(BAND - 1) {
        for off in (0..=i).rev() {
            let j = i - off;
            let mut sum = a[i][off];
            for c in 0..j {
                sum -= a[i][i - c] * a[j][j - c];
            }
            if off == 0 {
                let Some(l) = pivot(sum) else { return false };
                a[i][0] = l;
            } else {
                a[i][off] = sum / a[j][0];
            }
        }
    }
    for i in BAND - 1..N {
        let (r3, r2, r1) = (a[i - 3], a[i - 2], a[i - 1]);
        let row = a[i];
        let l3 = row[3] / r3[0];
        let l2 = (row[2] - l3 * r2[1]) / r2[0];
        let l1 = (row[1] - l3 * r1[2] - l2 * r1[1]) / r1[0];
        let Some(l0) = pivot(row[0] - l3 * l3 - l2 * l2 - l1 * l1) else { return false };
        a[i] = [l0, l1, l2, l3];
    }
    true
}

/// Solves L·Lᵀ·x = b with the factor of [`band_cholesky`]; `b` becomes x.
pub fn band_solve(l: &Band, b: &mut [f32; N]) {
    for i in 0..N {
        let mut s = b[i];
        for off in 1..BAND.min(i + 1) {
            s -= l[i][off] * b[i - off];
        }
        b[i] = s / l[i][0];
    }
    for i in (0..N).rev() {
        let mut s = b[i];
        for off in 1..BAND.min(N - i) {
            s -= l[i + off][off] * b[i + off];
        }
        b[i] = s / l[i][0];
    }
}

/// The s-part's cost at one iterate: ½Σr² per s-block ([`Block::S_PART`] order) and their sum.
#[derive(Clone, Copy, Debug, Default)]
pub struct SEval {
    /// ½Σr² of the s-part.
    pub cost: f32,
    /// ½Σr² per s-block, in [`Block::S_PART`] order.
    pub costs: [f32; 7],
}

/// clamp(⌈s/Δs⌉, 0, S): the stations strictly behind arc length `s` (mirrors
/// `stations_behind` in the shader, NaN going to 0).
#[inline]
fn stations_behind(s: f32, ds: f32, n_stations: usize) -> usize {
    // Clamped to [0, S], so the i32 conversion (shorter than usize's) is exact.
    ceil_f32(s / ds).clamp(0.0, n_stations as f32) as i32 as usize
}

/// Frame `f`'s rear window with the planned rear at `b` (`rear_margin_m` behind it): the
/// confident mass there from the first confident station on, penetration `s_i − a` each, up
/// to `b` or station `ahead` (where the frame's obstacle ahead starts: between frames the
/// planned rear can pass it, and each station counts in one window only): (c, dc/ds),
/// weighted (mirrors `rear_frame` in the shader; f64 reference
/// [`crate::refine::problem::rear_frame_f64`]).
fn rear_frame(v: &ProblemView<'_>, f: usize, b: f32, ahead: usize) -> (f32, f32) {
    let par = v.params;
    if par.rear_margin_m <= 0.0 {
        return (0.0, 0.0);
    }
    let s_n = par.n_stations as usize;
    let base = f * (s_n + 1);
    let a = b - par.rear_margin_m;
    let i0 = v.next[base + stations_behind(a, par.station_spacing_m, s_n)] as usize;
    let n = stations_behind(b, par.station_spacing_m, s_n).min(ahead);
    if n <= i0 {
        return (0.0, 0.0);
    }
    let (hi, lo) = (v.pq[base + n], v.pq[base + i0]);
    let dp = hi[0] - lo[0];
    let w = par.rear_weight;
    (w * ((hi[1] - lo[1]) - a * dp), w * -dp)
}

/// Where each frame's obstacle starts at positions `p`: the first confident station at or
/// ahead of the planned rear at the frame's own time, never past where the previous frame's
/// obstacle started, so a plan that would tunnel through an obstacle still sees it (see
/// [`crate::refine::problem`]).
pub fn frame_starts(v: &ProblemView<'_>, p: &[f32; N]) -> [usize; MAX_FRAMES] {
    let par = v.params;
    let q = v.problem;
    let s_n = par.n_stations as usize;
    let stride = s_n + 1;
    let mut starts = [s_n; MAX_FRAMES];
    let mut prev = s_n;
    for (f, st) in starts.iter_mut().enumerate().take(par.n_frames as usize) {
        let sigma = frame_step(f, par.dt, par.frame_dt).map_or(q.s0, |k| p[k].max(q.s0));
        let from = stations_behind(sigma - q.ego_rear_m, par.station_spacing_m, s_n).min(prev);
        *st = v.next[f * stride + from] as usize;
        prev = *st;
    }
    starts
}

/// Evaluates the s-part at `p`; with `lin`, also its linearisation there: Jᵀr into the
/// gradient and JᵀJ (banded) into the matrix (mirrors `eval_s` in
/// `shaders/gauss_newton.wgsl`: residuals first, then the transposed stencils, in the same
/// order).
pub fn eval_s(
    v: &ProblemView<'_>,
    cb: &ConstBand,
    p: &[f32; N],
    lin: Option<(&mut [f32; N], &mut Band)>,
) -> SEval {
    let par = v.params;
    let q = v.problem;
    let dt = par.dt;
    let stride = par.n_stations as usize + 1;
    let red = red_light_active(q);
    let s_stop = q.s_red - par.red_light_offset_m;
    let starts = frame_starts(v, p);
    let (mut prev_p, mut prev_v, mut prev_a) = (q.s0, q.v0, q.a0);
    // Per step: the seven s-residuals, the slopes of red light and safety, and whether the
    // ego reverses there.
    let mut steps = [[0.0f32; 10]; N];
    for (k, step) in steps.iter_mut().enumerate() {
        let s = p[k];
        let sd = (s - prev_p) / dt;
        let acc = (sd - prev_v) / dt;
        let jerk = (acc - prev_a) / dt;
        let pen = s + q.ego_front_m - s_stop;
        let (r3, g3) =
            if red && pen > 0.0 { (par.w_red_light * pen, par.w_red_light) } else { (0.0, 0.0) };
        let (f0, alpha) = cb.frames[k];
        let sigma = s.max(q.s0);
        let x = sigma + q.ego_front_m + safety_offset(par, q);
        let n = stations_behind(x, par.station_spacing_m, stride - 1);
        let rear = sigma - q.ego_rear_m;
        // The shader adds the two windows as vectors: rear + ahead, in that order.
        let frame = |f: usize| {
            let i0 = starts[f];
            let (cr, dcr) = rear_frame(v, f, rear, i0);
            let (c, dc) = if n <= i0 {
                (0.0, 0.0)
            } else {
                let (a, b) = (v.pq[f * stride + n], v.pq[f * stride + i0]);
                let dp = a[0] - b[0];
                (x * dp - (a[1] - b[1]), dp)
            };
            (cr + c, dcr + dc)
        };
        let ((c0, dc0), (c1, dc1)) = (frame(f0), frame(f0 + 1));
        let g4 = if s >= q.s0 { par.w_safety * ((1.0 - alpha) * dc0 + alpha * dc1) } else { 0.0 };
        let back = sd < 0.0;
        (prev_p, prev_v, prev_a) = (s, sd, acc);
        *step = [
            par.w_progress * (sd - q.v_limit),
            par.w_accel * acc,
            par.w_jerk * jerk,
            r3,
            par.w_safety * ((1.0 - alpha) * c0 + alpha * c1),
            par.w_imitation_s * (s - v.targets[k][0]),
            if back { par.w_reverse * sd } else { 0.0 },
            g3,
            g4,
            if back { 1.0 } else { 0.0 },
        ];
    }
    let mut c = [0.0f32; 7];
    for row in &steps {
        for (ci, r) in c.iter_mut().zip(&row[..7]) {
            *ci += r * r;
        }
    }
    if let Some((g, h)) = lin {
        let st = &cb.stencils;
        let w_is = par.w_imitation_s;
        *h = cb.s;
        for i in 0..N {
            let si = &steps[i];
            let mut gi = si[7] * si[3] + si[8] * si[4] + w_is * si[5];
            // Residual k = i + off touches p_i through stencil coefficient off from the end.
            for (off, sk) in steps[i..(i + BAND).min(N)].iter().enumerate() {
                let m = BAND - 1 - off;
                gi += st.progress[m] * sk[0] + st.accel[m] * sk[1] + st.jerk[m] * sk[2];
                if sk[9] != 0.0 {
                    gi += st.reverse[m] * sk[6];
                }
            }
            g[i] = gi;
            h[i][0] += si[7] * si[7] + si[8] * si[8] + w_is * w_is;
        }
        for (k, sk) in steps.iter().enumerate() {
            if sk[9] != 0.0 {
                add_row(h, k, &st.reverse);
            }
        }
    }
    let costs = c.map(|x| 0.5 * x);
    SEval { cost: costs.iter().sum(), costs }
}

/// ½r² per s-block of an evaluation, added into `costs` ([`Block`] order).
fn add_s_costs(e: &SEval, costs: &mut [f32; N_BLOCKS]) {
    for (b, c) in Block::S_PART.iter().zip(e.costs) {
        costs[*b as usize] += c;
    }
}

/// The d-part at `q`: ½Σr² per block (lat_accel, route, imitation_d) added into `costs`, the
/// total returned, and Jᵀr in `grad` when given.
pub fn eval_d(
    v: &ProblemView<'_>,
    st: &Stencils,
    q: &[f32; N],
    costs: &mut [f32; N_BLOCKS],
    mut grad: Option<&mut [f32; N]>,
) -> f32 {
    let par = v.params;
    let pr = v.problem;
    let dt = par.dt;
    let (mut prev_q, mut prev_v) = (pr.d0, pr.dd0);
    let mut c = [0.0f32; 3];
    if let Some(g) = grad.as_deref_mut() {
        g.fill(0.0);
    }
    for k in 0..N {
        let d = q[k];
        let dd = (d - prev_q) / dt;
        let r0 = par.w_lat_accel * (dd - prev_v) / dt;
        let r1 = par.w_route * d;
        let r2 = par.w_imitation_d * (d - v.targets[k][1]);
        c[0] += r0 * r0;
        c[1] += r1 * r1;
        c[2] += r2 * r2;
        if let Some(g) = grad.as_deref_mut() {
            add_grad(g, k, &st.lat_accel, r0);
            g[k] += par.w_route * r1 + par.w_imitation_d * r2;
        }
        (prev_q, prev_v) = (d, dd);
    }
    let mut total = 0.0;
    for (b, ci) in Block::D_PART.iter().zip(c) {
        costs[*b as usize] += 0.5 * ci;
        total += 0.5 * ci;
    }
    total
}

/// ½‖r‖² per block at `x` = (p, q) (f32, the solver's own arithmetic).
pub fn block_costs(v: &ProblemView<'_>, x: &[f32; N_VARS]) -> [f32; N_BLOCKS] {
    let cb = ConstBand::new(v.params);
    let mut costs = [0.0f32; N_BLOCKS];
    let p: &[f32; N] = x[..N].try_into().expect("N_VARS = 2N");
    let q: &[f32; N] = x[N..].try_into().expect("N_VARS = 2N");
    add_s_costs(&eval_s(v, &cb, p, None), &mut costs);
    eval_d(v, &cb.stencils, q, &mut costs, None);
    costs
}

/// The s-part's normal equations at `p`: Jᵀr and the lower band of JᵀJ.
pub fn linearize_s(v: &ProblemView<'_>, p: &[f32; N], g: &mut [f32; N], h: &mut Band) {
    eval_s(v, &ConstBand::new(v.params), p, Some((g, h)));
}

/// The d-part's normal equations at `q`: Jᵀr and the lower band of JᵀJ (constant: the d-part
/// is linear).
pub fn linearize_d(v: &ProblemView<'_>, q: &[f32; N], g: &mut [f32; N], h: &mut Band) {
    let cb = ConstBand::new(v.params);
    let mut costs = [0.0f32; N_BLOCKS];
    eval_d(v, &cb.stencils, q, &mut costs, Some(g));
    *h = cb.d;
}

/// Runs `gauss_newton` for `params.n_problems` problems (the kernel's invocations).
#[allow(clippy::too_many_arguments, reason = "mirrors the kernel's bindings")]
pub fn gauss_newton(
    params: &GnParams,
    problems: &[GnProblem],
    targets: &[[f32; 2]],
    pq: &[[f32; 2]],
    next: &[u32],
    x_init: &[f32],
    x_out: &mut [f32],
    summary: &mut [GnSummary],
) {
    let cb = ConstBand::new(params);
    let stride = params.n_frames as usize * (params.n_stations as usize + 1);
    for b in 0..params.n_problems as usize {
        let t: &[[f32; 2]; N] =
            targets[b * N..(b + 1) * N].try_into().expect("targets has B*50 rows");
        let view = ProblemView {
            params,
            problem: &problems[b],
            targets: t,
            pq: &pq[b * stride..(b + 1) * stride],
            next: &next[b * stride..(b + 1) * stride],
        };
        let x0: &[f32; N_VARS] =
            x_init[b * N_VARS..(b + 1) * N_VARS].try_into().expect("x_init has B*100");
        let out: &mut [f32; N_VARS] =
            (&mut x_out[b * N_VARS..(b + 1) * N_VARS]).try_into().expect("x_out has B*100");
        summary[b] = solve(&view, &cb, x0, out);
    }
}

/// Solves one problem; writes the final positions to `out`.
pub fn solve(
    v: &ProblemView<'_>,
    cb: &ConstBand,
    x_init: &[f32; N_VARS],
    out: &mut [f32; N_VARS],
) -> GnSummary {
    let par = v.params;
    let q = v.problem;
    out.copy_from_slice(x_init);
    let mut summary = GnSummary::default();
    let scalars = [q.s0, q.d0, q.v0, q.a0, q.dd0, q.v_limit, q.s_red, q.ego_front_m, q.ego_rear_m];
    let finite = scalars.iter().all(|x| x.is_finite())
        && x_init.iter().all(|x| x.is_finite())
        && v.targets.iter().all(|t| t[0].is_finite() && t[1].is_finite());
    if q.status != 0 || !finite {
        summary.termination =
            if q.status != 0 { q.status } else { Termination::NonFiniteInput.code() };
        return summary;
    }
    let st = &cb.stencils;
    let mut p = [0.0f32; N];
    let mut d = [0.0f32; N];
    p.copy_from_slice(&x_init[..N]);
    d.copy_from_slice(&x_init[N..]);
    // d-part: linear least squares, one Newton step from the network plan.
    let mut scratch = [0.0f32; N_BLOCKS];
    let mut grad = [0.0f32; N];
    let cost_d0 = eval_d(v, st, &d, &mut scratch, Some(&mut grad));
    let mut h = cb.d;
    for row in h.iter_mut() {
        row[0] += 1e-6;
    }
    if band_cholesky(&mut h) {
        band_solve(&h, &mut grad);
        let trial: [f32; N] = std::array::from_fn(|k| d[k] - grad[k]);
        if eval_d(v, st, &trial, &mut scratch, None) <= cost_d0 {
            d = trial;
        }
    }
    // s-part: damped Gauss-Newton. The accepted trial's linearisation is the next one.
    let (mut g_cur, mut h_cur) = ([0.0f32; N], [[0.0f32; BAND]; N]);
    let (mut g_try, mut h_try) = ([0.0f32; N], [[0.0f32; BAND]; N]);
    let mut cur = eval_s(v, cb, &p, Some((&mut g_cur, &mut h_cur)));
    summary.initial_cost = cur.cost + cost_d0;
    let mut lambda = par.lambda_init;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    while iterations < par.max_iterations {
        iterations += 1;
        if g_cur.iter().fold(0.0f32, |m, x| m.max(x.abs())) < par.grad_tol {
            termination = Termination::Converged;
            break;
        }
        let mut a = h_cur;
        for row in a.iter_mut() {
            row[0] = row[0] * (1.0 + lambda) + 1e-6;
        }
        let mut accepted = false;
        if band_cholesky(&mut a) {
            let mut step = g_cur;
            band_solve(&a, &mut step);
            // The step's predicted decrease, m(0) − m(δ) = ½gᵀδ + ½Σ(λH_ii + 10⁻⁶)δ_i² for
            // the damped system (H + diag(λH_ii + 10⁻⁶))δ = g: below the tolerance, no step
            // can lower the cost measurably, and the solve is done.
            let mut pred = 0.0f32;
            for i in 0..N {
                pred += g_cur[i] * step[i] + (lambda * h_cur[i][0] + 1e-6) * step[i] * step[i];
            }
            pred *= 0.5;
            if pred.is_finite() && pred <= par.cost_tol_rel * cur.cost + par.cost_tol_abs {
                termination = Termination::Converged;
                break;
            }
            let trial: [f32; N] = std::array::from_fn(|k| p[k] - step[k]);
            let tl = eval_s(v, cb, &trial, Some((&mut g_try, &mut h_try)));
            // `<` is false for NaN, so a non-finite trial is a rejected step.
            if tl.cost < cur.cost {
                let decrease = cur.cost - tl.cost;
                p = trial;
                cur = tl;
                std::mem::swap(&mut g_cur, &mut g_try);
                std::mem::swap(&mut h_cur, &mut h_try);
                lambda = (lambda * par.lambda_down).max(par.lambda_min);
                accepted = true;
                if decrease <= par.cost_tol_rel * cur.cost + par.cost_tol_abs {
                    termination = Termination::Converged;
                    break;
                }
            }
        }
        if !accepted {
            lambda *= par.lambda_up;
            if lambda > par.lambda_max {
                termination = Termination::Stalled;
                break;
            }
        }
    }
    out[..N].copy_from_slice(&p);
    out[N..].copy_from_slice(&d);
    let mut costs = [0.0f32; N_BLOCKS];
    add_s_costs(&cur, &mut costs);
    eval_d(v, st, &d, &mut costs, None);
    summary.costs = costs;
    summary.iterations = iterations;
    summary.termination = termination.code();
    summary
}
