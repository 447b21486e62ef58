//! CPU twin of `shaders/frenet_gather.wgsl`: occupancy → the corridor's column masses.
//!
//! For problem b, station i and frame f, the column mass is C_f(i) = Σ_j O_f(pixel(r_i +
//! d_j·n_i)) over the D lateral cells of the corridor, d_j = (j − (D−1)/2)·Δd_b with the
//! problem's own spacing Δd_b ([`GnProblem::lateral_spacing_m`]) and n_i = (−t_y, t_x); the
//! pixel is the nearest one (none outside the grid). The stage-2 occupancy is u8 (value / 255,
//! already combined over classes by the caller), so the sums are integers: the twin and the
//! kernel agree bit for bit whatever their summation order. Only these masses reach the
//! solver; the S x D field itself is never stored.
//!
//! # Shapes
//! - `geometry`: `[n_batch][S]` of (x, y, t_x, t_y) and `problems`: `[n_batch]`, indexed by
//!   `problem_offset + b`;
//! - `occupancy`: `[n_problems][F][128][128]` u8, indexed by the local `b`;
//! - `mass` (C): `[n_batch][F][S]`, indexed by `problem_offset + b`.

use crate::refine::layout::{FrenetParams, GnProblem};

/// The one pixel mapping of the refiner: the corridor's cell at lateral offset d of station i,
/// the point r_i + d·n_i (x forward, y left, metres), lies in pixel row
/// ⌊(row_sdc + ½ − ppm·x_i) + ppm·t_y·d⌋ and column ⌊(col_sdc + ½ − ppm·y_i) − ppm·t_x·d⌋
/// (pixel centres at integer coordinates; x forward is up = decreasing row, y left is
/// decreasing column; floor(v + ½) rather than `round`, which rounds ties to even in WGSL),
/// with the station's terms computed once. Mirrored in `shaders/frenet_gather.wgsl`.
#[derive(Clone, Copy, Debug)]
pub struct PixelLine {
    row0: f32,
    row_per_m: f32,
    col0: f32,
    col_per_m: f32,
}

impl PixelLine {
    /// The line of station geometry `g` = (x, y, t_x, t_y).
    #[inline]
    pub fn new(p: &FrenetParams, g: &[f32; 4]) -> Self {
        Self {
            row0: p.sdc_row + 0.5 - p.pixels_per_m * g[0],
            row_per_m: p.pixels_per_m * g[3],
            col0: p.sdc_col + 0.5 - p.pixels_per_m * g[1],
            col_per_m: p.pixels_per_m * g[2],
        }
    }

    /// Continuous row coordinate of the cell at offset `d`: its pixel row is the floor. The
    /// twin never takes that floor: v lies in [0, size) exactly when ⌊v⌋ does, and there
    /// `v as usize` is ⌊v⌋ (NaN fails the range test, as ⌊NaN⌋ does in the kernel).
    #[inline]
    pub fn row(&self, d: f32) -> f32 {
        self.row0 + self.row_per_m * d
    }

    /// Continuous column coordinate of the cell at offset `d` (see [`PixelLine::row`]).
    #[inline]
    pub fn col(&self, d: f32) -> f32 {
        self.col0 - self.col_per_m * d
    }
}

/// Lateral offset of cell j for a corridor of spacing `spacing` (mirrors `lateral_offset` in
/// `shaders/common.wgsl`).
#[inline]
pub fn lateral_offset(p: &FrenetParams, spacing: f32, j: u32) -> f32 {
    (j as f32 - 0.5 * (p.n_lateral as f32 - 1.0)) * spacing
}

/// Most frames [`frenet_gather`] handles (the stage-2 grid has 6).
const MAX_FRAMES: usize = 8;
/// Side of the coarse blocks of [`GatherScratch`], pixels (2.5 m).
const BLOCK: usize = 4;

/// Per-call working memory of [`frenet_gather_with`], reused across problems.
#[derive(Clone, Debug, Default)]
pub struct GatherScratch {
    /// Per pixel, the OR over frames: non-zero where some frame is occupied.
    any: Vec<u8>,
    /// Per 4 x 4 block of pixels, whether any of its pixels is.
    blocks: Vec<bool>,
    /// Lateral offsets of the cells.
    offsets: Vec<f32>,
}

/// Runs every invocation of `frenet_gather` for `params.n_problems` problems (see
/// [`frenet_gather_with`]).
pub fn frenet_gather(
    params: &FrenetParams,
    problems: &[GnProblem],
    geometry: &[[f32; 4]],
    occupancy: &[u8],
    mass: &mut [f32],
) {
    frenet_gather_with(&mut GatherScratch::default(), params, problems, geometry, occupancy, mass);
}

/// [`frenet_gather`] with caller-owned scratch. The loop order and the skips are
/// optimisations; each mass equals what one WGSL invocation computes (integer sums of the
/// same cells, then one division). Skipped, exactly: a station farther from every occupied
/// block than the corridor reaches, a station whose two outermost cells lie beyond the same
/// grid edge (the pixel row and column are monotone in j), and a station
/// whose corridor lies in free 4 x 4 blocks only (the corridor's cells lie in the bounding box
/// of its end cells' pixels: their rows and columns are monotone in j).
pub fn frenet_gather_with(
    scratch: &mut GatherScratch,
    params: &FrenetParams,
    problems: &[GnProblem],
    geometry: &[[f32; 4]],
    occupancy: &[u8],
    mass: &mut [f32],
) {
    let s_n = params.n_stations as usize;
    let d_n = params.n_lateral as usize;
    let f_n = (params.n_frames as usize).min(MAX_FRAMES);
    let size = params.grid_size as usize;
    let px = size * size;
    let blocks_per_row = size.div_ceil(BLOCK);
    let sizef = size as f32;
    let outside = |a: f32, b: f32| (a < 0.0 && b < 0.0) || (a >= sizef && b >= sizef);
    let GatherScratch { any, blocks, offsets } = scratch;
    any.resize(px, 0);
    blocks.resize(blocks_per_row * blocks_per_row, false);
    for b in 0..params.n_problems as usize {
        let g = params.problem_offset as usize + b;
        let geo = &geometry[g * s_n..][..s_n];
        let occ = &occupancy[b * f_n * px..][..f_n * px];
        let out = &mut mass[g * f_n * s_n..][..f_n * s_n];
        out.fill(0.0);
        if problems[g].status != 0 {
            continue;
        }
        // Which pixels and blocks are occupied in any frame: most corridor cells are free,
        // and one byte (one flag per block) tells so without reading six.
        // 16 bytes at a time (the plain byte loop is not vectorised).
        any.copy_from_slice(&occ[..px]);
        for plane in occ.chunks_exact(px).skip(1) {
            let (a16, a_rest) = any.as_chunks_mut::<16>();
            let (p16, p_rest) = plane.as_chunks::<16>();
            for (a, o) in a16.iter_mut().zip(p16) {
                *a = (u128::from_ne_bytes(*a) | u128::from_ne_bytes(*o)).to_ne_bytes();
            }
            for (a, &o) in a_rest.iter_mut().zip(p_rest) {
                *a |= o;
            }
        }
        // A u32 word is the 4 pixels of one block row (grid rows are 4-aligned: 128 pixels).
        blocks.fill(!size.is_multiple_of(BLOCK));
        if size.is_multiple_of(BLOCK) {
            for (row, line) in any.chunks_exact(size).enumerate() {
                let flags = &mut blocks[(row / BLOCK) * blocks_per_row..][..blocks_per_row];
                for (flag, word) in flags.iter_mut().zip(line.chunks_exact(BLOCK)) {
                    *flag |= u32::from_ne_bytes(word.try_into().expect("4 bytes")) != 0;
                }
            }
        }
        if !blocks.iter().any(|&x| x) {
            continue;
        }
        // The occupied pixels' bounding box in ego metres, widened by the corridor's half
        // width and a pixel: a station whose point lies outside cannot reach it (one cheap
        // test before the pixel arithmetic).
        let (mut r_lo, mut r_hi, mut c_lo, mut c_hi) = (size, 0, size, 0);
        for (bi, _) in blocks.iter().enumerate().filter(|(_, b)| **b) {
            let (br, bc) = (bi / blocks_per_row * BLOCK, bi % blocks_per_row * BLOCK);
            (r_lo, r_hi) = (r_lo.min(br), r_hi.max(br + BLOCK - 1));
            (c_lo, c_hi) = (c_lo.min(bc), c_hi.max(bc + BLOCK - 1));
        }
        let reach = 0.5 * (params.n_lateral as f32 - 1.0) * problems[g].lateral_spacing_m
            + 2.0 / params.pixels_per_m;
        let x_of = |row: usize| (params.sdc_row - row as f32) / params.pixels_per_m;
        let y_of = |col: usize| (params.sdc_col - col as f32) / params.pixels_per_m;
        let (x_lo, x_hi) = (x_of(r_hi) - reach, x_of(r_lo) + reach);
        let (y_lo, y_hi) = (y_of(c_hi) - reach, y_of(c_lo) + reach);
        let spacing = problems[g].lateral_spacing_m;
        offsets.clear();
        offsets.extend((0..params.n_lateral).map(|j| lateral_offset(params, spacing, j)));
        let (d_first, d_last) = (offsets[0], offsets[d_n - 1]);
        for (i, gi) in geo.iter().enumerate() {
            if gi[0] < x_lo || gi[0] > x_hi || gi[1] < y_lo || gi[1] > y_hi {
                continue;
            }
            let line = PixelLine::new(params, gi);
            let rows = [d_first, d_last].map(|d| line.row(d));
            let cols = [d_first, d_last].map(|d| line.col(d));
            if outside(rows[0], rows[1]) || outside(cols[0], cols[1]) {
                continue;
            }
            let clamp = |v: f32| v.clamp(0.0, sizef - 1.0) as usize;
            let (r0, r1) = (clamp(rows[0].min(rows[1])), clamp(rows[0].max(rows[1])));
            let (c0, c1) = (clamp(cols[0].min(cols[1])), clamp(cols[0].max(cols[1])));
            let near = (r0 / BLOCK..=r1 / BLOCK)
                .any(|r| (c0 / BLOCK..=c1 / BLOCK).any(|c| blocks[r * blocks_per_row + c]));
            // Then the pixels of the bounding box themselves (a handful).
            if !near
                || !(r0..=r1).any(|r| any[r * size + c0..=r * size + c1].iter().any(|&a| a != 0))
            {
                continue;
            }
            let mut sums = [0u32; MAX_FRAMES];
            let mut occupied = false;
            // Neighbouring cells (0.13 m) mostly share a pixel (0.625 m): its six values are
            // read once per run of cells (integer sums, so the total is the same).
            let mut last = (usize::MAX, [0u32; MAX_FRAMES]);
            for &d in offsets.iter() {
                let (row, col) = (line.row(d), line.col(d));
                if !(row >= 0.0 && row < sizef && col >= 0.0 && col < sizef) {
                    continue;
                }
                // In range, so the i32 conversion (one instruction; usize's is several) is
                // exact.
                let pix = row as i32 as usize * size + col as i32 as usize;
                if pix != last.0 {
                    last.0 = pix;
                    if any[pix] != 0 {
                        for (f, v) in last.1.iter_mut().enumerate().take(f_n) {
                            *v = u32::from(occ[f * px + pix]);
                        }
                    } else {
                        last.1 = [0; MAX_FRAMES];
                    }
                }
                if any[pix] != 0 {
                    occupied = true;
                    for (s, v) in sums.iter_mut().zip(&last.1) {
                        *s += v;
                    }
                }
            }
            if occupied {
                for (f, s) in sums.iter().enumerate().take(f_n) {
                    out[f * s_n + i] = *s as f32 / 255.0;
                }
            }
        }
    }
}
