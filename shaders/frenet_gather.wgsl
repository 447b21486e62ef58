// frenet_gather: occupancy (network layout) -> class-weighted c_ogm on the Frenet grid.
// Dispatch (ceil(S*D / WG_SIZE), F, n_problems); mirrors refine::cpu::frenet_gather.
// All storage is read_write: the occupancy may live in a burn-pooled buffer shared with outputs.

@group(0) @binding(0) var<uniform> params: FrenetParams;
@group(0) @binding(1) var<storage, read_write> geometry: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> occupancy: array<f32>;
@group(0) @binding(3) var<storage, read_write> current: array<f32>;
@group(0) @binding(4) var<storage, read_write> c_ogm: array<f32>;

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n_cells = params.n_stations * params.n_lateral;
    let cell = gid.x;
    let f = gid.y;
    let b = gid.z;
    if (cell >= n_cells || f >= params.n_frames || b >= params.n_problems) {
        return;
    }
    let i = cell / params.n_lateral;
    let j = cell % params.n_lateral;
    let g = geometry[(params.problem_offset + b) * params.n_stations + i];
    let d = lateral_offset(params, j);
    let x = g.x - d * g.w;
    let y = g.y + d * g.z;
    let pix = pixel_of(params, x, y);
    var c = 0.0;
    if (pix >= 0) {
        let px = params.grid_size * params.grid_size;
        let p = u32(pix);
        if (f == 0u) {
            for (var u = 0u; u < N_CURRENT_CLASSES; u++) {
                c += params.class_weights[u] * current[(b * N_CURRENT_CLASSES + u) * px + p];
            }
        } else {
            for (var u = 0u; u < N_CLASSES; u++) {
                c += params.class_weights[u] * occupancy[((b * N_CLASSES + u) * N_PRED_FRAMES + f - 1u) * px + p];
            }
        }
    }
    c_ogm[((b * params.n_frames + f) * params.n_stations + i) * params.n_lateral + j] = c;
}
