//! From [`Sample`]s (the cache's records) to the network's flat host buffers
//! ([`HostInput`], [`HostTargets`]): channel layouts, the occluded-class union, the flow sum
//! over classes, and the input scaling of vector features.
//!
//! Vector features are scaled so that the LSTMs and MLPs see values of order one: positions
//! by [`POSITION_SCALE`] (metres → units of 20 m) and speeds by [`SPEED_SCALE`]. The ego state
//! is not scaled: the planning head integrates actions from the true speed and heading.

use crate::features::Sample;
use crate::features::frame::wrap_angle;
use crate::features::route::RefRoute;
use crate::features::vectors::{AGENT_FEATURES, AGENT_TYPES, LANE_FEATURES};

use super::ModelError;
use super::config::{HISTORY_FLOW_CHANNELS, InputConfig};
use super::input::{HostBatch, HostInput, HostTargets};

/// Metres → network units for vector positions (agents, lanes, crosswalks).
pub const POSITION_SCALE: f32 = 0.05;
/// m/s → network units for vector speeds (agent velocities, lane speed limits).
pub const SPEED_SCALE: f32 = 0.1;
/// Grid cells → network units for the history-flow channels: 16 cells (10 m in the 1 s the
/// flow spans, 10 m/s) become 1.
pub const HISTORY_FLOW_SCALE: f32 = 1.0 / 16.0;
/// Features per agent step fed to the network: x, y, vx, vy, heading, type one-hot (4),
/// length, width.
pub const NETWORK_AGENT_FEATURES: usize = AGENT_FEATURES + AGENT_TYPES + 2;

fn mismatch(name: &'static str, expected: usize, got: usize) -> ModelError {
    ModelError::Shape { name, expected: format!("{expected} (from the model config)"), got }
}

/// Checks that the samples' feature layout is the one `cfg` expects.
fn check_layout(s: &Sample, cfg: &InputConfig) -> Result<(), ModelError> {
    let grid_ok = s.history.height == cfg.grid && s.history.width == cfg.grid;
    if !grid_ok {
        return Err(mismatch("visual grid", cfg.grid, s.history.height));
    }
    if s.observed.height != cfg.output_grid {
        return Err(mismatch("occupancy grid", cfg.output_grid, s.observed.height));
    }
    let flow_channels = if cfg.history_flow {
        if s.history_flow.planes * 2 != HISTORY_FLOW_CHANNELS
            || s.history_flow.height != cfg.grid
            || s.history_flow.width != cfg.grid
        {
            return Err(mismatch(
                "history-flow channels",
                HISTORY_FLOW_CHANNELS,
                s.history_flow.planes * 2,
            ));
        }
        HISTORY_FLOW_CHANNELS
    } else {
        0
    };
    let visual = s.history.planes + s.roadgraph.planes + flow_channels;
    if visual != cfg.visual_channels {
        return Err(mismatch("visual_channels", cfg.visual_channels, visual));
    }
    if cfg.agent_features != NETWORK_AGENT_FEATURES {
        return Err(mismatch("agent_features", NETWORK_AGENT_FEATURES, cfg.agent_features));
    }
    if cfg.lane_features != LANE_FEATURES {
        return Err(mismatch("lane_features", LANE_FEATURES, cfg.lane_features));
    }
    let agents = s.agents.valid.len() / cfg.history_steps.max(1);
    if agents != cfg.agents || s.agents.valid.len() != cfg.agents * cfg.history_steps {
        return Err(mismatch(
            "agents x history steps",
            cfg.agents * cfg.history_steps,
            s.agents.valid.len(),
        ));
    }
    if s.lanes.valid.len() != cfg.route_lanes * cfg.lane_points {
        return Err(mismatch(
            "route lane points",
            cfg.route_lanes * cfg.lane_points,
            s.lanes.valid.len(),
        ));
    }
    // Crosswalk validity is per crosswalk; its points are all present when it is.
    if s.crosswalks.valid.len() != cfg.crosswalks
        || s.crosswalks.points.len() != cfg.crosswalks * cfg.crosswalk_points * 3
    {
        return Err(mismatch("crosswalks", cfg.crosswalks, s.crosswalks.valid.len()));
    }
    if s.observed.planes != cfg.occupancy_frames * 3 {
        return Err(mismatch(
            "occupancy frames x 3 classes",
            cfg.occupancy_frames * 3,
            s.observed.planes,
        ));
    }
    if s.ego_future_valid.len() != cfg.future_steps {
        return Err(mismatch("future steps", cfg.future_steps, s.ego_future_valid.len()));
    }
    Ok(())
}

/// The ego's current (x, y, heading, vx, vy) in the ego frame (the last history step of
/// agent 0, the SDC).
pub fn ego_state(s: &Sample, cfg: &InputConfig) -> [f32; 5] {
    let t = cfg.history_steps - 1;
    let o = t * AGENT_FEATURES;
    let st = &s.agents.states[o..o + AGENT_FEATURES];
    [st[0], st[1], st[4], st[2], st[3]]
}

/// Appends the history flow as channels `[class][dx, dy][H][W]`, scaled by
/// [`HISTORY_FLOW_SCALE`] (the cache stores it sparse, `[class][cell][dx, dy]`).
fn push_history_flow(s: &Sample, visual: &mut Vec<f32>) {
    let f = &s.history_flow;
    let n = f.height * f.width;
    let start = visual.len();
    visual.resize(start + f.planes * 2 * n, 0.0);
    let out = &mut visual[start..];
    for (&c, d) in f.cells.iter().zip(&f.dxdy) {
        let (plane, cell) = (c as usize / n, c as usize % n);
        if plane < f.planes {
            out[(plane * 2) * n + cell] = f32::from(d[0]) * HISTORY_FLOW_SCALE;
            out[(plane * 2 + 1) * n + cell] = f32::from(d[1]) * HISTORY_FLOW_SCALE;
        }
    }
}

fn push_inputs(s: &Sample, cfg: &InputConfig, hi: &mut HostInput) {
    hi.visual.extend(s.history_without_ego());
    hi.visual.extend(s.roadgraph.to_f32());
    if cfg.history_flow {
        push_history_flow(s, &mut hi.visual);
    }
    for a in 0..cfg.agents {
        let types = &s.agents.types[a * AGENT_TYPES..(a + 1) * AGENT_TYPES];
        let size = &s.agents.size[a * 2..a * 2 + 2];
        for t in 0..cfg.history_steps {
            let i = a * cfg.history_steps + t;
            let st = &s.agents.states[i * AGENT_FEATURES..(i + 1) * AGENT_FEATURES];
            hi.agents.extend([
                st[0] * POSITION_SCALE,
                st[1] * POSITION_SCALE,
                st[2] * SPEED_SCALE,
                st[3] * SPEED_SCALE,
                st[4],
            ]);
            hi.agents.extend(types.iter().map(|&v| f32::from(v)));
            hi.agents.extend(size.iter().map(|&v| v * POSITION_SCALE));
            hi.agents_mask.push(f32::from(s.agents.valid[i]));
        }
    }
    for p in s.lanes.points.chunks_exact(LANE_FEATURES) {
        for (f, &v) in p.iter().enumerate() {
            hi.lanes.push(match f {
                0 | 1 | 3 | 4 | 6 | 7 => v * POSITION_SCALE,
                9 => v * SPEED_SCALE,
                _ => v,
            });
        }
    }
    hi.lanes_mask.extend(s.lanes.valid.iter().map(|&v| f32::from(v)));
    for p in s.crosswalks.points.chunks_exact(3) {
        hi.crosswalks.extend([p[0] * POSITION_SCALE, p[1] * POSITION_SCALE, p[2]]);
    }
    for &v in &s.crosswalks.valid {
        hi.crosswalks_mask.extend(std::iter::repeat_n(f32::from(v), cfg.crosswalk_points));
    }
    let ego = ego_state(s, cfg);
    hi.ego_state.extend(ego);
    let (stations, offset) = route_stations(&s.route, [ego[0], ego[1]], cfg);
    hi.route.extend(stations.iter().flatten());
    hi.route_offset.push(offset);
}

/// The reference route as `plan.frame = "route"` reads it: `cfg.route_points` stations
/// (x, y, heading, ego frame) every `cfg.route_step_m` from the SDC's own station, linearly
/// interpolated between the route's (0.1 m) stations and continued straight along its last
/// tangent past its end (the cache crops the route `stations_ahead` ahead, 100 m, which a fast
/// SDC passes within 5 s); and `ego`'s signed lateral offset from the first station, m (left
/// positive). A route of fewer than two stations (the cache keeps none for a scene whose
/// route failed) becomes the straight line along the SDC's heading, offset 0.
pub fn route_stations(route: &RefRoute, ego: [f32; 2], cfg: &InputConfig) -> (Vec<[f32; 3]>, f32) {
    let n = route.len().min(route.y.len()).min(route.yaw.len());
    let spacing = route.spacing_m;
    if n < 2 || !(spacing.is_finite() && spacing > 0.0) {
        let line = (0..cfg.route_points).map(|j| [j as f32 * cfg.route_step_m, 0.0, 0.0]);
        return (line.collect(), 0.0);
    }
    let (x, y, yaw) = (&route.x, &route.y, &route.yaw);
    let e = (route.ego_index as usize).min(n - 1);
    let last = n - 1;
    let (tx, ty) = (x[last] - x[last - 1], y[last] - y[last - 1]);
    let norm = (tx * tx + ty * ty).sqrt();
    let (tx, ty) =
        if norm > 0.0 { (tx / norm, ty / norm) } else { (yaw[last].cos(), yaw[last].sin()) };
    let stations = (0..cfg.route_points)
        .map(|j| {
            let u = e as f32 + j as f32 * cfg.route_step_m / spacing;
            if u >= last as f32 {
                let beyond = (u - last as f32) * spacing;
                return [x[last] + tx * beyond, y[last] + ty * beyond, yaw[last]];
            }
            let i = u.floor() as usize;
            let f = u - i as f32;
            let turn = wrap_angle(f64::from(yaw[i + 1] - yaw[i])) as f32;
            [x[i] + f * (x[i + 1] - x[i]), y[i] + f * (y[i + 1] - y[i]), yaw[i] + f * turn]
        })
        .collect();
    let offset = -(ego[0] - x[e]) * yaw[e].sin() + (ego[1] - y[e]) * yaw[e].cos();
    (stations, offset)
}

fn push_targets(s: &Sample, cfg: &InputConfig, ht: &mut HostTargets) {
    let frames = cfg.occupancy_frames;
    let n = s.observed.plane_len();
    let observed = s.observed.to_f32();
    let occluded = s.occluded.to_f32();
    // Classes 0..2: observed vehicle, pedestrian, cyclist; class 3: occluded agents of any class.
    for c in 0..3 {
        for k in 0..frames {
            let p = k * 3 + c;
            ht.occupancy.extend_from_slice(&observed[p * n..(p + 1) * n]);
        }
    }
    for k in 0..frames {
        let union = (0..3).fold(vec![0.0f32; n], |mut acc, c| {
            let p = k * 3 + c;
            for (a, &o) in acc.iter_mut().zip(&occluded[p * n..(p + 1) * n]) {
                *a = a.max(o);
            }
            acc
        });
        ht.occupancy.extend(union);
    }
    ht.ego_mask.extend(s.ego_future_mask.to_f32());
    // Flow target: the backward flow summed over classes (as the published loss does), as
    // [2][K][H][W].
    let dense = s.flow.to_dense();
    let mut flow = vec![0.0f32; 2 * frames * n];
    for k in 0..frames {
        for c in 0..3 {
            let p = k * 3 + c;
            for cell in 0..n {
                let i = (p * n + cell) * 2;
                flow[k * n + cell] += dense[i];
                flow[(frames + k) * n + cell] += dense[i + 1];
            }
        }
    }
    ht.flow.extend(flow);
    ht.ego_future.extend_from_slice(&s.ego_future);
    ht.ego_future_valid.extend(s.ego_future_valid.iter().map(|&v| f32::from(v)));
}

/// The network inputs of a batch of samples.
pub fn host_input(samples: &[&Sample], cfg: &InputConfig) -> Result<HostInput, ModelError> {
    let mut hi = HostInput { batch: samples.len(), ..HostInput::default() };
    for s in samples {
        check_layout(s, cfg)?;
        push_inputs(s, cfg, &mut hi);
    }
    Ok(hi)
}

/// The network inputs and training targets of a batch of samples, as one [`HostBatch`].
pub fn training_batch(samples: &[&Sample], cfg: &InputConfig) -> Result<HostBatch, ModelError> {
    host_batch(samples, cfg).map(|(input, targets)| HostBatch { input, targets })
}

/// The network inputs and training targets of a batch of samples.
pub fn host_batch(
    samples: &[&Sample],
    cfg: &InputConfig,
) -> Result<(HostInput, HostTargets), ModelError> {
    let hi = host_input(samples, cfg)?;
    let mut ht = HostTargets { batch: samples.len(), ..HostTargets::default() };
    for s in samples {
        push_targets(s, cfg, &mut ht);
    }
    Ok((hi, ht))
}
