//! CPU twin of `shaders/frenet_gather.wgsl`: occupancy → Frenet grid.
//!
//! For problem b, frame f, station i and lateral cell j, the sample point is
//! r_i + d_j·n_i with d_j = (j − (D−1)/2)·Δd and n_i = (−t_y, t_x); its value is the nearest
//! pixel of each class (0 outside the grid), combined as c_ogm = Σ_u λ_u Ô^u. Frame 0 is the
//! current observed occupancy (3 classes), frames 1..5 the prediction (4 classes).
//!
//! # Shapes
//! - `geometry`: `[n_batch][S]` of (x, y, t_x, t_y), indexed by `problem_offset + b`.
//! - `occupancy`: `[n_problems][4][5][128][128]`, `current`: `[n_problems][3][128][128]`,
//!   `out` (c_ogm): `[n_problems][6][S][D]`, all indexed by the local `b`.

use crate::gpu::layout::FrenetParams;
use crate::refine::cpu::floor_f32;
use crate::shapes::{N_CLASSES, N_CURRENT_CLASSES, N_PRED_FRAMES};

/// The one pixel mapping of the refiner (mirrored by `pixel_of` in `shaders/common.wgsl`):
/// ego-frame point (x forward, y left, metres) → index `row * size + col` of the nearest pixel,
/// with row = ⌊row_sdc + ½ − ppm·x⌋ and col = ⌊col_sdc + ½ − ppm·y⌋ (pixel centres at integer
/// coordinates; x forward is up = decreasing row, y left is decreasing column). `None` outside
/// the grid. Written as floor(v + ½) rather than `round` because WGSL rounds ties to even.
#[inline]
pub fn pixel_of(p: &FrenetParams, x: f32, y: f32) -> Option<usize> {
    let row = floor_f32(p.sdc_row + 0.5 - p.pixels_per_m * x);
    let col = floor_f32(p.sdc_col + 0.5 - p.pixels_per_m * y);
    let size = p.grid_size as f32;
    if row >= 0.0 && row < size && col >= 0.0 && col < size {
        Some(row as usize * p.grid_size as usize + col as usize)
    } else {
        None
    }
}

/// Lateral offset of cell j, metres (mirrors `lateral_offset` in `shaders/common.wgsl`).
#[inline]
pub fn lateral_offset(p: &FrenetParams, j: u32) -> f32 {
    (j as f32 - 0.5 * (p.n_lateral as f32 - 1.0)) * p.lateral_spacing_m
}

/// Runs every invocation of `frenet_gather` for `params.n_problems` problems. The loop order
/// (pixel once per cell, then frames) is an optimisation; each output value is computed exactly
/// as one WGSL invocation computes it.
pub fn frenet_gather(
    params: &FrenetParams,
    geometry: &[[f32; 4]],
    occupancy: &[f32],
    current: &[f32],
    out: &mut [f32],
) {
    let s_n = params.n_stations as usize;
    let d_n = params.n_lateral as usize;
    let f_n = params.n_frames as usize;
    let px = (params.grid_size * params.grid_size) as usize;
    let lam = params.class_weights;
    let offsets: Vec<f32> = (0..params.n_lateral).map(|j| lateral_offset(params, j)).collect();
    for b in 0..params.n_problems as usize {
        let geo = &geometry[(params.problem_offset as usize + b) * s_n..][..s_n];
        let occ =
            &occupancy[b * N_CLASSES * N_PRED_FRAMES * px..][..N_CLASSES * N_PRED_FRAMES * px];
        let cur = &current[b * N_CURRENT_CLASSES * px..][..N_CURRENT_CLASSES * px];
        let out_b = &mut out[b * f_n * s_n * d_n..][..f_n * s_n * d_n];
        // Cells outside the grid stay 0; neighbouring lateral cells usually hit the same pixel
        // (0.1 m cells, 0.625 m pixels), so the last pixel's values are reused; and a station
        // whose two outermost cells lie beyond the same grid edge is skipped whole. All three
        // only skip work: every value equals what the kernel's invocation computes. (The skip
        // is exact because each f32 step from j to the pixel row/column is monotone in j.)
        out_b.fill(0.0);
        let mut vals = [0.0f32; 16];
        let f_n = f_n.min(vals.len());
        let size = params.grid_size as f32;
        let outside = |a: f32, b: f32| (a < 0.0 && b < 0.0) || (a >= size && b >= size);
        for (i, g) in geo.iter().enumerate() {
            let (d_first, d_last) = (offsets[0], offsets[d_n - 1]);
            let rows = [d_first, d_last]
                .map(|d| floor_f32(params.sdc_row + 0.5 - params.pixels_per_m * (g[0] - d * g[3])));
            let cols = [d_first, d_last]
                .map(|d| floor_f32(params.sdc_col + 0.5 - params.pixels_per_m * (g[1] + d * g[2])));
            if outside(rows[0], rows[1]) || outside(cols[0], cols[1]) {
                continue;
            }
            let mut last: Option<usize> = None;
            for (j, &d) in offsets.iter().enumerate() {
                let x = g[0] - d * g[3];
                let y = g[1] + d * g[2];
                let cell = i * d_n + j;
                let Some(pix) = pixel_of(params, x, y) else {
                    last = None;
                    continue;
                };
                if last != Some(pix) {
                    last = Some(pix);
                    // Frame 0: current observed occupancy, 3 classes.
                    let mut c = 0.0f32;
                    for (u, l) in lam.iter().enumerate().take(N_CURRENT_CLASSES) {
                        c += l * cur[u * px + pix];
                    }
                    vals[0] = c;
                    // Frames 1..5: prediction, 4 classes.
                    for (f, v) in vals.iter_mut().enumerate().take(f_n).skip(1) {
                        let mut c = 0.0f32;
                        for (u, l) in lam.iter().enumerate() {
                            c += l * occ[(u * N_PRED_FRAMES + f - 1) * px + pix];
                        }
                        *v = c;
                    }
                }
                for (plane, v) in out_b.chunks_exact_mut(s_n * d_n).zip(&vals[..f_n]) {
                    plane[cell] = *v;
                }
            }
        }
    }
}
