// occupancy_cost: column mass C(i), s_safe, prefix sums (P, Q) per problem and frame.
// Dispatch (F, n_problems, 1), one workgroup each; mirrors refine::cpu::occupancy_cost.
// Column sums are parallel over stations (same j order as the twin); the scan is one thread,
// so i_safe is bit-exact with the twin.

@group(0) @binding(0) var<uniform> params: FrenetParams;
@group(0) @binding(1) var<storage, read_write> c_ogm: array<f32>;
@group(0) @binding(2) var<storage, read_write> pq: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> i_safe: array<u32>;
@group(0) @binding(4) var<storage, read_write> flags: array<u32>;

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let f = wid.x;
    let b = wid.y;
    // Uniform per workgroup, so the barriers below stay in uniform control flow.
    if (b >= params.n_problems || f >= params.n_frames) {
        return;
    }
    let s_n = params.n_stations;
    let d_n = params.n_lateral;
    let grid = (b * params.n_frames + f) * s_n * d_n;
    let g = (params.problem_offset + b) * params.n_frames + f;
    let out = g * (s_n + 1u);
    // Column masses, parked in the P slots.
    for (var i = lid; i < s_n; i += WG_SIZE) {
        var c = 0.0;
        for (var j = 0u; j < d_n; j++) {
            c += c_ogm[grid + i * d_n + j];
        }
        pq[out + i + 1u] = vec2<f32>(c, 0.0);
    }
    storageBarrier();
    workgroupBarrier();
    if (lid != 0u) {
        return;
    }
    var first = s_n;
    var finite = true;
    for (var i = 0u; i < s_n; i++) {
        let c = pq[out + i + 1u].x;
        if (is_nonfinite(c)) {
            finite = false;
        }
        if (first == s_n && c > params.epsilon) {
            first = i;
        }
    }
    if (!finite) {
        for (var n = 0u; n <= s_n; n++) {
            pq[out + n] = vec2<f32>(0.0, 0.0);
        }
        i_safe[g] = s_n;
        flags[g] = 1u;
        return;
    }
    var p = 0.0;
    var q = 0.0;
    pq[out] = vec2<f32>(0.0, 0.0);
    for (var i = 0u; i < s_n; i++) {
        let c = pq[out + i + 1u].x;
        let m = select(0.0, c, i >= first);
        p += m;
        q += (f32(i) * params.station_spacing_m) * m;
        pq[out + i + 1u] = vec2<f32>(p, q);
    }
    i_safe[g] = first;
    flags[g] = 0u;
}
