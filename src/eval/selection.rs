//! Which of the network's k plans becomes "the plan": Vanilla-IL's answer and stage 2's
//! initial plan.
//!
//! The paper takes the top-scoring mode ([`PlanSelection::TopScore`]). The score head is
//! trained as a classifier of the closest mode (cross-entropy on the min-FDE mode), so its
//! softmax is a distribution over which mode the log will end nearest; where two or three
//! modes share the mass, the mode with the most mass can sit at one end of them and miss by
//! the whole spread. [`PlanSelection::MinExpectedFde`] is the Bayes decision for the L2 error
//! at 5 s under that distribution: the mode whose end point is nearest, on average, to the
//! other modes' end points weighted by their probabilities.

use serde::{Deserialize, Serialize};

use super::stage1::Plan;
use crate::shapes::N_STEPS;

/// The rule that picks one plan of k from the network's plans and scores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum PlanSelection {
    /// The top-scoring mode (the paper, the released code): the first maximum; NaN scores
    /// never win.
    #[default]
    TopScore,
    /// The mode `i` minimising `Σ_j p_j · ‖end_i − end_j‖`, `p = softmax(scores)` and `end` the
    /// plan's (x, y) at 5 s: the expected L2 error at 5 s if the log ends at mode `j`'s end
    /// with probability `p_j`. Modes with a non-finite end or score carry no weight and are
    /// never chosen; the first minimum wins; with no finite mode, the top score's choice.
    MinExpectedFde,
}

impl PlanSelection {
    /// Index of the chosen plan among `plans` with `scores` (logits; equal lengths).
    pub fn choose(self, plans: &[Plan], scores: &[f32]) -> usize {
        match self {
            Self::TopScore => top_score(scores),
            Self::MinExpectedFde => {
                min_expected_fde(plans, scores).unwrap_or_else(|| top_score(scores))
            }
        }
    }
}

/// Index of the first maximum score; NaN never wins; 0 for an empty or all-NaN slice.
pub fn top_score(scores: &[f32]) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, &s) in scores.iter().enumerate() {
        if s > best.1 {
            best = (i, s);
        }
    }
    best.0
}

fn min_expected_fde(plans: &[Plan], scores: &[f32]) -> Option<usize> {
    let ends: Vec<Option<[f64; 2]>> = plans
        .iter()
        .zip(scores)
        .map(|(p, &s)| {
            let [x, y, _] = p[N_STEPS - 1];
            (x.is_finite() && y.is_finite() && s.is_finite())
                .then_some([f64::from(x), f64::from(y)])
        })
        .collect();
    // Softmax over the usable modes, shifted by their maximum so that exp cannot overflow.
    let top = ends
        .iter()
        .zip(scores)
        .filter(|(e, _)| e.is_some())
        .map(|(_, &s)| f64::from(s))
        .fold(f64::NEG_INFINITY, f64::max);
    let weights: Vec<f64> = ends
        .iter()
        .zip(scores)
        .map(|(e, &s)| if e.is_some() { (f64::from(s) - top).exp() } else { 0.0 })
        .collect();
    let mut best: Option<(usize, f64)> = None;
    for (i, ei) in ends.iter().enumerate() {
        let Some(a) = ei else { continue };
        let risk: f64 = ends
            .iter()
            .zip(&weights)
            .filter_map(|(ej, &w)| ej.map(|b| w * (a[0] - b[0]).hypot(a[1] - b[1])))
            .sum();
        if best.is_none_or(|(_, r)| risk < r) {
            best = Some((i, risk));
        }
    }
    best.map(|(i, _)| i)
}
