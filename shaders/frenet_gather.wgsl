// frenet_gather: stage-2 occupancy (u8, packed four per u32) -> the corridor's column masses
// C_f(i) = sum over the D lateral cells of the occupancy at the nearest pixel, / 255.
// Dispatch (ceil(S / WG_SIZE), n_problems, 1): one invocation per station and problem, all six
// frames at once (the pixel is the same). Integer sums, so the CPU twin
// (refine::cpu::frenet_gather) agrees bit for bit. All storage is read_write (it may alias a
// burn-pooled buffer).

@group(0) @binding(0) var<uniform> params: FrenetParams;
@group(0) @binding(1) var<storage, read_write> problems: array<GnProblem>;
@group(0) @binding(2) var<storage, read_write> geometry: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> occupancy: array<u32>;
@group(0) @binding(4) var<storage, read_write> mass: array<f32>;

const MAX_FRAMES: u32 = 8u;

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let b = gid.y;
    if (i >= params.n_stations || b >= params.n_problems) {
        return;
    }
    let s_n = params.n_stations;
    let f_n = min(params.n_frames, MAX_FRAMES);
    let g = params.problem_offset + b;
    let prob = problems[g];
    var sums: array<u32, 8>;
    if (prob.status == 0u) {
        let geo = geometry[g * s_n + i];
        let px = params.grid_size * params.grid_size;
        let size = f32(params.grid_size);
        // Row and column of r_i + d·n_i as functions of d (refine::cpu::frenet_gather::PixelLine).
        let row0 = params.sdc_row + 0.5 - params.pixels_per_m * geo.x;
        let row_per_m = params.pixels_per_m * geo.w;
        let col0 = params.sdc_col + 0.5 - params.pixels_per_m * geo.y;
        let col_per_m = params.pixels_per_m * geo.z;
        for (var j = 0u; j < params.n_lateral; j++) {
            let d = lateral_offset(params, prob.lateral_spacing_m, j);
            let row = floor(row0 + row_per_m * d);
            let col = floor(col0 - col_per_m * d);
            if (!(row >= 0.0 && row < size && col >= 0.0 && col < size)) {
                continue;
            }
            let p = u32(row) * params.grid_size + u32(col);
            for (var f = 0u; f < f_n; f++) {
                let byte = (b * f_n + f) * px + p;
                sums[f] += (occupancy[byte / 4u] >> (8u * (byte % 4u))) & 0xffu;
            }
        }
    }
    for (var f = 0u; f < f_n; f++) {
        mass[(g * f_n + f) * s_n + i] = f32(sums[f]) / 255.0;
    }
}
