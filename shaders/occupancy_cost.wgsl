// occupancy_cost: per problem and frame, the exclusive prefix sums P(n), Q(n) of the column
// masses and the next confident station N(n) (first i >= n with C(i) > epsilon, S if none),
// n = 0..S. Dispatch (ceil(n_problems * F / WG_SIZE), 1, 1): one invocation per (problem,
// frame), sequential scans in the CPU twin's order (refine::cpu::occupancy_cost), so N is
// bit-exact and P, Q agree up to fused multiply-adds.

@group(0) @binding(0) var<uniform> params: FrenetParams;
@group(0) @binding(1) var<storage, read_write> mass: array<f32>;
@group(0) @binding(2) var<storage, read_write> pq: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> next: array<u32>;

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let f_n = params.n_frames;
    if (gid.x >= params.n_problems * f_n) {
        return;
    }
    let b = gid.x / f_n;
    let f = gid.x % f_n;
    let s_n = params.n_stations;
    let g = (params.problem_offset + b) * f_n + f;
    let c0 = g * s_n;
    let o = g * (s_n + 1u);
    var p = 0.0;
    var q = 0.0;
    pq[o] = vec2<f32>(0.0, 0.0);
    for (var i = 0u; i < s_n; i++) {
        let m = mass[c0 + i];
        p += m;
        q += (f32(i) * params.station_spacing_m) * m;
        pq[o + i + 1u] = vec2<f32>(p, q);
    }
    next[o + s_n] = s_n;
    var nx = s_n;
    for (var k = 0u; k < s_n; k++) {
        let i = s_n - 1u - k;
        if (mass[c0 + i] > params.epsilon) {
            nx = i;
        }
        next[o + i] = nx;
    }
}
