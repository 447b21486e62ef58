//! Waymo-exact box-sampling rasteriser: occupancy, backward flow and ego masks.
//!
//! Follows the official `occupancy_flow_renderer.py` / `occupancy_flow_grids.py` (rules in
//! `WOMD-AND-METRICS.md` §3.2): float32 arithmetic throughout, each box sampled with
//! 48 × 16 points edge to edge, `round` half to even, a cell occupied if any valid in-grid
//! point lands in it. An agent is **observed** if valid at any history step, **occluded** if
//! valid later but never in the history. Flow is backward: at a point drawn at step t it is the
//! grid position at t − Δ minus the position at t (Δ = `waypoint_steps`), averaged per cell.
//!
//! Plane layouts (all row-major, row = image y with 0 at the top, col = image x):
//! class order is vehicle, pedestrian, cyclist; `[t][class]` means plane = t·3 + class.

use crate::womd::proto::{Scenario, track::ObjectType};

use super::frame::EgoFrame;
use super::{FeatureConfig, GridConfig};

mod planes;
pub use planes::{BitPlanes, FlowPlanes};

/// Agent classes rendered, in plane order.
pub const CLASSES: [&str; 3] = ["vehicles", "pedestrians", "cyclists"];

/// Class index (0 vehicle, 1 pedestrian, 2 cyclist) of a WOMD object type; `None` for other.
pub fn class_of(object_type: ObjectType) -> Option<usize> {
    match object_type {
        ObjectType::TypeVehicle => Some(0),
        ObjectType::TypePedestrian => Some(1),
        ObjectType::TypeCyclist => Some(2),
        _ => None,
    }
}

/// One agent's box at one step in the Waymo grid frame (f32, m).
#[derive(Clone, Copy, Debug, Default)]
pub struct GridBox {
    /// Centre x (right of the SDC), m.
    pub x: f32,
    /// Centre y (ahead of the SDC), m.
    pub y: f32,
    /// Yaw in the grid frame, rad.
    pub yaw: f32,
    /// Length, m.
    pub length: f32,
    /// Width, m.
    pub width: f32,
    /// State valid.
    pub valid: bool,
}

/// Tracks transformed once into the grid frame: `boxes[track][step]`.
pub struct GridTracks {
    /// Per track, per step.
    pub boxes: Vec<Vec<GridBox>>,
    /// Class per track (None = not rendered).
    pub class: Vec<Option<usize>>,
    /// Valid at any history step (Waymo's "observed").
    pub observed: Vec<bool>,
    /// SDC track index.
    pub sdc: usize,
}

impl GridTracks {
    /// Transforms every track; `anchor` is the current step and `history` the history length.
    pub fn new(
        scenario: &Scenario,
        frame: &EgoFrame,
        sdc: usize,
        anchor: usize,
        history: usize,
    ) -> Self {
        let first = (anchor + 1).saturating_sub(history);
        let mut boxes = Vec::with_capacity(scenario.tracks.len());
        let mut class = Vec::with_capacity(scenario.tracks.len());
        let mut observed = Vec::with_capacity(scenario.tracks.len());
        for t in &scenario.tracks {
            let b: Vec<GridBox> = t
                .states
                .iter()
                .map(|s| {
                    if !s.valid() {
                        return GridBox::default();
                    }
                    let (x, y) = frame.to_grid_frame(s.center_x() as f32, s.center_y() as f32);
                    GridBox {
                        x,
                        y,
                        yaw: s.heading() + frame.grid_angle,
                        length: s.length(),
                        width: s.width(),
                        valid: true,
                    }
                })
                .collect();
            observed.push(b.iter().take(anchor + 1).skip(first).any(|b| b.valid));
            boxes.push(b);
            class.push(class_of(t.object_type()));
        }
        Self { boxes, class, observed, sdc }
    }

    fn get(&self, track: usize, step: usize) -> Option<&GridBox> {
        self.boxes[track].get(step).filter(|b| b.valid)
    }
}

/// Box sample offsets u_i = i/(n−1) − 0.5 (0 when n = 1), f32 like the official code.
fn offsets(n: usize) -> Vec<f32> {
    if n == 1 {
        return vec![0.0];
    }
    (0..n).map(|i| i as f32 / (n - 1) as f32 - 0.5).collect()
}

/// Round half to even (`tf.round`). Adding and subtracting 1.5·2²³ makes the FPU round to
/// an integer in its default nearest-even mode: exact for |x| < 2²², branch-free and much
/// faster than the libm call `round_ties_even` compiles to on baseline x86-64. Inputs are
/// clamped to ±2²¹ first: such coordinates (> 650 km away) are far outside any grid anyway.
#[inline(always)]
pub fn round_even(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x.clamp(-2_097_152.0, 2_097_152.0) + MAGIC) - MAGIC
}

/// Samples boxes into grid cells.
pub struct BoxSampler {
    u: Vec<f32>,
    v: Vec<f32>,
    ppm: f32,
    sdc_col: f32,
    sdc_row: f32,
    w: f32,
    h: f32,
    /// Scratch: (col, row) of each sample point, as rounded f32 grid coordinates.
    pts: Vec<(f32, f32)>,
    /// Scratch: sin θ·W·v_j and cos θ·W·v_j of the current box.
    sw: Vec<f32>,
    cw: Vec<f32>,
}

impl BoxSampler {
    /// A sampler for a grid.
    pub fn new(g: &GridConfig) -> Self {
        Self {
            u: offsets(g.points_per_side_length),
            v: offsets(g.points_per_side_width),
            ppm: g.pixels_per_meter,
            sdc_col: g.sdc_col as f32,
            sdc_row: g.sdc_row as f32,
            w: g.width as f32,
            h: g.height as f32,
            pts: Vec::new(),
            sw: Vec::new(),
            cw: Vec::new(),
        }
    }

    /// True when no point of the box can land in the grid (a cheap, conservative test).
    fn outside(&self, b: &GridBox) -> bool {
        let r = 0.5 * (b.length.abs() + b.width.abs()) * self.ppm + 2.0;
        let c = b.x * self.ppm + self.sdc_col;
        let rr = -b.y * self.ppm + self.sdc_row;
        c + r < 0.0 || c - r > self.w || rr + r < 0.0 || rr - r > self.h
    }

    /// Fills `self.pts` with the rounded grid coordinates of all sample points of `b`:
    /// point (i, j) = (cos θ·(L·u_i) − sin θ·(W·v_j) + x, sin θ·(L·u_i) + cos θ·(W·v_j) + y).
    fn sample(&mut self, b: &GridBox) {
        let (s, c) = b.yaw.sin_cos();
        let nv = self.v.len();
        // Per-width-offset terms, computed once per box (the same f32 operations as per point).
        self.sw.clear();
        self.cw.clear();
        for &v in &self.v {
            let wv = b.width * v;
            self.sw.push(s * wv);
            self.cw.push(c * wv);
        }
        self.pts.resize(self.u.len() * nv, (0.0, 0.0));
        let (ppm, sc, sr) = (self.ppm, self.sdc_col, self.sdc_row);
        for (i, &u) in self.u.iter().enumerate() {
            let lu = b.length * u;
            let (cu, su) = (c * lu, s * lu);
            let row_pts = &mut self.pts[i * nv..(i + 1) * nv];
            for ((p, &swj), &cwj) in row_pts.iter_mut().zip(&self.sw).zip(&self.cw) {
                let px = (cu - swj) + b.x;
                let py = (su + cwj) + b.y;
                *p = (round_even(px * ppm) + sc, round_even(-py * ppm) + sr);
            }
        }
    }

    /// True when some sample point of a valid box lands in the grid (the published rule for
    /// which neighbours enter the vector input).
    pub fn any_in_grid(&mut self, b: &GridBox) -> bool {
        if !b.valid || self.outside(b) {
            return false;
        }
        self.sample(b);
        self.pts.iter().any(|&p| self.in_grid(p))
    }

    fn in_grid(&self, (col, row): (f32, f32)) -> bool {
        col >= 0.0 && row >= 0.0 && col < self.w && row < self.h
    }
}

/// Where one step's render goes: class planes from `base` of the observed and the occluded
/// agents (`occ: None` sends the occluded ones to `obs` too), and the SDC's own plane.
struct Targets<'a> {
    obs: (&'a mut BitPlanes, usize),
    occ: Option<(&'a mut BitPlanes, usize)>,
    ego: Option<(&'a mut BitPlanes, usize)>,
}

/// Flow sums `[class][cell]` (sum dx, sum dy, points) with the list of touched cells, so a
/// step only pays for the cells it hits.
struct FlowCanvas {
    sums: Vec<(f32, f32, u32)>,
    touched: Vec<usize>,
}

impl FlowCanvas {
    fn new(hw: usize) -> Self {
        Self { sums: vec![(0.0, 0.0, 0); 3 * hw], touched: Vec::new() }
    }

    /// Calls `f(index, mean dx, mean dy)` for every touched cell and resets the canvas.
    fn drain(&mut self, mut f: impl FnMut(usize, f32, f32)) {
        self.touched.sort_unstable();
        for &i in &self.touched {
            let (sx, sy, n) = self.sums[i];
            f(i, sx / n as f32, sy / n as f32);
            self.sums[i] = (0.0, 0.0, 0);
        }
        self.touched.clear();
    }
}

/// Renders step `s` into `t`; with `flow`, also accumulates the backward flow from `s − Δ`.
fn render_step(
    tracks: &GridTracks,
    sampler: &mut BoxSampler,
    s: usize,
    mut flow: Option<(usize, &mut FlowCanvas)>,
    t: &mut Targets,
) {
    let (h, w) = (t.obs.0.height, t.obs.0.width);
    let hw = h * w;
    let mut prev: Vec<(f32, f32)> = Vec::new();
    for (ti, class) in tracks.class.iter().enumerate() {
        let Some(class) = *class else { continue };
        let Some(b) = tracks.get(ti, s).copied() else { continue };
        if sampler.outside(&b) {
            continue;
        }
        let back = flow
            .as_ref()
            .and_then(|(ws, _)| s.checked_sub(*ws))
            .and_then(|p| tracks.get(ti, p).copied());
        if let Some(pb) = back {
            sampler.sample(&pb);
            prev.clear();
            prev.extend_from_slice(&sampler.pts);
        }
        sampler.sample(&b);
        let is_sdc = ti == tracks.sdc;
        let (planes, base) = match (&mut t.occ, tracks.observed[ti]) {
            (Some((p, base)), false) => (&mut **p, *base),
            _ => (&mut *t.obs.0, t.obs.1),
        };
        let plane_off = (base + class) * hw;
        for (i, &p) in sampler.pts.iter().enumerate() {
            if !sampler.in_grid(p) {
                continue;
            }
            let cell = p.1 as usize * w + p.0 as usize;
            let bit = plane_off + cell;
            planes.bits[bit / 8] |= 1 << (bit % 8);
            if is_sdc && let Some((e, eb)) = &mut t.ego {
                let bit = *eb * hw + cell;
                e.bits[bit / 8] |= 1 << (bit % 8);
            }
            if back.is_some()
                && let Some((_, fc)) = &mut flow
            {
                let q = prev[i];
                let idx = class * hw + cell;
                let f = &mut fc.sums[idx];
                if f.2 == 0 {
                    fc.touched.push(idx);
                }
                f.0 += q.0 - p.0;
                f.1 += q.1 - p.1;
                f.2 += 1;
            }
        }
    }
}

/// Everything the rasteriser produces for one anchor step.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentRaster {
    /// History occupancy of all agents incl. the SDC, `[history_steps][3]` planes, oldest first.
    pub history: BitPlanes,
    /// The SDC alone over the history, `[history_steps]` planes.
    pub history_ego: BitPlanes,
    /// Backward flow drawn at the anchor step (from anchor − Δ), `[3][H][W][2]` f32, cells.
    pub history_flow: Vec<f32>,
    /// Future observed occupancy, `[K][3]` planes (incl. the SDC, as the official grids).
    pub observed: BitPlanes,
    /// Future occluded occupancy, `[K][3]` planes.
    pub occluded: BitPlanes,
    /// Flow-origin occupancy (observed + occluded at the waypoint's start), `[K][3]` planes.
    pub flow_origin: BitPlanes,
    /// Backward flow per waypoint, `[K][3][H][W][2]` f32 (dx, dy), grid cells.
    pub flow: Vec<f32>,
    /// The SDC alone at each waypoint, `[K]` planes.
    pub ego_future: BitPlanes,
}

/// Renders all agent grids of one anchor step.
pub fn render_agents(tracks: &GridTracks, cfg: &FeatureConfig, anchor: usize) -> AgentRaster {
    let g = &cfg.grid;
    let (h, w, hw) = (g.height, g.width, g.height * g.width);
    let k_n = cfg.num_waypoints;
    let ws = cfg.waypoint_steps;
    let th = cfg.history_steps;
    let mut sampler = BoxSampler::new(g);
    let mut fc = FlowCanvas::new(hw);
    let mut out = AgentRaster {
        history: BitPlanes::new(th * 3, h, w),
        history_ego: BitPlanes::new(th, h, w),
        history_flow: vec![0.0; 3 * hw * 2],
        observed: BitPlanes::new(k_n * 3, h, w),
        occluded: BitPlanes::new(k_n * 3, h, w),
        flow_origin: BitPlanes::new(k_n * 3, h, w),
        flow: vec![0.0; k_n * 3 * hw * 2],
        ego_future: BitPlanes::new(k_n, h, w),
    };
    // History (steps anchor−th+1 ..= anchor); the flow is drawn at the anchor step only.
    for t in 0..th {
        let Some(s) = (anchor + 1 + t).checked_sub(th) else { continue };
        let last = t + 1 == th;
        let mut tg = Targets {
            obs: (&mut out.history, t * 3),
            occ: None,
            ego: Some((&mut out.history_ego, t)),
        };
        render_step(tracks, &mut sampler, s, last.then_some((ws, &mut fc)), &mut tg);
        if last {
            let dst = &mut out.history_flow;
            fc.drain(|i, dx, dy| {
                dst[2 * i] = dx;
                dst[2 * i + 1] = dy;
            });
        }
    }
    for k in 0..k_n {
        // Steps whose occupancy forms waypoint k, and those of its flow origin.
        let (occ_steps, origin_steps): (Vec<usize>, Vec<usize>) = if cfg.cumulative_waypoints {
            (
                (anchor + k * ws + 1..=anchor + (k + 1) * ws).collect(),
                ((anchor + k * ws + 1).saturating_sub(ws)..=anchor + k * ws).collect(),
            )
        } else {
            (vec![anchor + (k + 1) * ws], vec![anchor + k * ws])
        };
        // Cumulative flow: per component, mean of the non-zero values over the steps.
        let mut acc =
            vec![(0.0f32, 0u32, 0.0f32, 0u32); if cfg.cumulative_waypoints { 3 * hw } else { 0 }];
        let dst = &mut out.flow[k * 3 * hw * 2..(k + 1) * 3 * hw * 2];
        for &s in &occ_steps {
            let mut tg = Targets {
                obs: (&mut out.observed, k * 3),
                occ: Some((&mut out.occluded, k * 3)),
                ego: Some((&mut out.ego_future, k)),
            };
            render_step(tracks, &mut sampler, s, Some((ws, &mut fc)), &mut tg);
            if cfg.cumulative_waypoints {
                fc.drain(|i, dx, dy| {
                    let a = &mut acc[i];
                    if dx != 0.0 {
                        a.0 += dx;
                        a.1 += 1;
                    }
                    if dy != 0.0 {
                        a.2 += dy;
                        a.3 += 1;
                    }
                });
            } else {
                fc.drain(|i, dx, dy| {
                    dst[2 * i] = dx;
                    dst[2 * i + 1] = dy;
                });
            }
        }
        if cfg.cumulative_waypoints {
            for (i, a) in acc.iter().enumerate() {
                dst[2 * i] = if a.1 > 0 { a.0 / a.1 as f32 } else { 0.0 };
                dst[2 * i + 1] = if a.3 > 0 { a.2 / a.3 as f32 } else { 0.0 };
            }
        }
        if cfg.cumulative_waypoints {
            for &s in &origin_steps {
                let mut tg = Targets { obs: (&mut out.flow_origin, k * 3), occ: None, ego: None };
                render_step(tracks, &mut sampler, s, None, &mut tg);
            }
        } else {
            // The origin step anchor + k·Δ was already rendered: the anchor's history frame for
            // k = 0, else waypoint k − 1 (observed ∪ occluded are all agents there).
            for c in 0..3 {
                let (src_a, src_b) = if k == 0 {
                    (out.history.plane_u8((th - 1) * 3 + c), None)
                } else {
                    (
                        out.observed.plane_u8((k - 1) * 3 + c),
                        Some(out.occluded.plane_u8((k - 1) * 3 + c)),
                    )
                };
                out.flow_origin.or_dense(k * 3 + c, &src_a);
                if let Some(b) = src_b {
                    out.flow_origin.or_dense(k * 3 + c, &b);
                }
            }
        }
    }
    out
}

/// Checks that `scenario` can be sampled at `anchor` with `cfg` and returns the SDC index.
pub fn check_scenario(
    scenario: &Scenario,
    cfg: &FeatureConfig,
    anchor: usize,
) -> Result<usize, super::FeatureError> {
    use super::FeatureError;
    cfg.validate()?;
    let sdc = super::frame::sdc_index(scenario)?;
    let len = scenario.tracks[sdc].states.len();
    for (i, t) in scenario.tracks.iter().enumerate() {
        if t.states.len() != len {
            return Err(FeatureError::RaggedTracks {
                track: i,
                got: t.states.len(),
                expected: len,
            });
        }
    }
    let need_before = cfg.history_steps.saturating_sub(1).max(cfg.waypoint_steps);
    let need_after = cfg.steps_after();
    if anchor < need_before || anchor + need_after >= len {
        return Err(FeatureError::ShortScenario { step: anchor, need_before, need_after, len });
    }
    Ok(sdc)
}

/// Frame, transformed tracks and all agent grids of `scenario` at `anchor`.
pub fn rasterise(
    scenario: &Scenario,
    cfg: &FeatureConfig,
    anchor: usize,
) -> Result<(EgoFrame, GridTracks, AgentRaster), super::FeatureError> {
    let sdc = check_scenario(scenario, cfg, anchor)?;
    let frame = EgoFrame::of_scenario(scenario, anchor)?;
    let tracks = GridTracks::new(scenario, &frame, sdc, anchor, cfg.history_steps);
    let raster = render_agents(&tracks, cfg, anchor);
    Ok((frame, tracks, raster))
}
