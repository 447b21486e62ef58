//! Every number of the closed-loop simulator, with its source: the sim agents
//! ([`AgentConfig`], IDM parameters per class), the ego's tracker ([`TrackerConfig`]) and the
//! closed-loop metrics ([`MetricConfig`]).

use serde::{Deserialize, Serialize};

/// Simulation step, s: WOMD's 10 Hz.
pub const SIM_DT_S: f64 = 0.1;

/// How the other agents move.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentMode {
    /// Replay the log (non-reactive).
    Log,
    /// Waymax-style: each agent keeps its logged path and an intelligent driver model picks
    /// its speed against whatever is ahead on that path, the ego included ([`crate::sim::agents`]).
    #[default]
    Idm,
}

impl AgentMode {
    /// `log` or `idm`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Log => "log",
            Self::Idm => "idm",
        }
    }
}

/// Intelligent driver model parameters (Treiber, Hennecke, Helbing 2000):
/// a = a_max·[1 − (v/v₀)^δ − (s*/g)²], s* = s₀ + max(0, v·T + v·Δv / (2·√(a_max·b))).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdmParams {
    /// v₀, m/s. Vehicles 30 (Waymax's `IDMRoutePolicy` default); the free-road term hardly
    /// matters here because an agent never drives faster than its logged schedule.
    pub desired_speed_mps: f64,
    /// a_max, m/s². Vehicles 2.0 (Waymax).
    pub max_accel_mps2: f64,
    /// b, comfortable deceleration in s*, m/s². Vehicles 4.0 (Waymax's `max_decel`).
    pub comfort_decel_mps2: f64,
    /// s₀, m. Vehicles 2.0 (Waymax).
    pub min_gap_m: f64,
    /// T, s. Vehicles 1.0. Waymax uses 2.0, but logged drivers follow closer than that, so
    /// agents brake for a logged ego they need not brake for: with the log ego in IDM traffic
    /// on the dev split (500 scenes), T = 2 s puts 2.2 % of agent-steps off their logs
    /// (0.63 % by more than 2 m), T = 1 s 0.18 % (none by more than 2 m).
    pub time_headway_s: f64,
    /// δ. 4 (Waymax, Treiber).
    pub delta: f64,
}

impl Default for IdmParams {
    fn default() -> Self {
        Self::vehicle()
    }
}

impl IdmParams {
    /// Vehicles (see the field docs).
    pub fn vehicle() -> Self {
        Self {
            desired_speed_mps: 30.0,
            max_accel_mps2: 2.0,
            comfort_decel_mps2: 4.0,
            min_gap_m: 2.0,
            time_headway_s: 1.0,
            delta: 4.0,
        }
    }

    /// Cyclists: 10 m/s, 1.5 m/s², 3 m/s², 1.5 m, 1 s (a slower, shorter vehicle).
    pub fn cyclist() -> Self {
        Self {
            desired_speed_mps: 10.0,
            max_accel_mps2: 1.5,
            comfort_decel_mps2: 3.0,
            min_gap_m: 1.5,
            time_headway_s: 1.0,
            delta: 4.0,
        }
    }

    /// Pedestrians: 2.5 m/s, 1 m/s², 2 m/s², 1 m, 1 s: they stop short of an ego that blocks
    /// their path and walk on when it has passed.
    pub fn pedestrian() -> Self {
        Self {
            desired_speed_mps: 2.5,
            max_accel_mps2: 1.0,
            comfort_decel_mps2: 2.0,
            min_gap_m: 1.0,
            time_headway_s: 1.0,
            delta: 4.0,
        }
    }

    fn valid(&self) -> bool {
        [
            self.desired_speed_mps,
            self.max_accel_mps2,
            self.comfort_decel_mps2,
            self.min_gap_m,
            self.time_headway_s,
            self.delta,
        ]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0)
            && self.desired_speed_mps > 0.0
            && self.max_accel_mps2 > 0.0
            && self.comfort_decel_mps2 > 0.0
    }
}

/// The sim agents of [`AgentMode::Idm`] ([`crate::sim::agents`] has the model). In TOML, a
/// partial `[agent.cyclist]` or `[agent.pedestrian]` table takes its missing numbers from the
/// *vehicle* defaults ([`IdmParams::default`]): give all six when overriding those.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    /// IDM of vehicles (they react to the ego and to every agent that left its log).
    pub vehicle: IdmParams,
    /// IDM of cyclists (they react to the ego only).
    pub cyclist: IdmParams,
    /// IDM of pedestrians (they react to the ego only).
    pub pedestrian: IdmParams,
    /// Hardest braking of any agent, m/s². Default 8 (dry-road emergency braking, ≈ 0.8 g);
    /// the IDM formula itself is unbounded as the gap closes.
    pub emergency_decel_mps2: f64,
    /// An agent that fell behind its logged schedule catches up with
    /// a = a_log + k_s·(s_log − s) + k_v·(v_log − v) (clamped to [−b, a_max]). k_s, 1/s².
    /// Default 1.0 (critically damped with `schedule_gain_v` = 2).
    pub schedule_gain_s: f64,
    /// k_v, 1/s. Default 2.0.
    pub schedule_gain_v: f64,
    /// Lookahead along the path: clamp(v·`lookahead_time_s`, `lookahead_min_m`,
    /// `lookahead_max_m`). Defaults 4 s, 10 m, 80 m (an IDM's interaction term is below 10 %
    /// of a_max beyond about 3·s*).
    pub lookahead_time_s: f64,
    /// See `lookahead_time_s`.
    pub lookahead_min_m: f64,
    /// See `lookahead_time_s`.
    pub lookahead_max_m: f64,
    /// Spacing of the boxes placed along the path to find what is ahead, m (the gap is then
    /// refined by bisection to 1/8 of this). Default 1.0.
    pub lookahead_step_m: f64,
    /// Vehicles react to agents still on their logs too (pure Waymax IDM). Default false:
    /// two agents both on their logs interact as the log shows (the log is consistent), so
    /// only what the ego changes propagates. Agents always react to the ego and to agents
    /// that left their logs, and an agent that left its log reacts to everyone. Measured
    /// with the log ego (which changes nothing): pure Waymax IDM (this true, T = 2 s) moves
    /// 10.5 % of agent-steps off their logs on the dev split (2.1 % by more than 2 m; the
    /// real scenario: 15.9 %, 6.3 %), i.e. the simulator invents traffic; the default 0.18 %
    /// (none by more than 2 m; the real scenario: 0 %). The log ego's overlap rate is 0 of
    /// 500 dev scenes either way.
    pub react_to_log_agents: bool,
    /// An agent whose logged positions stay within this distance of its first one (and whose
    /// logged speed stays below `stationary_speed_mps`) is parked: it replays the log, which is
    /// what its IDM would do. Metres, default 1.0.
    pub stationary_m: f64,
    /// See `stationary_m`. m/s, default 0.5.
    pub stationary_speed_mps: f64,
    /// A logged path with a step faster than this is invalid (falls back to log replay,
    /// counted `invalid_path`). m/s, default 60.
    pub max_path_speed_mps: f64,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            vehicle: IdmParams::vehicle(),
            cyclist: IdmParams::cyclist(),
            pedestrian: IdmParams::pedestrian(),
            emergency_decel_mps2: 8.0,
            schedule_gain_s: 1.0,
            schedule_gain_v: 2.0,
            lookahead_time_s: 4.0,
            lookahead_min_m: 10.0,
            lookahead_max_m: 80.0,
            lookahead_step_m: 1.0,
            react_to_log_agents: false,
            stationary_m: 1.0,
            stationary_speed_mps: 0.5,
            max_path_speed_mps: 60.0,
        }
    }
}

/// The ego's plan tracker ([`crate::sim::tracker`]): a kinematic unicycle with acceleration
/// and curvature limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Strongest acceleration, m/s². Default 4.0 (a brisk passenger car).
    pub max_accel_mps2: f64,
    /// Hardest braking, m/s². Default 8.0 (dry-road emergency braking): harder than Waymax's
    /// 6 m/s² feasibility bound, so an emergency stop shows up as kinematic infeasibility.
    pub max_brake_mps2: f64,
    /// Largest |curvature|, 1/m. Default 0.3, Waymax's bicycle-model bound (a turning radius
    /// of 3.3 m).
    pub max_curvature: f64,
    /// Highest speed, m/s. Default 40.
    pub max_speed_mps: f64,
    /// Pure-pursuit lookahead: max(`lookahead_min_m`, v·`lookahead_time_s`). Defaults 2 m
    /// and 0.5 s.
    pub lookahead_min_m: f64,
    /// See `lookahead_min_m`.
    pub lookahead_time_s: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            max_accel_mps2: 4.0,
            max_brake_mps2: 8.0,
            max_curvature: 0.3,
            max_speed_mps: 40.0,
            lookahead_min_m: 2.0,
            lookahead_time_s: 0.5,
        }
    }
}

/// Thresholds of the closed-loop metrics ([`crate::sim::metrics`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricConfig {
    /// Kinematic infeasibility: |a| above this, m/s². Default 6.0 (Waymax's
    /// `InvertibleBicycleModel.max_accel`; its metric class defaults to 10.4).
    pub max_accel_mps2: f64,
    /// Kinematic infeasibility: |curvature| above this, 1/m. Default 0.3 (Waymax).
    pub max_curvature: f64,
    /// Below this speed the curvature of a step counts as 0 (Waymax's `_SPEED_LIMIT`), m/s.
    /// Default 0.6.
    pub curvature_speed_floor_mps: f64,
    /// Off route: the ego's centre farther than this from the route path, m. Default 5.0
    /// (Waymax's `MAX_DISTANCE_TO_ROUTE_PATH`, and the open-loop rule).
    pub off_route_m: f64,
    /// Scenes where the logged ego advances less than this along its route have no progress
    /// ratio (the denominator), m. Default 5.0.
    pub min_log_progress_m: f64,
    /// Red light: the ego's front crosses a red lane's stop line within this distance of the
    /// stop point, m. Default 2.0 (half a lane).
    pub red_light_half_width_m: f64,
    /// Red light: only with the ego's heading within this angle of the lane's, degrees.
    /// Default 45.
    pub red_light_heading_deg: f64,
}

impl Default for MetricConfig {
    fn default() -> Self {
        Self {
            max_accel_mps2: 6.0,
            max_curvature: 0.3,
            curvature_speed_floor_mps: 0.6,
            off_route_m: 5.0,
            min_log_progress_m: 5.0,
            red_light_half_width_m: 2.0,
            red_light_heading_deg: 45.0,
        }
    }
}

/// Why a config is unusable.
pub(crate) fn check(
    agents: &AgentConfig,
    tracker: &TrackerConfig,
    metrics: &MetricConfig,
) -> Result<(), String> {
    let m = metrics;
    if ![
        m.max_accel_mps2,
        m.max_curvature,
        m.curvature_speed_floor_mps,
        m.off_route_m,
        m.min_log_progress_m,
        m.red_light_half_width_m,
        m.red_light_heading_deg,
    ]
    .iter()
    .all(|v| v.is_finite() && *v >= 0.0)
    {
        return Err("metric thresholds must be finite and >= 0".into());
    }
    let pos = |v: f64| v.is_finite() && v > 0.0;
    if !(agents.vehicle.valid() && agents.cyclist.valid() && agents.pedestrian.valid()) {
        return Err(
            "IDM parameters must be finite and >= 0, with positive speed, a_max and b".into()
        );
    }
    if !(pos(agents.emergency_decel_mps2)
        && pos(agents.lookahead_step_m)
        && pos(agents.lookahead_max_m)
        && agents.lookahead_min_m.is_finite()
        && agents.lookahead_min_m >= 0.0
        && agents.lookahead_time_s.is_finite()
        && agents.lookahead_time_s >= 0.0
        && agents.schedule_gain_s.is_finite()
        && agents.schedule_gain_v.is_finite()
        && pos(agents.max_path_speed_mps))
    {
        return Err(
            "agent decelerations, lookahead and path limits must be finite and positive".into()
        );
    }
    if agents.lookahead_max_m / agents.lookahead_step_m > 10_000.0 {
        return Err("lookahead_max_m / lookahead_step_m must be at most 10000".into());
    }
    if !(pos(tracker.max_accel_mps2)
        && pos(tracker.max_brake_mps2)
        && pos(tracker.max_curvature)
        && pos(tracker.max_speed_mps)
        && pos(tracker.lookahead_min_m)
        && tracker.lookahead_time_s.is_finite()
        && tracker.lookahead_time_s >= 0.0)
    {
        return Err("tracker limits must be finite and positive".into());
    }
    Ok(())
}
