//! The closed-loop section of the report: `closed_loop.<method>.<metric>` for every method,
//! `ci95.<metric> = [lo, hi]` (Wilson for rates, Student t for means), the paired OPGP vs
//! Vanilla-IL comparison per rate (`removed`, `added`, McNemar's exact `p_value`), and the
//! Markdown table printed beside Table I. A pure function of the accumulator, so merged
//! shards print the same bytes as one run.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::accumulate::{MEANS, MethodSums, RATES};
use super::{ClosedLoopAccumulator, ClosedLoopConfig, METHODS, Method};
use crate::eval::report::{fixed, percent};

/// One method's closed-loop metrics (definitions in [`crate::sim::metrics`]); a rate or mean
/// over zero scenes is `None` (JSON `null`, Markdown `–`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopRow {
    /// Scenes where the ego's box overlaps another object's.
    pub overlap_rate: Option<f64>,
    /// Scenes where the ego's box crosses a road edge.
    pub offroad_rate: Option<f64>,
    /// Scenes where the ego gets more than 5 m from the route path.
    pub offroute_rate: Option<f64>,
    /// Scenes where the ego crosses a red light's stop line.
    pub red_light_rate: Option<f64>,
    /// Route progress over the log's, mean over the scenes where the log advances at least
    /// `min_log_progress_m` (null when there is none).
    pub progress_ratio: Option<f64>,
    /// Scenes with a step outside |a| ≤ 6 m/s², |κ| ≤ 0.3 1/m.
    pub kinematic_infeasibility_rate: Option<f64>,
    /// Mean distance to the logged ego, m.
    pub log_divergence_m: Option<f64>,
    /// Mean |longitudinal jerk|, m/s³.
    pub jerk: Option<f64>,
    /// Mean |longitudinal acceleration|, m/s².
    pub acc: Option<f64>,
    /// Mean |lateral acceleration|, m/s².
    pub lat_acc: Option<f64>,
    /// Mean time of the first overlap over the scenes that overlap, s (null: none).
    pub time_to_first_overlap_s: Option<f64>,
    /// Scenes.
    pub scenes: u64,
    /// Scenes with an overlap.
    pub overlaps: u64,
    /// Scenes in `progress_ratio`.
    pub progress_scenes: u64,
    /// 95 % interval of each metric above.
    pub ci95: BTreeMap<String, [f64; 2]>,
}

impl ClosedLoopRow {
    /// The row of one method's sums.
    pub fn of(m: &MethodSums) -> Self {
        let rate = |name: &str| RATES.iter().position(|(n, _)| *n == name).map(|i| m.rates[i]);
        let mean = |name: &str| MEANS.iter().position(|(n, _)| *n == name).map(|i| m.means[i]);
        let r = |name| rate(name).and_then(|s| s.rate());
        let mu = |name| mean(name).and_then(|s| s.mean());
        let mut ci95 = BTreeMap::new();
        for (i, (name, _)) in RATES.iter().enumerate().filter(|(i, _)| m.rates[*i].n > 0) {
            ci95.insert(name.to_string(), m.rates[i].ci95());
        }
        for (i, (name, _)) in MEANS.iter().enumerate().filter(|(i, _)| m.means[*i].n > 0) {
            ci95.insert(name.to_string(), m.means[i].ci95());
        }
        let first = mean("time_to_first_overlap_s").unwrap_or_default();
        Self {
            overlap_rate: r("overlap_rate"),
            offroad_rate: r("offroad_rate"),
            offroute_rate: r("offroute_rate"),
            red_light_rate: r("red_light_rate"),
            progress_ratio: mean("progress_ratio").and_then(|m| m.mean()),
            kinematic_infeasibility_rate: r("kinematic_infeasibility_rate"),
            log_divergence_m: mu("log_divergence_m"),
            jerk: mu("jerk"),
            acc: mu("acc"),
            lat_acc: mu("lat_acc"),
            time_to_first_overlap_s: first.mean(),
            scenes: m.rates.first().map_or(0, |s| s.n),
            overlaps: rate("overlap_rate").map_or(0, |s| s.k),
            progress_scenes: mean("progress_ratio").map_or(0, |s| s.n),
            ci95,
        }
    }
}

/// OPGP vs Vanilla-IL on the same scenes for one rate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PairedRow {
    /// Scenes where Vanilla-IL has the event and OPGP not.
    pub removed: u64,
    /// Scenes where OPGP has the event and Vanilla-IL not.
    pub added: u64,
    /// McNemar's exact two-sided p-value.
    pub p_value: f64,
}

/// `closed_loop` in the report JSON.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopReport {
    /// `log` or `idm`.
    pub agents: String,
    /// Seconds between replans.
    pub replan_s: f64,
    /// Seconds simulated.
    pub horizon_s: f64,
    /// Scenes simulated.
    pub scenes: u64,
    /// Scenes not simulated, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// Agents that replayed the log because their path was unusable, by reason.
    pub agent_fallbacks: BTreeMap<String, u64>,
    /// Replans that kept the previous plan, by reason.
    pub replan_failures: BTreeMap<String, u64>,
    /// Replans of the network methods.
    pub replans: u64,
    /// OPGP replans without a stage-2 problem (the network plan was used).
    pub stage2_fallbacks: u64,
    /// The logged ego replayed (sanity row).
    pub log: ClosedLoopRow,
    /// Constant speed and heading.
    pub constant_velocity: ClosedLoopRow,
    /// Stage 1's top plan.
    pub vanilla_il: ClosedLoopRow,
    /// Stage 1 + stage 2.
    pub opgp: ClosedLoopRow,
    /// OPGP vs Vanilla-IL per rate.
    pub opgp_vs_il: BTreeMap<String, PairedRow>,
    /// Scenes kept for pictures, worst OPGP rollout first.
    pub worst: Vec<String>,
}

impl ClosedLoopReport {
    /// The report of an accumulator made with `cfg`.
    pub fn new(acc: &ClosedLoopAccumulator, cfg: &ClosedLoopConfig) -> Self {
        let row = |m: Method| acc.methods.get(m.index()).map(ClosedLoopRow::of).unwrap_or_default();
        let opgp_vs_il = RATES
            .iter()
            .zip(&acc.paired)
            .map(|((name, _), d)| {
                let p =
                    PairedRow { removed: d.first_only, added: d.second_only, p_value: d.p_value() };
                (name.to_string(), p)
            })
            .collect();
        Self {
            agents: cfg.agents.name().to_string(),
            replan_s: cfg.replan_s,
            horizon_s: cfg.horizon_s,
            scenes: acc.scenes,
            skipped: acc.skipped.clone(),
            agent_fallbacks: acc.agent_fallbacks.clone(),
            replan_failures: acc.replan_failures.clone(),
            replans: acc.replans,
            stage2_fallbacks: acc.stage2_fallbacks,
            log: row(Method::Log),
            constant_velocity: row(Method::ConstantVelocity),
            vanilla_il: row(Method::VanillaIl),
            opgp: row(Method::Opgp),
            opgp_vs_il,
            worst: acc.worst.iter().map(|w| w.scenario_id.clone()).collect(),
        }
    }

    /// The row of `m`.
    pub fn row(&self, m: Method) -> &ClosedLoopRow {
        match m {
            Method::Log => &self.log,
            Method::ConstantVelocity => &self.constant_velocity,
            Method::VanillaIl => &self.vanilla_il,
            Method::Opgp => &self.opgp,
        }
    }

    /// The closed-loop table in Markdown (rates in %).
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let counted = |m: &BTreeMap<String, u64>| {
            if m.is_empty() {
                "none".to_string()
            } else {
                m.iter().map(|(k, v)| format!("{v} {k}")).collect::<Vec<_>>().join(", ")
            }
        };
        let _ = writeln!(
            s,
            "\nClosed loop ({} agents, replanning every {} s, {} s simulated): {} scenes; skipped: {}; agents on log replay: {}; replans keeping the previous plan: {} of {}\n",
            self.agents,
            self.replan_s,
            self.horizon_s,
            self.scenes,
            counted(&self.skipped),
            counted(&self.agent_fallbacks),
            counted(&self.replan_failures),
            self.replans
        );
        let _ = writeln!(
            s,
            "| method | overlap % | off-road % | off-route % | red-light % | progress | infeasible % | log div m | jerk | acc | lat acc | 1st overlap s |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
        for m in METHODS {
            let r = self.row(m);
            let overlap = match (r.overlap_rate, r.ci95.get("overlap_rate")) {
                (Some(v), Some(o)) => {
                    format!("{:.1} [{:.1}, {:.1}]", 100.0 * v, 100.0 * o[0], 100.0 * o[1])
                }
                (v, _) => percent(v, 1),
            };
            let _ = writeln!(
                s,
                "| {} | {overlap} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                m.label(),
                percent(r.offroad_rate, 1),
                percent(r.offroute_rate, 1),
                percent(r.red_light_rate, 1),
                fixed(r.progress_ratio, 3),
                percent(r.kinematic_infeasibility_rate, 1),
                fixed(r.log_divergence_m, 2),
                fixed(r.jerk, 2),
                fixed(r.acc, 2),
                fixed(r.lat_acc, 2),
                fixed(r.time_to_first_overlap_s, 1)
            );
        }
        let _ = write!(s, "\nOPGP vs Vanilla-IL on the same scenes (McNemar's exact test):");
        for (name, p) in &self.opgp_vs_il {
            let _ = write!(
                s,
                " {name}: {} removed, {} added, p = {:.3};",
                p.removed, p.added, p.p_value
            );
        }
        let _ = writeln!(
            s,
            "\nOverlap: ego box vs every object present at each 0.1 s step (95 % Wilson interval in brackets); progress: route progress over the log's; infeasible: |a| > 6 m/s² or |κ| > 0.3 1/m at some step (Waymax's inverse bicycle model)."
        );
        s
    }
}

impl crate::eval::EvalReport {
    /// The report with its closed-loop section from a partial's `closed_loop` part.
    pub fn with_closed_loop(mut self, part: Option<&super::ClosedLoopPart>) -> Self {
        self.closed_loop = part.map(|c| ClosedLoopReport::new(&c.accumulator, &c.config));
        self
    }
}
