//! Exact sums of Table I, so N merged shards give the single run's numbers bit for bit.
//!
//! Counts are `u64`; metric values are added in fixed point (`i128`): Σx in 2⁻⁴⁰ (values
//! clamped to ±10⁹ first) and Σx² in 2⁻²⁰ (squares clamped to 10¹²), so no sum can overflow
//! and integer addition makes the merge order irrelevant. The quantisation (10⁻¹² m for means,
//! 10⁻⁶ m² for squares) is far below f32 precision of the per-scene metrics. Intervals are
//! computed from the merged sums ([`crate::metrics::stats`]), never averaged across shards.

use serde::{Deserialize, Serialize};

use crate::metrics::planning::{Comfort, PlanningMetrics};
use crate::metrics::stats::{mcnemar_exact, t_interval_95, wilson_95};

/// Fixed-point scale of value sums (2⁴⁰).
pub const FIX: f64 = (1u64 << 40) as f64;
/// Fixed-point scale of squared-value sums (2²⁰).
pub const FIX_SQ: f64 = (1u64 << 20) as f64;
/// Values are clamped to ±this before fixing.
const CLAMP: f64 = 1e9;
/// Squares are clamped to this before fixing.
const CLAMP_SQ: f64 = 1e12;

/// A value in 2⁻⁴⁰ fixed point.
pub fn fix(v: f32) -> i128 {
    (f64::from(v).clamp(-CLAMP, CLAMP) * FIX).round() as i128
}

/// Sum / count as f64 (0 when the count is 0).
pub fn fixed_mean(sum: i128, n: u64) -> f64 {
    if n == 0 { 0.0 } else { sum as f64 / FIX / n as f64 }
}

/// Count, Σx and Σx² of the finite values of one metric.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Moments {
    /// Values counted.
    pub n: u64,
    /// Σx, 2⁻⁴⁰ fixed point.
    pub sum: i128,
    /// Σx², 2⁻²⁰ fixed point.
    pub sum_sq: i128,
}

impl Moments {
    /// Adds `v` if finite; returns whether it was counted.
    pub fn add(&mut self, v: impl Into<f64>) -> bool {
        let x: f64 = v.into();
        if !x.is_finite() {
            return false;
        }
        let x = x.clamp(-CLAMP, CLAMP);
        self.n += 1;
        self.sum += (x * FIX).round() as i128;
        self.sum_sq += ((x * x).min(CLAMP_SQ) * FIX_SQ).round() as i128;
        true
    }

    /// Adds another shard's sums.
    pub fn merge(&mut self, o: &Self) {
        self.n += o.n;
        self.sum += o.sum;
        self.sum_sq += o.sum_sq;
    }

    /// The mean; `None` when empty (a mean over zero values is not 0: reports print `null`
    /// / `–`).
    pub fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| fixed_mean(self.sum, self.n))
    }

    /// Student's t 95 % interval of the mean ([`t_interval_95`]).
    pub fn ci95(&self) -> [f64; 2] {
        t_interval_95(self.n, self.sum as f64 / FIX, self.sum_sq as f64 / FIX_SQ)
    }
}

/// A rate's numerator and denominator.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Count {
    /// Events.
    pub k: u64,
    /// Trials.
    pub n: u64,
}

impl Count {
    /// Adds one trial.
    pub fn add(&mut self, event: bool) {
        self.n += 1;
        self.k += u64::from(event);
    }

    /// Adds another shard's counts.
    pub fn merge(&mut self, o: &Self) {
        self.k += o.k;
        self.n += o.n;
    }

    /// k / n; `None` when n = 0 (0 of 0 is no rate, not 0 %: reports print `null` / `–`).
    pub fn rate(&self) -> Option<f64> {
        (self.n > 0).then(|| self.k as f64 / self.n as f64)
    }

    /// Wilson's 95 % interval ([`wilson_95`]).
    pub fn ci95(&self) -> [f64; 2] {
        wilson_95(self.k, self.n)
    }
}

/// Why a scene has no value for a metric.
pub mod unscored {
    /// The plan has a non-finite value.
    pub const INVALID_PLAN: &str = "invalid_plan";
    /// The logged future is invalid at the step the metric needs.
    pub const GT_INVALID: &str = "gt_invalid";
    /// The logged future is not valid at all 50 steps (comfort of the log).
    pub const LOG_INCOMPLETE: &str = "log_incomplete";
}

/// Exact sums of [`PlanningMetrics`] for one method (a Table I row).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExactPlanning {
    /// Scenes.
    pub n: u64,
    /// L2 at 1/3/5 s over the scenes whose plan is valid and ground truth valid there.
    pub l2: [Moments; 3],
    /// Scenes whose ground truth is invalid at 1/3/5 s (plan valid).
    pub l2_gt_invalid: [u64; 3],
    /// ADE over the valid steps.
    pub ade: Moments,
    /// Scenes without a valid ground-truth step (plan valid).
    pub ade_gt_invalid: u64,
    /// acc, jerk, lat_acc, lat_acc_normal over the valid plans.
    pub comfort: [Moments; 4],
    /// Scenes with a collision, grid rule (invalid plans included).
    pub collisions: u64,
    /// Scenes with a collision, box rule (invalid plans included).
    pub collisions_box: u64,
    /// Box-rule collisions whose first contact is a follower driving into the ego's rear.
    #[serde(default)]
    pub collisions_box_rear_end: u64,
    /// Plans with a non-finite value.
    pub invalid_plans: u64,
    /// Plans off route (invalid plans included).
    pub off_route: u64,
    /// Off route where the ground truth is on route / ground truth on route.
    pub off_route_rel: Count,
    /// Plans through a red light.
    pub red_light: u64,
    /// Through a red light where the ground truth is not / ground truth not through one.
    pub red_light_rel: Count,
}

impl ExactPlanning {
    /// Adds one scene.
    pub fn add(&mut self, m: &PlanningMetrics) {
        self.n += 1;
        for i in 0..3 {
            if !m.invalid && !self.l2[i].add(m.l2_m[i]) {
                self.l2_gt_invalid[i] += 1;
            }
        }
        if !m.invalid && !self.ade.add(m.ade_m) {
            self.ade_gt_invalid += 1;
        }
        if !m.invalid {
            for (s, v) in self.comfort.iter_mut().zip(m.comfort.values()) {
                s.add(v);
            }
        }
        self.collisions += u64::from(m.collision);
        self.collisions_box += u64::from(m.collision_box);
        self.collisions_box_rear_end += u64::from(m.collision_box_rear_end);
        self.invalid_plans += u64::from(m.invalid);
        self.off_route += u64::from(m.off_route);
        if !m.gt_off_route {
            self.off_route_rel.add(m.off_route);
        }
        self.red_light += u64::from(m.red_light);
        if !m.gt_red_light {
            self.red_light_rel.add(m.red_light);
        }
    }

    /// Adds another shard's sums.
    pub fn merge(&mut self, o: &Self) {
        self.n += o.n;
        for i in 0..3 {
            self.l2[i].merge(&o.l2[i]);
            self.l2_gt_invalid[i] += o.l2_gt_invalid[i];
        }
        self.ade.merge(&o.ade);
        self.ade_gt_invalid += o.ade_gt_invalid;
        for (a, b) in self.comfort.iter_mut().zip(&o.comfort) {
            a.merge(b);
        }
        self.collisions += o.collisions;
        self.collisions_box += o.collisions_box;
        self.collisions_box_rear_end += o.collisions_box_rear_end;
        self.invalid_plans += o.invalid_plans;
        self.off_route += o.off_route;
        self.off_route_rel.merge(&o.off_route_rel);
        self.red_light += o.red_light;
        self.red_light_rel.merge(&o.red_light_rel);
    }
}

/// Comfort sums of a trajectory that is not a method's plan: the logged future (the paper's
/// "Vanilla-Test" row), counted only where all 50 logged steps are valid.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExactComfort {
    /// Scenes seen.
    pub n: u64,
    /// acc, jerk, lat_acc, lat_acc_normal.
    pub comfort: [Moments; 4],
    /// Scenes whose logged future is not valid at every step (not scored).
    pub incomplete: u64,
}

impl ExactComfort {
    /// Adds one scene: its comfort, or `None` when the trajectory is incomplete.
    pub fn add(&mut self, c: Option<Comfort>) {
        self.n += 1;
        match c {
            Some(c) => {
                for (s, v) in self.comfort.iter_mut().zip(c.values()) {
                    s.add(v);
                }
            }
            None => self.incomplete += 1,
        }
    }

    /// Adds another shard's sums.
    pub fn merge(&mut self, o: &Self) {
        self.n += o.n;
        self.incomplete += o.incomplete;
        for (a, b) in self.comfort.iter_mut().zip(&o.comfort) {
            a.merge(b);
        }
    }
}

/// Discordant pairs of one event (a collision) for two methods on the same scenes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Discordance {
    /// Scenes where the first method has the event and the second not.
    pub first_only: u64,
    /// Scenes where the second has it and the first not.
    pub second_only: u64,
}

impl Discordance {
    /// Adds one scene.
    pub fn add(&mut self, first: bool, second: bool) {
        self.first_only += u64::from(first && !second);
        self.second_only += u64::from(second && !first);
    }

    /// Adds another shard's counts.
    pub fn merge(&mut self, o: &Self) {
        self.first_only += o.first_only;
        self.second_only += o.second_only;
    }

    /// McNemar's exact two-sided p-value ([`mcnemar_exact`]).
    pub fn p_value(&self) -> f64 {
        mcnemar_exact(self.first_only, self.second_only)
    }
}
