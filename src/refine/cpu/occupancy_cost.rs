//! CPU twin of `shaders/occupancy_cost.wgsl`: per problem and frame, from the column masses
//! C(i), the exclusive prefix sums P(n) = Σ_{i<n} C(i) and Q(n) = Σ_{i<n} s_i·C(i) and the
//! next confident station N(n) = min{i ≥ n : C(i) > ε} (S if none), n = 0..S: the tables that
//! make each safety row of the Jacobian O(1) (see [`crate::refine::problem`]).
//!
//! # Shapes
//! `mass`: `[n_batch][F][S]`; `pq`: `[n_batch][F][S + 1]` of (P, Q); `next`:
//! `[n_batch][F][S + 1]`; all indexed by `problem_offset + b`.

use crate::refine::layout::FrenetParams;

/// Runs `occupancy_cost` for `params.n_problems` problems x `params.n_frames` frames. The
/// scans run in the same order as the WGSL (one sequential pass each), so N is bit-exact and
/// P, Q agree up to fused multiply-adds.
pub fn occupancy_cost(params: &FrenetParams, mass: &[f32], pq: &mut [[f32; 2]], next: &mut [u32]) {
    let s_n = params.n_stations as usize;
    let f_n = params.n_frames as usize;
    for b in 0..params.n_problems as usize {
        for f in 0..f_n {
            let g = (params.problem_offset as usize + b) * f_n + f;
            let c = &mass[g * s_n..][..s_n];
            let out = &mut pq[g * (s_n + 1)..][..s_n + 1];
            let nx = &mut next[g * (s_n + 1)..][..s_n + 1];
            // Past the last station with mass the sums are constant and no station is
            // confident: the scans stop there and the rest is filled (an empty frame, most of
            // them, is all fill). The values are what the full scans would write.
            let end = c.iter().rposition(|&m| m != 0.0).map_or(0, |i| i + 1);
            let (mut p, mut q) = (0.0f32, 0.0f32);
            out[0] = [0.0, 0.0];
            for (i, &m) in c[..end].iter().enumerate() {
                p += m;
                q += (i as f32 * params.station_spacing_m) * m;
                out[i + 1] = [p, q];
            }
            out[end + 1..].fill([p, q]);
            nx[end..].fill(params.n_stations);
            for i in (0..end).rev() {
                nx[i] = if c[i] > params.epsilon { i as u32 } else { nx[i + 1] };
            }
        }
    }
}
