//! [`ClosedLoopAccumulator`]: the closed-loop sums, exact under merge like
//! [`crate::eval::EvalAccumulator`] and with the same types ([`crate::eval::exact`]): counts
//! are `u64`, means are fixed-point Σx and Σx², so N merged shards give exactly the numbers of
//! one run, intervals included ([`crate::metrics::stats`] computes them from the merged sums).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::eval::exact::{Count, Discordance, Moments};
use crate::sim::RolloutMetrics;

use super::{ClosedLoopConfig, METHODS, Method};

/// A binary metric: its JSON name and its value for a rollout.
pub type RateMetric = (&'static str, fn(&RolloutMetrics) -> bool);
/// A per-scene mean: its JSON name and its value for a rollout (None: not counted).
pub type MeanMetric = (&'static str, fn(&RolloutMetrics) -> Option<f64>);

/// The binary metrics, in report order.
pub const RATES: [RateMetric; 5] = [
    ("overlap_rate", |m| m.overlap),
    ("offroad_rate", |m| m.offroad),
    ("offroute_rate", |m| m.offroute),
    ("red_light_rate", |m| m.red_light),
    ("kinematic_infeasibility_rate", |m| m.infeasible),
];

/// The per-scene means, in report order.
pub const MEANS: [MeanMetric; 6] = [
    ("progress_ratio", |m| m.progress_ratio),
    ("log_divergence_m", |m| Some(m.log_divergence_m)),
    ("jerk", |m| Some(m.jerk)),
    ("acc", |m| Some(m.acc)),
    ("lat_acc", |m| Some(m.lat_acc)),
    ("time_to_first_overlap_s", |m| m.first_overlap_s),
];

/// Exact sums of one method.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MethodSums {
    /// Per binary metric ([`RATES`] order).
    pub rates: Vec<Count>,
    /// Per mean ([`MEANS`] order).
    pub means: Vec<Moments>,
}

impl MethodSums {
    fn new() -> Self {
        Self {
            rates: vec![Count::default(); RATES.len()],
            means: vec![Moments::default(); MEANS.len()],
        }
    }

    fn add(&mut self, m: &RolloutMetrics) {
        for (s, (_, f)) in self.rates.iter_mut().zip(RATES) {
            s.add(f(m));
        }
        for (s, (_, f)) in self.means.iter_mut().zip(MEANS) {
            if let Some(v) = f(m) {
                s.add(v);
            }
        }
    }

    fn merge(&mut self, o: &Self) {
        for (a, b) in self.rates.iter_mut().zip(&o.rates) {
            a.merge(b);
        }
        for (a, b) in self.means.iter_mut().zip(&o.means) {
            a.merge(b);
        }
    }
}

/// A scene kept for pictures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorstScene {
    /// Scenario id.
    pub scenario_id: String,
    /// Badness of the OPGP rollout: overlap ×4 + off-road ×2 + off-route, then log divergence.
    pub events: u8,
    /// OPGP's log divergence, m.
    pub divergence_m: f64,
}

/// Everything a closed-loop evaluation adds up.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopAccumulator {
    /// Scenes simulated.
    pub scenes: u64,
    /// Scenes not simulated, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// Agents that fell back to log replay, by reason (counted once per scene).
    pub agent_fallbacks: BTreeMap<String, u64>,
    /// Replans that kept the previous plan, by reason (features of the simulated scene
    /// failed, e.g. `no_route` after the ego left every lane), summed over the network methods.
    pub replan_failures: BTreeMap<String, u64>,
    /// Replans (per network method and scene).
    pub replans: u64,
    /// OPGP replans where stage 2 had no problem to solve and the network plan was used.
    pub stage2_fallbacks: u64,
    /// Per method ([`METHODS`] order).
    pub methods: Vec<MethodSums>,
    /// OPGP vs Vanilla-IL per binary metric ([`RATES`] order).
    pub paired: Vec<Discordance>,
    /// Scenes for pictures, worst first.
    pub worst: Vec<WorstScene>,
    /// How many `worst` keeps.
    pub keep_worst: usize,
}

impl ClosedLoopAccumulator {
    /// Empty.
    pub fn new(cfg: &ClosedLoopConfig) -> Self {
        Self {
            scenes: 0,
            skipped: BTreeMap::new(),
            agent_fallbacks: BTreeMap::new(),
            replan_failures: BTreeMap::new(),
            replans: 0,
            stage2_fallbacks: 0,
            methods: METHODS.iter().map(|_| MethodSums::new()).collect(),
            paired: vec![Discordance::default(); RATES.len()],
            worst: Vec::new(),
            keep_worst: cfg.keep_worst,
        }
    }

    /// Counts `n` skipped scenes for `reason`.
    pub fn skip(&mut self, reason: &str, n: u64) {
        if n > 0 {
            *self.skipped.entry(reason.to_string()).or_default() += n;
        }
    }

    /// Adds one scene: the metrics of each method's rollout ([`METHODS`] order).
    pub fn add_scene(&mut self, scenario_id: &str, m: &[RolloutMetrics; 4]) {
        self.scenes += 1;
        for (s, r) in self.methods.iter_mut().zip(m) {
            s.add(r);
        }
        let (il, op) = (&m[Method::VanillaIl.index()], &m[Method::Opgp.index()]);
        for (d, (_, f)) in self.paired.iter_mut().zip(RATES) {
            d.add(f(il), f(op));
        }
        self.push_worst(WorstScene {
            scenario_id: scenario_id.to_string(),
            events: 4 * u8::from(op.overlap) + 2 * u8::from(op.offroad) + u8::from(op.offroute),
            divergence_m: op.log_divergence_m,
        });
    }

    fn push_worst(&mut self, w: WorstScene) {
        if self.keep_worst == 0 {
            return;
        }
        self.worst.push(w);
        self.worst.sort_by(|a, b| {
            b.events
                .cmp(&a.events)
                .then(b.divergence_m.total_cmp(&a.divergence_m))
                .then_with(|| a.scenario_id.cmp(&b.scenario_id))
        });
        self.worst.truncate(self.keep_worst);
    }

    /// Adds another shard's accumulator: the result equals one run over both shards' scenes.
    pub fn merge(&mut self, o: &Self) {
        self.scenes += o.scenes;
        for (mine, theirs) in [
            (&mut self.skipped, &o.skipped),
            (&mut self.agent_fallbacks, &o.agent_fallbacks),
            (&mut self.replan_failures, &o.replan_failures),
        ] {
            for (k, v) in theirs {
                *mine.entry(k.clone()).or_default() += v;
            }
        }
        self.replans += o.replans;
        self.stage2_fallbacks += o.stage2_fallbacks;
        for (a, b) in self.methods.iter_mut().zip(&o.methods) {
            a.merge(b);
        }
        for (a, b) in self.paired.iter_mut().zip(&o.paired) {
            a.merge(b);
        }
        self.keep_worst = self.keep_worst.max(o.keep_worst);
        for w in &o.worst {
            self.push_worst(w.clone());
        }
    }
}

/// Wall-clock seconds of the closed-loop part (not in the report; merged parts add up).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopTimings {
    /// Scene setup and features of the simulated scenes.
    pub features_s: f64,
    /// Stage 1.
    pub stage1_s: f64,
    /// Stage 2.
    pub stage2_s: f64,
    /// Stepping the worlds (agents, tracker).
    pub sim_s: f64,
    /// Metrics.
    pub metrics_s: f64,
    /// Everything.
    pub total_s: f64,
    /// Simulated scene-steps (one step of one scene: its four rollouts).
    pub scene_steps: u64,
    /// Samples through stage 1.
    pub stage1_samples: u64,
}

impl ClosedLoopTimings {
    /// Adds another part's timings.
    pub fn merge(&mut self, o: &Self) {
        self.features_s += o.features_s;
        self.stage1_s += o.stage1_s;
        self.stage2_s += o.stage2_s;
        self.sim_s += o.sim_s;
        self.metrics_s += o.metrics_s;
        self.total_s += o.total_s;
        self.scene_steps += o.scene_steps;
        self.stage1_samples += o.stage1_samples;
    }

    /// Simulated scene-steps per second of the whole closed-loop part.
    pub fn scene_steps_per_s(&self) -> f64 {
        self.scene_steps as f64 / self.total_s.max(1e-9)
    }
}

/// The closed-loop section of a shard's partial result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopPart {
    /// The protocol.
    pub config: ClosedLoopConfig,
    /// The sums.
    pub accumulator: ClosedLoopAccumulator,
    /// Timings.
    pub timings: ClosedLoopTimings,
}

impl ClosedLoopPart {
    /// Empty, for `config`.
    pub fn new(config: &ClosedLoopConfig) -> Self {
        Self {
            config: config.clone(),
            accumulator: ClosedLoopAccumulator::new(config),
            timings: ClosedLoopTimings::default(),
        }
    }

    /// Adds another shard's part (same config; the caller checks).
    pub fn merge(&mut self, o: &Self) {
        self.accumulator.merge(&o.accumulator);
        self.timings.merge(&o.timings);
    }
}
