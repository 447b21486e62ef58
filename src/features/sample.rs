//! [`Sample`]: one anchor step of one scenario as network inputs and training targets.
//!
//! Shapes use H × W = the grid, T = `history_steps` (11), K = `num_waypoints` (opgp 5),
//! A = `max_agents` (32), L = `route_lanes` (3), P = `lane_points` (100), C = `crosswalks` (3),
//! Q = `crosswalk_points` (50), F = `future_steps` (50), N = route stations (1200).
//! Class order is vehicle, pedestrian, cyclist. Grids: row = image y (0 at the top; the SDC
//! faces row 0), col = image x; plane `[t][c]` = t·3 + c. Vectors are in the ego frame at the
//! anchor step (x forward, y left, m; velocities m/s; headings rad relative to the SDC).

use crate::womd::proto::Scenario;

use super::boxes::{FutureBoxes, future_boxes};
use super::frame::EgoFrame;
use super::lanes::LaneMap;
use super::raster::{BitPlanes, FlowPlanes, rasterise};
use super::roadgraph::NUM_ROADGRAPH_PLANES;
use super::roadgraph::render_roadgraph;
use super::route::{RefRoute, build_route};
use super::validation::{Repairs, ValidScenario, validate};
use super::vectors::{
    AGENT_FEATURES, AGENT_TYPES, AgentVectors, CROSSWALK_FEATURES, CrosswalkVectors, LANE_FEATURES,
    LaneVectors, agent_vectors, crosswalk_vectors, lane_vectors,
};
use super::{FeatureConfig, FeatureError};

/// Ego future target features: x, y, heading, vx, vy.
pub const EGO_FUTURE_FEATURES: usize = 5;

/// Network inputs and targets of one anchor step.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// WOMD scenario id.
    pub scenario_id: String,
    /// Anchor (current) step index in the scenario.
    pub anchor_step: u32,
    // ---- visual inputs ----
    /// History occupancy of all agents incl. the SDC, `[T][3]` planes of H × W, oldest first.
    /// Multiply by `1 − history_ego` to remove the SDC (as the published loader does).
    pub history: BitPlanes,
    /// The SDC's own history occupancy, `[T]` planes.
    pub history_ego: BitPlanes,
    /// Backward flow drawn at the anchor step (from anchor − Δ), `[3]` planes × (dx, dy),
    /// grid cells, i8-quantised.
    pub history_flow: FlowPlanes,
    /// Road graph, `[9]` planes, see `roadgraph::ROADGRAPH_PLANES`.
    pub roadgraph: BitPlanes,
    // ---- vector inputs ----
    /// SDC + neighbours, `[A][T][5]` (x, y, vx, vy, heading), validity, type one-hot, size.
    pub agents: AgentVectors,
    /// Route lanes `[L][P][17]` + validity.
    pub lanes: LaneVectors,
    /// Crosswalks `[C][Q][3]` + validity.
    pub crosswalks: CrosswalkVectors,
    // ---- targets ----
    /// Future observed occupancy, `[K][3]` planes (incl. the SDC, as Waymo's grids; mask it
    /// with `ego_future_mask`).
    pub observed: BitPlanes,
    /// Future occluded occupancy, `[K][3]` planes (OPGP's occluded target is their union).
    pub occluded: BitPlanes,
    /// Flow-origin occupancy (all agents at the waypoint's start), `[K][3]` planes, for the
    /// flow-warped metrics.
    pub flow_origin: BitPlanes,
    /// Backward flow per waypoint, `[K][3]` planes × (dx, dy), cells, i8-quantised.
    pub flow: FlowPlanes,
    /// The SDC's own occupancy at each waypoint, `[K]` planes.
    pub ego_future_mask: BitPlanes,
    /// Ego future `[F][5]`: x, y, heading, vx, vy (ego frame, m, rad, m/s); 0 where invalid.
    pub ego_future: Vec<f32>,
    /// `[F]`, 1 where the logged state is valid.
    pub ego_future_valid: Vec<u8>,
    /// Every other agent's logged box over the `F` future steps (the box collision rule).
    pub future_boxes: FutureBoxes,
    /// Reference route (`[N]` stations).
    pub route: RefRoute,
}

impl Sample {
    /// The visual history input as the published loader builds it: occupancy with the SDC
    /// removed (history · (1 − ego)), `[T·3][H][W]` f32 0/1, channel = t·3 + class.
    pub fn history_without_ego(&self) -> Vec<f32> {
        let n = self.history.plane_len();
        let mut out = self.history.to_f32();
        for t in 0..self.history_ego.planes {
            let ego = self.history_ego.plane_u8(t);
            for c in 0..3 {
                let plane = &mut out[(t * 3 + c) * n..(t * 3 + c + 1) * n];
                for (o, &e) in plane.iter_mut().zip(&ego) {
                    if e != 0 {
                        *o = 0.0;
                    }
                }
            }
        }
        out
    }

    /// Union over classes of the occluded target at waypoint k, `[H][W]` 0/1 (OPGP's `gt_occ`).
    pub fn occluded_union(&self, k: usize) -> Vec<f32> {
        let n = self.occluded.plane_len();
        let mut out = vec![0.0; n];
        for c in 0..3 {
            for (o, v) in out.iter_mut().zip(self.occluded.plane_u8(k * 3 + c)) {
                if v != 0 {
                    *o = 1.0;
                }
            }
        }
        out
    }
}

impl Sample {
    /// Checks every array against the shapes `cfg` gives (and the vectors for finite values),
    /// so a sample read back from disk can be trusted by the batching code, which indexes by
    /// those shapes. The message names the first field that is wrong.
    pub fn check_shapes(&self, cfg: &FeatureConfig) -> Result<(), String> {
        let (h, w) = (cfg.grid.height, cfg.grid.width);
        let (t, k) = (cfg.history_steps, cfg.num_waypoints);
        let v = &cfg.vectors;
        let planes = |name: &str, p: &BitPlanes, n: usize| -> Result<(), String> {
            if (p.planes, p.height, p.width) != (n, h, w) || p.bits.len() != (n * h * w).div_ceil(8)
            {
                return Err(format!(
                    "{name}: {} planes of {} x {} in {} bytes, expected {n} of {h} x {w}",
                    p.planes,
                    p.height,
                    p.width,
                    p.bits.len()
                ));
            }
            Ok(())
        };
        let flow = |name: &str, f: &FlowPlanes, n: usize| -> Result<(), String> {
            let cells = n * h * w;
            if (f.planes, f.height, f.width) != (n, h, w)
                || f.cells.len() != f.dxdy.len()
                || f.cells.iter().any(|&c| c as usize >= cells)
            {
                return Err(format!(
                    "{name}: {} planes of {} x {}, {} cells (expected {n} of {h} x {w}, cells below {cells})",
                    f.planes,
                    f.height,
                    f.width,
                    f.cells.len()
                ));
            }
            Ok(())
        };
        let len = |name: &str, got: usize, want: usize| -> Result<(), String> {
            if got != want {
                return Err(format!("{name}: {got} values, expected {want}"));
            }
            Ok(())
        };
        let finite = |name: &str, x: &[f32]| -> Result<(), String> {
            match x.iter().position(|v| !v.is_finite()) {
                Some(i) => Err(format!("{name}[{i}] is {}", x[i])),
                None => Ok(()),
            }
        };
        planes("history", &self.history, t * 3)?;
        planes("history_ego", &self.history_ego, t)?;
        flow("history_flow", &self.history_flow, 3)?;
        planes("roadgraph", &self.roadgraph, NUM_ROADGRAPH_PLANES)?;
        planes("observed", &self.observed, k * 3)?;
        planes("occluded", &self.occluded, k * 3)?;
        planes("flow_origin", &self.flow_origin, k * 3)?;
        flow("flow", &self.flow, k * 3)?;
        planes("ego_future_mask", &self.ego_future_mask, k)?;
        let (a, ag) = (v.max_agents, &self.agents);
        len("agents.states", ag.states.len(), a * t * AGENT_FEATURES)?;
        len("agents.valid", ag.valid.len(), a * t)?;
        len("agents.types", ag.types.len(), a * AGENT_TYPES)?;
        len("agents.size", ag.size.len(), a * 2)?;
        len("agents.track", ag.track.len(), a)?;
        len(
            "lanes.points",
            self.lanes.points.len(),
            v.route_lanes * v.lane_points * LANE_FEATURES,
        )?;
        len("lanes.valid", self.lanes.valid.len(), v.route_lanes * v.lane_points)?;
        len(
            "crosswalks.points",
            self.crosswalks.points.len(),
            v.crosswalks * v.crosswalk_points * CROSSWALK_FEATURES,
        )?;
        len("crosswalks.valid", self.crosswalks.valid.len(), v.crosswalks)?;
        len("ego_future", self.ego_future.len(), cfg.future_steps * EGO_FUTURE_FEATURES)?;
        len("ego_future_valid", self.ego_future_valid.len(), cfg.future_steps)?;
        let r = &self.route;
        let n = cfg.route.stations_ahead + cfg.route.stations_behind;
        for (name, got) in [
            ("route.x", r.x.len()),
            ("route.y", r.y.len()),
            ("route.yaw", r.yaw.len()),
            ("route.curvature", r.curvature.len()),
            ("route.speed_limit", r.speed_limit.len()),
            ("route.crosswalk", r.crosswalk.len()),
        ] {
            len(name, got, n)?;
        }
        if r.ego_index as usize != cfg.route.stations_behind || r.spacing_m != cfg.route.spacing_m {
            return Err(format!(
                "route: ego station {} at {} m spacing, expected {} at {} m",
                r.ego_index, r.spacing_m, cfg.route.stations_behind, cfg.route.spacing_m
            ));
        }
        if let Some(i) = r.red_light_station.filter(|&i| i as usize >= n) {
            return Err(format!("route: red-light station {i} beyond the {n} stations"));
        }
        finite("agents.states", &ag.states)?;
        finite("agents.size", &ag.size)?;
        finite("lanes.points", &self.lanes.points)?;
        finite("crosswalks.points", &self.crosswalks.points)?;
        finite("ego_future", &self.ego_future)?;
        for (name, x) in [
            ("route.x", &r.x),
            ("route.y", &r.y),
            ("route.yaw", &r.yaw),
            ("route.curvature", &r.curvature),
            ("route.speed_limit", &r.speed_limit),
        ] {
            finite(name, x)?;
        }
        Ok(())
    }
}

/// Anchor steps of a scenario: the current step, then every `anchor_stride` steps while the
/// history and future still fit.
pub fn anchor_steps(scenario: &Scenario, cfg: &FeatureConfig) -> Vec<usize> {
    let cur = scenario.current_time_index().max(0) as usize;
    let len = scenario.tracks.first().map_or(0, |t| t.states.len());
    let mut out = vec![cur];
    if cfg.anchor_stride > 0 {
        let mut a = cur + cfg.anchor_stride;
        while a + cfg.steps_after() < len {
            out.push(a);
            a += cfg.anchor_stride;
        }
    }
    out
}

/// Ego future targets: `[F][5]` and validity.
fn ego_future(
    scenario: &Scenario,
    frame: &EgoFrame,
    sdc: usize,
    anchor: usize,
    f_n: usize,
) -> (Vec<f32>, Vec<u8>) {
    let mut v = vec![0.0; f_n * EGO_FUTURE_FEATURES];
    let mut valid = vec![0; f_n];
    for i in 0..f_n {
        let Some(s) = scenario.tracks[sdc].states.get(anchor + 1 + i).filter(|s| s.valid()) else {
            continue;
        };
        let (x, y) = frame.to_ego(s.center_x(), s.center_y());
        let (vx, vy) = frame.rotate_to_ego(f64::from(s.velocity_x()), f64::from(s.velocity_y()));
        let h = frame.heading_to_ego(f64::from(s.heading()));
        v[i * 5..i * 5 + 5].copy_from_slice(&[x as f32, y as f32, h as f32, vx as f32, vy as f32]);
        valid[i] = 1;
    }
    (v, valid)
}

/// Validates `scenario` ([`validate`]) and builds its sample at `anchor`; what validation
/// repaired is dropped (use [`scenario_samples`] or [`validate`] + [`sample_at`] to count it).
pub fn build_sample(
    scenario: &Scenario,
    cfg: &FeatureConfig,
    anchor: usize,
) -> Result<Sample, FeatureError> {
    sample_at(&validate(scenario, cfg)?, cfg, anchor)
}

/// Every sample of one validated scenario: its repairs, then per anchor step
/// ([`anchor_steps`]) the sample or why there is none.
#[derive(Clone, Debug)]
pub struct ScenarioSamples {
    /// What validation repaired (counted once per scenario, whatever the anchors).
    pub repairs: Repairs,
    /// (anchor step, sample or why not), in anchor order.
    pub samples: Vec<(usize, Result<Sample, FeatureError>)>,
}

/// The one place where scenarios become samples in bulk (`preprocess`, `eval`): validation,
/// then [`sample_at`] at every anchor step. `Err` is a skip of the whole scenario (it counts
/// once per anchor step, [`anchor_steps`]).
pub fn scenario_samples(
    scenario: &Scenario,
    cfg: &FeatureConfig,
) -> Result<ScenarioSamples, FeatureError> {
    let valid = validate(scenario, cfg)?;
    let samples = anchor_steps(valid.scenario(), cfg)
        .into_iter()
        .map(|a| (a, sample_at(&valid, cfg, a)))
        .collect();
    Ok(ScenarioSamples { repairs: valid.repairs().clone(), samples })
}

/// Builds the sample of a validated scenario at `anchor`.
pub fn sample_at(
    valid: &ValidScenario<'_>,
    cfg: &FeatureConfig,
    anchor: usize,
) -> Result<Sample, FeatureError> {
    let scenario = valid.scenario();
    let (frame, tracks, r) = rasterise(scenario, cfg, anchor)?;
    let sdc = tracks.sdc;
    let map = LaneMap::new(scenario, anchor);
    let route = build_route(scenario, &map, &frame, sdc, anchor, &cfg.route)?;
    let (h, w) = (cfg.grid.height, cfg.grid.width);
    let (ego_future, ego_future_valid) =
        ego_future(scenario, &frame, sdc, anchor, cfg.future_steps);
    let future_boxes = future_boxes(scenario, &frame, sdc, anchor, cfg.future_steps);
    Ok(Sample {
        scenario_id: scenario.scenario_id().to_string(),
        anchor_step: anchor as u32,
        history: r.history,
        history_ego: r.history_ego,
        history_flow: FlowPlanes::from_dense(3, h, w, &r.history_flow),
        roadgraph: render_roadgraph(scenario, &frame, &cfg.grid, anchor),
        agents: agent_vectors(scenario, &tracks, &frame, cfg, anchor),
        lanes: lane_vectors(scenario, &map, &frame, sdc, &cfg.vectors),
        crosswalks: crosswalk_vectors(&map, &frame, &cfg.vectors),
        observed: r.observed,
        occluded: r.occluded,
        flow_origin: r.flow_origin,
        flow: FlowPlanes::from_dense(cfg.num_waypoints * 3, h, w, &r.flow),
        ego_future_mask: r.ego_future,
        ego_future,
        ego_future_valid,
        future_boxes,
        route,
    })
}
