// stage2_occupancy: the network's outputs, read in place from burn's buffers, -> the
// refiner's u8 occupancy grid [n][6][H][W] (packed four per u32, the layout frenet_gather
// reads): frame 0 the current observed occupancy (255 where any class is in the network's
// visual input now), frames 1..5 the published post-processing of the prediction (flow warp,
// vehicle + occluded threshold, x gain for pedestrians and cyclists present now, clamp,
// floor), zero under the SDC's own box. The CPU twin is eval::stage2::stage2_occupancy; every
// helper below mirrors the Rust function of the same name, operation for operation (Rust's
// NaN semantics included), so the two differ only where the GPU fuses a multiply-add.
//
// Phase 0, dispatch (n_problems, 1, 1): one workgroup per problem sets problems[g].present
// (bit c: class c occupies some cell of the current frame).
// Phase 1, dispatch (ceil(6 H W / 4 / WG_SIZE), n_problems, 1): one invocation per output word.
// All storage is read_write (burn packs tensors into shared buffers).

@group(0) @binding(0) var<uniform> params: Stage2Params;
@group(0) @binding(1) var<storage, read_write> problems: array<Stage2Problem>;
@group(0) @binding(2) var<storage, read_write> ego_bits: array<u32>;
@group(0) @binding(3) var<storage, read_write> occupancy: array<f32>;
@group(0) @binding(4) var<storage, read_write> flow: array<f32>;
@group(0) @binding(5) var<storage, read_write> current: array<f32>;
@group(0) @binding(6) var<storage, read_write> grid: array<u32>;

const N_PRED: u32 = 5u;
const N_OUT_FRAMES: u32 = 6u;

var<workgroup> present_bits: atomic<u32>;

// Class c of the current frame at `cell`: channel current_channel + c of the bound planes.
fn current_at(sample: u32, c: u32, cell: u32) -> f32 {
    let n = params.grid_size * params.grid_size;
    return current[(sample * params.n_channels + params.current_channel + c) * n + cell];
}

// Whether the cell is outside the SDC's own box at the current step.
fn free(prob: Stage2Problem, cell: u32) -> bool {
    let row = cell / params.grid_size;
    let col = cell % params.grid_size;
    if (row < prob.ego_row0 || row >= prob.ego_row0 + prob.ego_rows || col < prob.ego_col0
        || col >= prob.ego_col0 + prob.ego_cols) {
        return true;
    }
    let bit = (row - prob.ego_row0) * prob.ego_cols + (col - prob.ego_col0);
    return ((ego_bits[prob.ego_bits + bit / 32u] >> (bit % 32u)) & 1u) == 0u;
}

// The warp origin of class c at frame t (0..5): the current frame for t = 0, else the
// unwarped prediction of frame t - 1; 0 outside the grid (padded by 2, as the metric's).
// Mirrors the `at` closure of metrics::occupancy::flow_warp_at.
fn origin_at(sample: u32, c: u32, t: u32, r: u32, q: u32) -> f32 {
    let size = params.grid_size;
    if (r < 2u || q < 2u || r >= size + 2u || q >= size + 2u) {
        return 0.0;
    }
    let cell = (r - 2u) * size + (q - 2u);
    if (t == 0u) {
        return current_at(sample, c, cell);
    }
    let n = size * size;
    return occupancy[((sample * 4u + c) * N_PRED + t - 1u) * n + cell];
}

// f32 -> index as Rust's `as usize` after the clamp: NaN is 0.
fn to_index(x: f32) -> u32 {
    if (is_nan(x)) {
        return 0u;
    }
    return u32(x);
}

// metrics::occupancy::flow_warp_at: bilinear sample of the origin at (row, col) + flow.
fn flow_warp_at(sample: u32, c: u32, t: u32, cell: u32) -> f32 {
    let size = params.grid_size;
    let n = size * size;
    let row = cell / size;
    let col = cell % size;
    let base = sample * 2u * N_PRED;
    let dx = flow[(base + t) * n + cell];
    let dy = flow[(base + N_PRED + t) * n + cell];
    let pw = f32(size + 4u);
    let qx = f32(col) + dx + 2.0;
    let qy = f32(row) + dy + 2.0;
    let fx = rust_clamp(floor(qx), 0.0, pw - 2.0);
    let fy = rust_clamp(floor(qy), 0.0, pw - 2.0);
    let ax = rust_clamp(qx - fx, 0.0, 1.0);
    let ay = rust_clamp(qy - fy, 0.0, 1.0);
    let x0 = to_index(fx);
    let y0 = to_index(fy);
    let a00 = origin_at(sample, c, t, y0, x0);
    let a01 = origin_at(sample, c, t, y0, x0 + 1u);
    let a10 = origin_at(sample, c, t, y0 + 1u, x0);
    let a11 = origin_at(sample, c, t, y0 + 1u, x0 + 1u);
    let top = a00 + ax * (a01 - a00);
    let bot = a10 + ax * (a11 - a10);
    return top + ay * (bot - top);
}

// eval::stage2's `warped`: p times the clamped warp factor, where the model predicts flow and
// p is not zero.
fn warped(sample: u32, c: u32, t: u32, cell: u32, p: f32) -> f32 {
    if (params.flow_warp == 0u || p == 0.0) {
        return p;
    }
    return p * rust_clamp(flow_warp_at(sample, c, t, cell), 0.0, 1.0);
}

// eval::stage2's `to_u8`: round half away from zero of x·255 (x in [0, 1]), NaN -> 255.
fn to_u8(o: f32) -> u32 {
    if (is_nan(o)) {
        return 255u;
    }
    let y = rust_clamp(o, 0.0, 1.0) * 255.0;
    let f = floor(y);
    var r = f;
    if (y - f >= 0.5) {
        r = f + 1.0;
    }
    return u32(r);
}

// eval::stage2::predicted_cell: predicted frame t (0..5) at `cell`.
fn predicted_cell(prob: Stage2Problem, t: u32, cell: u32) -> u32 {
    let n = params.grid_size * params.grid_size;
    let s = prob.sample;
    let p0_raw = occupancy[((s * 4u + 0u) * N_PRED + t) * n + cell];
    let p3 = occupancy[((s * 4u + 3u) * N_PRED + t) * n + cell];
    var p0 = p0_raw;
    if (rust_min(p0_raw + p3, 1.0) >= params.threshold) {
        p0 = warped(s, 0u, t, cell, p0_raw);
    }
    let v = rust_clamp(p0 + p3, 0.0, 1.0);
    var x = 0.0;
    if (v >= params.threshold) {
        x = v;
    }
    for (var c = 1u; c < 3u; c++) {
        if (((prob.present >> c) & 1u) != 0u) {
            var pc = occupancy[((s * 4u + c) * N_PRED + t) * n + cell];
            if (rust_min(params.vru_gain * pc, 1.0) >= params.floor) {
                pc = warped(s, c, t, cell, pc);
            }
            x += params.vru_gain * pc;
        }
    }
    x = rust_clamp(x, 0.0, 1.0);
    if (x < params.floor) {
        return 0u;
    }
    return to_u8(x);
}

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let n = params.grid_size * params.grid_size;
    if (params.phase == 0u) {
        let b = wid.x;
        if (b >= params.n_problems) {
            return;
        }
        let g = params.problem_offset + b;
        let sample = problems[g].sample;
        if (lid.x == 0u) {
            atomicStore(&present_bits, 0u);
        }
        workgroupBarrier();
        var bits = 0u;
        for (var cell = lid.x; cell < n; cell += WG_SIZE) {
            for (var c = 0u; c < 3u; c++) {
                if (current_at(sample, c, cell) > 0.0) {
                    bits |= 1u << c;
                }
            }
        }
        if (bits != 0u) {
            atomicOr(&present_bits, bits);
        }
        workgroupBarrier();
        if (lid.x == 0u) {
            problems[g].present = atomicLoad(&present_bits);
        }
        return;
    }
    let words = N_OUT_FRAMES * n / 4u;
    let w = gid.x;
    let b = gid.y;
    if (w >= words || b >= params.n_problems) {
        return;
    }
    let prob = problems[params.problem_offset + b];
    let f = (4u * w) / n;
    let cell0 = (4u * w) % n;
    var word = 0u;
    for (var k = 0u; k < 4u; k++) {
        let cell = cell0 + k;
        var v = 0u;
        if (f == 0u) {
            for (var c = 0u; c < 3u; c++) {
                if (current_at(prob.sample, c, cell) > 0.0) {
                    v = 255u;
                }
            }
        } else if (free(prob, cell)) {
            v = predicted_cell(prob, f - 1u, cell);
        }
        word |= v << (8u * k);
    }
    grid[b * words + w] = word;
}
