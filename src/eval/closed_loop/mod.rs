//! Closed-loop evaluation (`opgp eval --closed-loop`), Waymax-style: open-loop replay punishes
//! a plan that brakes for a predicted obstacle (a logged follower cannot react and drives
//! into it); here the scene is simulated from its current step at 10 Hz with reactive agents
//! ([`crate::sim`]), and the ego replans every `replan_s` from the *simulated* scene.
//!
//! Per scene four rollouts run side by side, each in its own world (the agents react to that
//! ego): `log` (the logged ego replayed: the sanity row), `constant_velocity` (keep speed and
//! heading, replanned like the others), `vanilla_il` (stage 1's chosen plan,
//! `EvalConfig::plan_selection`) and `opgp` (that plan refined by stage 2). Features of every
//! replan are built from the simulated history ([`crate::sim::Rollout::sim_scenario`]); the
//! SDC's logged future stays in that scenario only as the route's navigation (the reference
//! route is the lane-graph route consistent with the log, as in open loop).
//!
//! - [`ClosedLoopConfig`]: the protocol numbers.
//! - [`run`]: the batches in lockstep: each replan runs stage 1 once and stage 2 once for every
//!   scene of the batch.
//! - [`accumulate`]: [`ClosedLoopAccumulator`], exact under merge (integer counts and 2⁻⁴⁰
//!   fixed-point Σx and Σx²).
//! - [`report`]: `closed_loop.<method>.<metric>` with 95 % intervals and the paired OPGP vs
//!   Vanilla-IL comparison, and the Markdown table.
//! - [`picture`]: animated PNGs of rollouts (`--render-worst`).

pub mod accumulate;
pub mod picture;
pub mod report;
pub mod run;

use serde::{Deserialize, Serialize};

use crate::sim::{AgentConfig, AgentMode, MetricConfig, SIM_DT_S, TrackerConfig};

pub use accumulate::{ClosedLoopAccumulator, ClosedLoopPart, ClosedLoopTimings};
pub use report::ClosedLoopReport;
pub use run::{SceneRollouts, evaluate_scenarios, simulate_batch};

/// The methods of a closed-loop run, in report order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The logged ego trajectory replayed (non-reactive ego; the sanity row).
    Log,
    /// Keep the current speed and heading (replanned every `replan_s`).
    ConstantVelocity,
    /// Stage 1's chosen plan (`EvalConfig::plan_selection`), unrefined.
    VanillaIl,
    /// That plan refined by stage 2.
    Opgp,
}

/// Every method, in report order.
pub const METHODS: [Method; 4] =
    [Method::Log, Method::ConstantVelocity, Method::VanillaIl, Method::Opgp];

impl Method {
    /// The JSON key.
    pub fn name(self) -> &'static str {
        match self {
            Self::Log => "log",
            Self::ConstantVelocity => "constant_velocity",
            Self::VanillaIl => "vanilla_il",
            Self::Opgp => "opgp",
        }
    }

    /// The Markdown label.
    pub fn label(self) -> &'static str {
        match self {
            Self::Log => "Log (replayed)",
            Self::ConstantVelocity => "Constant velocity",
            Self::VanillaIl => "Vanilla-IL",
            Self::Opgp => "OPGP",
        }
    }

    /// Position in [`METHODS`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Whether its planner needs stage 1 (and so features of the simulated scene).
    pub fn uses_network(self) -> bool {
        matches!(self, Self::VanillaIl | Self::Opgp)
    }
}

/// The closed-loop protocol (TOML via `--closed-loop-config`; missing fields take the
/// defaults). Partial results record it, and `opgp merge` refuses parts made with other
/// values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClosedLoopConfig {
    /// How the other agents move. Default `idm` (reactive, Waymax-style).
    pub agents: AgentMode,
    /// Seconds between replans. Default 1.0 (the protocol; Waymax evaluates planners
    /// at every step, which a 2-stage planner cannot afford). A multiple of 0.1 in [0.1, 5].
    pub replan_s: f64,
    /// Seconds simulated from the current step. Default 8.0: WOMD's 9.1 s scenarios leave
    /// 8 s after the current step (Waymax's horizon). A multiple of 0.1; shorter where the
    /// log ends.
    pub horizon_s: f64,
    /// The sim agents.
    pub agent: AgentConfig,
    /// The ego's plan tracker.
    pub tracker: TrackerConfig,
    /// Metric thresholds.
    pub metrics: MetricConfig,
    /// Scenes kept for `--render-worst` (the OPGP rollouts that overlap, leave the road or
    /// the route, or diverge from the log most). Default 16.
    pub keep_worst: usize,
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        Self {
            agents: AgentMode::Idm,
            replan_s: 1.0,
            horizon_s: 8.0,
            agent: AgentConfig::default(),
            tracker: TrackerConfig::default(),
            metrics: MetricConfig::default(),
            keep_worst: 16,
        }
    }
}

/// `x` as a whole number of 0.1 s steps, if it is one (within 10⁻⁶ s).
fn steps_of(x: f64) -> Option<usize> {
    let n = (x / SIM_DT_S).round();
    ((x / SIM_DT_S - n).abs() < 1e-6 && n >= 1.0 && n.is_finite()).then_some(n as usize)
}

impl ClosedLoopConfig {
    /// Steps between replans.
    pub fn replan_steps(&self) -> usize {
        steps_of(self.replan_s).unwrap_or(10)
    }

    /// Steps simulated.
    pub fn horizon_steps(&self) -> usize {
        steps_of(self.horizon_s).unwrap_or(80)
    }

    /// Checks the values that would make the run meaningless.
    pub fn validate(&self) -> Result<(), super::EvalError> {
        let bad = |m: String| Err(super::EvalError::Config(m));
        match steps_of(self.replan_s) {
            Some(n) if n <= crate::shapes::N_STEPS => {}
            _ => {
                return bad(format!(
                    "replan_s {} must be a multiple of 0.1 s in [0.1, 5]",
                    self.replan_s
                ));
            }
        }
        match steps_of(self.horizon_s) {
            Some(n) if n <= 600 => {}
            _ => {
                return bad(format!(
                    "horizon_s {} must be a multiple of 0.1 s in [0.1, 60]",
                    self.horizon_s
                ));
            }
        }
        crate::sim::config::check(&self.agent, &self.tracker, &self.metrics)
            .map_err(super::EvalError::Config)
    }
}
