//! `metrics::stats` against hand-derived values.

use opgp::metrics::stats::{mcnemar_exact, t_interval_95, t_quantile_975, wilson_95};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn wilson_interval_matches_hand_values() {
    // k = 0, n = 10: centre = (z²/20)/(1 + z²/10), half = z/(1 + z²/10)·√(z²/400), z = 1.95996.
    let z2 = 1.959_963_984_540_054f64.powi(2);
    let centre = (z2 / 20.0) / (1.0 + z2 / 10.0);
    let half = 1.959_963_984_540_054 / (1.0 + z2 / 10.0) * (z2 / 400.0f64).sqrt();
    let [lo, hi] = wilson_95(0, 10);
    assert!(close(lo, 0.0, 1e-12) && close(hi, centre + half, 1e-12), "{lo} {hi}");
    assert!(close(hi, 0.277_532, 1e-6), "{hi}");
    // k = 5, n = 10: symmetric around 0.5, the textbook [0.2366, 0.7634].
    let [lo, hi] = wilson_95(5, 10);
    assert!(close(lo, 0.236_593, 1e-6) && close(hi, 0.763_407, 1e-6), "{lo} {hi}");
    assert_eq!(wilson_95(3, 0), [0.0, 1.0]);
    let [lo, hi] = wilson_95(10, 10);
    assert!(close(hi, 1.0, 1e-12) && lo < 1.0 && lo > 0.69, "{lo} {hi}");
}

#[test]
fn t_interval_matches_hand_values() {
    // t(0.975, 1) = tan(0.475π) = 12.7062; values {0, 2}: mean 1, s = √2, s/√2 = 1.
    assert!(close(t_quantile_975(1), (0.475 * std::f64::consts::PI).tan(), 1e-6));
    // t(0.975, 2): for 2 dof the CDF inverts in closed form, t = (2p−1)·√(2/(1−(2p−1)²)).
    let a: f64 = 2.0 * 0.975 - 1.0;
    assert!(close(t_quantile_975(2), a * (2.0 / (1.0 - a * a)).sqrt(), 1e-6));
    assert!(close(t_quantile_975(2), 4.302_653, 1e-5));
    let [lo, hi] = t_interval_95(2, 2.0, 4.0);
    let t1 = (0.475 * std::f64::consts::PI).tan();
    assert!(close(lo, 1.0 - t1, 1e-6) && close(hi, 1.0 + t1, 1e-6), "{lo} {hi}");
    // Constant values: zero width; one value: a point; none: [0, 0].
    assert_eq!(t_interval_95(4, 12.0, 36.0), [3.0, 3.0]);
    assert_eq!(t_interval_95(1, 7.0, 49.0), [7.0, 7.0]);
    assert_eq!(t_interval_95(0, 0.0, 0.0), [0.0, 0.0]);
    // Large n approaches the normal interval.
    assert!(close(t_quantile_975(100_000), 1.959_99, 1e-4));
}

#[test]
fn mcnemar_exact_matches_the_binomial_sums() {
    // 5 vs 0 discordant pairs: 2·(½)⁵ = 0.0625.
    assert!(close(mcnemar_exact(5, 0), 0.0625, 1e-12));
    assert!(close(mcnemar_exact(0, 5), 0.0625, 1e-12));
    // 6 vs 2: 2·(1 + 8 + 28)/256 = 0.2890625.
    assert!(close(mcnemar_exact(6, 2), 74.0 / 256.0, 1e-12));
    // Balanced and empty: 1.
    assert_eq!(mcnemar_exact(3, 3), 1.0);
    assert_eq!(mcnemar_exact(0, 0), 1.0);
}
