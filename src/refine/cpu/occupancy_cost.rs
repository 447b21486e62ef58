//! CPU twin of `shaders/occupancy_cost.wgsl`: per problem and frame, the column mass
//! C(i) = Σ_j c_ogm(i, j), s_safe (first station with C > ε, S if none), and the exclusive
//! prefix sums P(n) = Σ_{i<n} M(i), Q(n) = Σ_{i<n} s_i·M(i) of the masked mass
//! M(i) = C(i)·1(i ≥ i_safe), n = 0..S (see [`crate::refine::problem`]).
//!
//! A frame with a non-finite column mass gets flag 1, P = Q = 0 and i_safe = S, so nothing
//! non-finite reaches the solver (which then rejects the problem).
//!
//! # Shapes
//! - `c_ogm`: `[n_problems][F][S][D]` (local problem index).
//! - `pq`: `[n_batch][F][S + 1]` of (P, Q); `i_safe`, `flags`: `[n_batch][F]`, all indexed by
//!   `problem_offset + b`.

use crate::gpu::layout::FrenetParams;

/// Runs `occupancy_cost` for `params.n_problems` problems x `params.n_frames` frames. The sums
/// run in the same order as the WGSL (columns over j, then one sequential scan), so i_safe is
/// bit-exact and P, Q agree up to fused multiply-adds.
pub fn occupancy_cost(
    params: &FrenetParams,
    c_ogm: &[f32],
    pq: &mut [[f32; 2]],
    i_safe: &mut [u32],
    flags: &mut [u32],
) {
    let s_n = params.n_stations as usize;
    let d_n = params.n_lateral as usize;
    let f_n = params.n_frames as usize;
    for b in 0..params.n_problems as usize {
        for f in 0..f_n {
            let grid = &c_ogm[(b * f_n + f) * s_n * d_n..][..s_n * d_n];
            let g = (params.problem_offset as usize + b) * f_n + f;
            let out = &mut pq[g * (s_n + 1)..][..s_n + 1];
            // Column masses, parked in the P slots as the kernel does. Eight columns at a
            // time: eight independent sequential sums (each in the kernel's j order, so the
            // bits are the same) instead of one latency-bound chain.
            const LANES: usize = 8;
            let mut i = 0;
            while i + LANES <= s_n {
                let mut c = [0.0f32; LANES];
                for j in 0..d_n {
                    for (l, cl) in c.iter_mut().enumerate() {
                        *cl += grid[(i + l) * d_n + j];
                    }
                }
                for (l, cl) in c.iter().enumerate() {
                    out[i + l + 1][0] = *cl;
                }
                i += LANES;
            }
            for i in i..s_n {
                let mut c = 0.0f32;
                for j in 0..d_n {
                    c += grid[i * d_n + j];
                }
                out[i + 1][0] = c;
            }
            let (first, flag) = scan(params, out);
            i_safe[g] = first;
            flags[g] = flag;
        }
    }
}

/// The sequential part (one thread in the kernel): finds i_safe and turns the column masses in
/// `out[1..][0]` into (P, Q) in place. Returns (i_safe, flag).
fn scan(params: &FrenetParams, out: &mut [[f32; 2]]) -> (u32, u32) {
    let s_n = params.n_stations as usize;
    let mut first = params.n_stations;
    let mut finite = true;
    for i in 0..s_n {
        let c = out[i + 1][0];
        if !c.is_finite() {
            finite = false;
        }
        if first == params.n_stations && c > params.epsilon {
            first = i as u32;
        }
    }
    if !finite {
        out.fill([0.0, 0.0]);
        return (params.n_stations, 1);
    }
    let (mut p, mut q) = (0.0f32, 0.0f32);
    out[0] = [0.0, 0.0];
    for i in 0..s_n {
        let c = out[i + 1][0];
        let m = if i as u32 >= first { c } else { 0.0 };
        p += m;
        q += (i as f32 * params.station_spacing_m) * m;
        out[i + 1] = [p, q];
    }
    (first, 0)
}
