//! `PlanSelection`: which network plan is Vanilla-IL's, against hand-derived risks and a
//! brute-force expectation.

use opgp::eval::stage1::Plan;
use opgp::eval::{EvalConfig, PlanSelection};
use opgp::shapes::N_STEPS;

/// A plan ending at (x, y) (every step there: only the 5 s point matters).
fn ending_at(x: f32, y: f32) -> Plan {
    [[x, y, 0.0]; N_STEPS]
}

#[test]
fn min_expected_fde_takes_the_middle_of_the_mass() {
    // Ends at x = 0, 10, 11 with p = 0.4, 0.3, 0.3 (logits ln p). Expected L2 at 5 s:
    // mode 0: 0.3·10 + 0.3·11 = 6.3; mode 1: 0.4·10 + 0.3·1 = 4.3; mode 2: 0.4·11 + 0.3·1 = 4.7.
    let plans = [ending_at(0.0, 0.0), ending_at(10.0, 0.0), ending_at(11.0, 0.0)];
    let scores = [0.4f32.ln(), 0.3f32.ln(), 0.3f32.ln()];
    assert_eq!(PlanSelection::TopScore.choose(&plans, &scores), 0);
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &scores), 1);
    // Logits are shift-invariant, and a dominant mode is chosen by both rules.
    let shifted = scores.map(|s| s + 80.0);
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &shifted), 1);
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &[5.0, 0.0, 0.0]), 0);
}

#[test]
fn min_expected_fde_matches_brute_force() {
    // Pseudo-random 2-D ends and logits; the expectation written out with explicit
    // probabilities in f64.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for case in 0..200 {
        let k = 2 + case % 7;
        let plans: Vec<Plan> = (0..k)
            .map(|_| ending_at((next() * 60.0) as f32, (next() * 8.0 - 4.0) as f32))
            .collect();
        let scores: Vec<f32> = (0..k).map(|_| (next() * 6.0 - 3.0) as f32).collect();
        let z: f64 = scores.iter().map(|&s| f64::from(s).exp()).sum();
        let risk = |i: usize| -> f64 {
            let [xi, yi, _] = plans[i][N_STEPS - 1];
            (0..k)
                .map(|j| {
                    let [xj, yj, _] = plans[j][N_STEPS - 1];
                    f64::from(scores[j]).exp() / z * f64::from(xi - xj).hypot(f64::from(yi - yj))
                })
                .sum()
        };
        let chosen = PlanSelection::MinExpectedFde.choose(&plans, &scores);
        let best = (0..k).map(risk).fold(f64::INFINITY, f64::min);
        assert!(risk(chosen) <= best + 1e-9, "case {case}: {} vs {best}", risk(chosen));
    }
}

#[test]
fn non_finite_modes_are_never_chosen() {
    let nan = f32::NAN;
    // A NaN end carries no weight and is not chosen, though it has the top score.
    let plans = [ending_at(nan, 0.0), ending_at(10.0, 0.0), ending_at(30.0, 0.0)];
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &[9.0, 0.0, 1.0]), 2);
    // A NaN score likewise; with ends 0 and 30 left at equal scores the first minimum wins.
    let plans = [ending_at(0.0, 0.0), ending_at(10.0, 0.0), ending_at(30.0, 0.0)];
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &[0.0, nan, 0.0]), 0);
    // Nothing usable: the top-scoring rule's answer (NaN never wins, so mode 0).
    let plans = [ending_at(nan, 0.0), ending_at(0.0, nan)];
    assert_eq!(PlanSelection::MinExpectedFde.choose(&plans, &[1.0, 2.0]), 1);
    assert_eq!(PlanSelection::TopScore.choose(&plans, &[nan, nan]), 0);
    // One mode (the constant-velocity baseline): always that one.
    assert_eq!(PlanSelection::MinExpectedFde.choose(&[ending_at(3.0, 0.0)], &[1.0]), 0);
}

#[test]
fn plan_selection_is_a_config_knob() {
    assert_eq!(EvalConfig::default().plan_selection, PlanSelection::TopScore, "the paper's rule");
    let cfg: EvalConfig =
        toml::from_str("plan_selection = \"min_expected_fde\"").expect("valid TOML");
    assert_eq!(cfg.plan_selection, PlanSelection::MinExpectedFde);
    assert!(toml::from_str::<EvalConfig>("plan_selection = \"best\"").is_err());
}
