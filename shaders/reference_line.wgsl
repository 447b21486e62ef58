// reference_line: the S + 2 uploaded samples of each problem's reference line (one station
// before the first, the S stations, one after the last) -> the (x, y, t_x, t_y) station
// geometry frenet_gather reads. The tangent of station i is refine::frenet::station_tangent of
// its neighbours: (next - prev) / |next - prev|, or (1, 0) where they coincide, the same f32
// operations in the same order as the host (the GPU may fuse the multiply-add of the squared
// length). Uploading the points alone halves the geometry bytes.
// Dispatch (ceil(S / WG_SIZE), n_problems, 1). All storage is read_write.

@group(0) @binding(0) var<uniform> params: FrenetParams;
@group(0) @binding(1) var<storage, read_write> points: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> geometry: array<vec4<f32>>;

@compute @workgroup_size(WG_SIZE)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let b = gid.y;
    if (i >= params.n_stations || b >= params.n_problems) {
        return;
    }
    let s_n = params.n_stations;
    let g = params.problem_offset + b;
    let o = g * (s_n + 2u) + i;
    let prev = points[o];
    let here = points[o + 1u];
    let next = points[o + 2u];
    let vx = next.x - prev.x;
    let vy = next.y - prev.y;
    let n = sqrt(vx * vx + vy * vy);
    var t = vec2<f32>(1.0, 0.0);
    if (n > 0.0) {
        t = vec2<f32>(vx / n, vy / n);
    }
    geometry[g * s_n + i] = vec4<f32>(here.x, here.y, t.x, t.y);
}
