//! Uncertainty of the planning tables: 95 % intervals and the scene-paired comparison.
//!
//! Everything here is computed from sums that merge exactly across shards (counts, Σx, Σx²), so
//! an interval of merged shards is the interval of the unsharded run, recomputed from the
//! merged sums, never an average of per-shard intervals.
//!
//! - Rates: Wilson's score interval (Wilson 1927), which stays inside [0, 1] and is sensible at
//!   0 or n events, unlike the normal approximation.
//! - Means: Student's t interval, mean ± t₀.₉₇₅,ₙ₋₁ · s/√n with the sample standard deviation
//!   s; the per-scene values are independent across scenes, and with hundreds of scenes the
//!   interval is close to a bootstrap's while needing only Σx and Σx².
//! - Paired comparison of two methods on the same scenes: McNemar's exact test, the two-sided
//!   binomial test of the discordant pairs (b = first method only, c = second only) against
//!   p = ½.

use statrs::distribution::{Binomial, ContinuousCDF, DiscreteCDF, StudentsT};

/// The standard normal's 97.5 % quantile.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// Wilson's 95 % score interval of a rate with `k` events in `n` trials; `[0, 1]` when n = 0.
pub fn wilson_95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, k.min(n) as f64 / n as f64);
    let z2 = Z_95 * Z_95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z_95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Student's t 95 % interval of a mean from `n` values with sum `sum` and sum of squares
/// `sum_sq`. One value gives `[mean, mean]` (no spread can be estimated: reported as a point,
/// never as a fake width); none gives `[0, 0]`.
pub fn t_interval_95(n: u64, sum: f64, sum_sq: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 0.0];
    }
    let nf = n as f64;
    let mean = sum / nf;
    if n == 1 {
        return [mean, mean];
    }
    // Sample variance from the sums; clamped at 0 against rounding of nearly equal values.
    let var = ((sum_sq - sum * sum / nf) / (nf - 1.0)).max(0.0);
    let half = t_quantile_975(n - 1) * (var / nf).sqrt();
    [mean - half, mean + half]
}

/// Student's t 97.5 % quantile with `dof` degrees of freedom (`dof` ≥ 1).
pub fn t_quantile_975(dof: u64) -> f64 {
    match StudentsT::new(0.0, 1.0, dof.max(1) as f64) {
        Ok(t) => t.inverse_cdf(0.975),
        Err(_) => Z_95,
    }
}

/// McNemar's exact two-sided p-value for `b` and `c` discordant pairs:
/// min(1, 2·P(X ≤ min(b, c))) with X ~ Binomial(b + c, ½); 1 when there are none.
pub fn mcnemar_exact(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    match Binomial::new(0.5, n) {
        Ok(bin) => (2.0 * bin.cdf(b.min(c))).min(1.0),
        Err(_) => 1.0,
    }
}
