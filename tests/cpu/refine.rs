//! CPU-only tests of the stage-2 refiner: closed-form Jacobians against central finite
//! differences, the suffix-sum normal equations against dense JᵀJ, Frenet geometry, behaviour
//! on constructed scenes, and edge cases. No GPU needed.

use crate::common::refine as common_refine;

use common_refine::{batch_of, edge, edge_case_batch, straight_scene};
use opgp::gpu::layout::{GnParams, GnProblem};
use opgp::refine::cpu::gauss_newton::{block_costs, linearize_d, linearize_s};
use opgp::refine::problem::{self, ProblemView};
use opgp::refine::{
    Block, N_BLOCKS, N_VARS, ReferenceLine, RefineBatch, Refiner, RefinerConfig, Termination,
};
use opgp::shapes::{CURRENT_LEN, GRID_PIXELS, N_PRED_FRAMES, N_STEPS, OCCUPANCY_LEN};

/// Small deterministic generator for the random problems.
struct Rng(u64);
impl Rng {
    fn f(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// A random problem with a red light, occupancy prefix sums and random variables.
#[allow(clippy::type_complexity, reason = "test fixture tuple")]
fn random_problem(
    rng: &mut Rng,
) -> (GnParams, GnProblem, [[f32; 2]; N_STEPS], Vec<[f32; 2]>, [f64; N_VARS]) {
    let cfg = RefinerConfig::default();
    let params = cfg.gn_params(1);
    let s_n = cfg.n_stations as usize;
    let problem = GnProblem {
        s0: 0.0,
        d0: rng.f(-0.5, 0.5) as f32,
        v0: rng.f(0.0, 15.0) as f32,
        a0: rng.f(-2.0, 2.0) as f32,
        dd0: rng.f(-0.5, 0.5) as f32,
        v_limit: rng.f(5.0, 20.0) as f32,
        s_red: rng.f(10.0, 40.0) as f32,
        ego_front_m: 2.4,
        has_red: 1,
        status: 0,
        _pad: [0; 2],
    };
    let mut targets = [[0.0f32; 2]; N_STEPS];
    for (k, t) in targets.iter_mut().enumerate() {
        *t = [(k as f64 * 0.1 * rng.f(5.0, 12.0)) as f32, rng.f(-1.0, 1.0) as f32];
    }
    // Per frame: masked column mass from a random first station, then exclusive prefix sums.
    let mut pq = vec![[0.0f32; 2]; 6 * (s_n + 1)];
    for f in 0..6 {
        let first = rng.f(50.0, 400.0) as usize;
        let (mut p, mut q) = (0.0f32, 0.0f32);
        for i in 0..s_n {
            let m = if i >= first { rng.f(0.0, 3.0) as f32 } else { 0.0 };
            p += m;
            q += (i as f32 * 0.1) * m;
            pq[f * (s_n + 1) + i + 1] = [p, q];
        }
    }
    let mut u = [0.0f64; N_VARS];
    for (i, x) in u.iter_mut().enumerate() {
        *x = if i < N_STEPS { rng.f(-1.0, 12.0) } else { rng.f(-1.0, 1.0) };
    }
    (params, problem, targets, pq, u)
}

#[test]
fn jacobian_matches_finite_difference() {
    let mut rng = Rng(1);
    let h = 1e-6;
    for trial in 0..8 {
        let (params, problem, targets, pq, u) = random_problem(&mut rng);
        let view = ProblemView { params: &params, problem: &problem, targets: &targets, pq: &pq };
        let j = problem::jacobian(&view, &u);
        let mut worst = [0.0f64; N_BLOCKS];
        for i in 0..N_VARS {
            let (mut up, mut dn) = (u, u);
            up[i] += h;
            dn[i] -= h;
            let (rp, rm) = (problem::residuals(&view, &up), problem::residuals(&view, &dn));
            for b in 0..N_BLOCKS {
                for k in 0..N_STEPS {
                    let fd = (rp[b][k] - rm[b][k]) / (2.0 * h);
                    let an = j[(b * N_STEPS + k) * N_VARS + i];
                    let err = (fd - an).abs() / (1.0 + an.abs());
                    worst[b] = worst[b].max(err);
                }
            }
        }
        for b in Block::ALL {
            assert!(
                worst[b as usize] < 1e-4,
                "trial {trial}: block {} Jacobian off by {:e}",
                b.name(),
                worst[b as usize]
            );
        }
    }
}

#[test]
fn every_block_is_exercised_by_the_random_problems() {
    let mut rng = Rng(2);
    let mut seen = [false; N_BLOCKS];
    for _ in 0..8 {
        let (params, problem, targets, pq, u) = random_problem(&mut rng);
        let view = ProblemView { params: &params, problem: &problem, targets: &targets, pq: &pq };
        for (s, c) in seen.iter_mut().zip(problem::block_costs(&view, &u)) {
            *s |= c > 0.0;
        }
    }
    assert!(seen.iter().all(|s| *s), "blocks with zero cost everywhere: {seen:?}");
}

#[test]
fn suffix_sum_normal_equations_match_dense_jtj() {
    let mut rng = Rng(3);
    for _ in 0..5 {
        let (params, problem, targets, pq, u) = random_problem(&mut rng);
        let view = ProblemView { params: &params, problem: &problem, targets: &targets, pq: &pq };
        let (h, b) = problem::normal_equations(&view, &u);
        let mut us = [0.0f32; N_STEPS];
        let mut ud = [0.0f32; N_STEPS];
        for k in 0..N_STEPS {
            us[k] = u[k] as f32;
            ud[k] = u[N_STEPS + k] as f32;
        }
        let (mut hs, mut bs) = ([0.0f32; N_STEPS * N_STEPS], [0.0f32; N_STEPS]);
        let (mut hd, mut bd) = ([0.0f32; N_STEPS * N_STEPS], [0.0f32; N_STEPS]);
        linearize_s(&view, &us, &mut hs, &mut bs);
        linearize_d(&view, &ud, &mut hd, &mut bd);
        let close = |a: f64, e: f64| (a - e).abs() <= 1e-3 * (1.0 + e.abs());
        for i in 0..N_STEPS {
            for jj in 0..=i {
                let (es, ed) = (h[i * N_VARS + jj], h[(N_STEPS + i) * N_VARS + N_STEPS + jj]);
                assert!(
                    close(f64::from(hs[i * N_STEPS + jj]), es),
                    "H_s[{i}][{jj}] {} vs {es}",
                    hs[i * N_STEPS + jj]
                );
                assert!(
                    close(f64::from(hd[i * N_STEPS + jj]), ed),
                    "H_d[{i}][{jj}] {} vs {ed}",
                    hd[i * N_STEPS + jj]
                );
                // No coupling between the two subsystems.
                assert_eq!(h[i * N_VARS + N_STEPS + jj], 0.0);
            }
            assert!(close(f64::from(bs[i]), b[i]), "b_s[{i}] {} vs {}", bs[i], b[i]);
            assert!(
                close(f64::from(bd[i]), b[N_STEPS + i]),
                "b_d[{i}] {} vs {}",
                bd[i],
                b[N_STEPS + i]
            );
        }
        let u32s: [f32; N_VARS] = u.map(|x| x as f32);
        let (c32, c64) = (block_costs(&view, &u32s), problem::block_costs(&view, &u));
        for b in 0..N_BLOCKS {
            assert!(
                (f64::from(c32[b]) - c64[b]).abs() <= 1e-3 * (1.0 + c64[b]),
                "cost {b}: {} vs {}",
                c32[b],
                c64[b]
            );
        }
    }
}

#[test]
fn reference_line_geometry_on_a_circle() {
    let r = 50.0f32;
    // Left-turning circle through the origin, heading +x at the origin.
    let route: Vec<[f32; 2]> = (0..400)
        .map(|i| {
            let a = i as f32 * 0.005 - 0.2;
            [r * a.sin(), r * (1.0 - a.cos())]
        })
        .collect();
    let line = ReferenceLine::from_polyline(&route, [0.0, 0.0], 1000, 0.1).expect("line");
    assert!(
        line.points[0][0].abs() < 1e-2 && line.points[0][1].abs() < 1e-2,
        "station 0 is the ego projection"
    );
    for i in [10, 300, 700] {
        assert!(
            (line.curvature[i] - 1.0 / r).abs() < 2e-3,
            "curvature {} at {i}",
            line.curvature[i]
        );
    }
    for (s, d) in [(5.0f32, 0.7f32), (42.0, -1.3), (80.0, 0.0)] {
        let p = line.to_cartesian(s, d);
        let fp = line.project(p);
        assert!(
            (fp.s - s).abs() < 2e-3 && (fp.d - d).abs() < 2e-3,
            "({s}, {d}) -> {p:?} -> {fp:?}"
        );
    }
    // Heading: tangent plus atan2(ḋ, ṡ(1-κd)).
    let pose = line.pose(20.0, 0.0, 10.0, 1.0);
    let want = 20.0 / r + (1.0f32 / 10.0).atan();
    assert!((pose[2] - want).abs() < 1e-2, "heading {} vs {want}", pose[2]);
    // Beyond the end (route shorter than S·Δs): straight continuation, still finite.
    let short = ReferenceLine::from_polyline(&[[0.0, 0.0], [10.0, 0.0]], [0.0, 0.0], 1000, 0.1)
        .expect("short");
    assert!((short.points[999][0] - 99.9).abs() < 1e-3 && short.points[999][1].abs() < 1e-6);
    assert!(ReferenceLine::from_polyline(&[[0.0, 0.0], [0.0, 0.0]], [0.0, 0.0], 10, 0.1).is_err());
    assert!(
        ReferenceLine::from_polyline(&[[0.0, 0.0], [f32::NAN, 1.0]], [0.0, 0.0], 10, 0.1).is_err()
    );
}

#[test]
fn config_defaults_validate_and_roundtrip_toml() {
    let c = RefinerConfig::default();
    c.validate().expect("defaults are valid");
    let text = toml::to_string(&c).expect("to toml");
    let back: RefinerConfig = toml::from_str(&text).expect("from toml");
    assert_eq!(back, c);
    let partial: RefinerConfig =
        toml::from_str("max_iterations = 7\nw_safety = 3.0").expect("partial");
    assert_eq!(partial.max_iterations, 7);
    assert_eq!(partial.n_stations, 1000);
    let bad = RefinerConfig { lambda_down: 2.0, ..RefinerConfig::default() };
    assert!(bad.validate().is_err());
    assert!(
        Refiner::new(RefinerConfig { n_lateral: 0, ..RefinerConfig::default() }, None).is_err()
    );
    for t in [Termination::Converged, Termination::MaxIterations, Termination::NonFiniteInput] {
        assert_eq!(Termination::from_code(t.code()), t);
    }
}

// ---- constructed scenes -------------------------------------------------------------------

/// Fills pixels whose rows cover x in [x0, x1] and columns cover |y| ≤ half_w, in every frame
/// and class 0 (vehicle). Returns the near edge of the painted pixels in metres.
fn paint_obstacle(batch: &mut RefineBatch, b: usize, x0: f32, x1: f32, half_w: f32) -> f32 {
    let row_of = |x: f32| (96.5 - 1.6 * x).floor() as usize;
    let col_of = |y: f32| (64.5 - 1.6 * y).floor() as usize;
    let (r_far, r_near) = (row_of(x1), row_of(x0));
    let (c_l, c_r) = (col_of(half_w), col_of(-half_w));
    let occ = &mut batch.occupancy[b * OCCUPANCY_LEN..(b + 1) * OCCUPANCY_LEN];
    let cur = &mut batch.current_occupancy[b * CURRENT_LEN..(b + 1) * CURRENT_LEN];
    for r in r_far..=r_near {
        for c in c_l..=c_r {
            cur[r * 128 + c] = 1.0;
            for f in 0..N_PRED_FRAMES {
                occ[f * GRID_PIXELS + r * 128 + c] = 1.0;
            }
        }
    }
    // Pixel row r covers x in ((96.5 - r - 1)/1.6, (96.5 - r)/1.6].
    (96.5 - r_near as f32 - 1.0) / 1.6
}

fn front_max(p: &opgp::refine::RefinedPlan) -> f32 {
    p.frenet.iter().map(|f| f[0]).fold(f32::MIN, f32::max) + 2.4
}

#[test]
fn static_obstacle_should_stop_behind_it_with_the_margin() {
    let cfg = RefinerConfig::default();
    let mut batch = batch_of(vec![straight_scene(10.0)]);
    let edge = paint_obstacle(&mut batch, 0, 30.0, 34.0, 1.0);
    let out = Refiner::new(cfg.clone(), None).expect("refiner").refine(&batch).expect("refine");
    let p = &out.plans[0];
    let gap = edge - front_max(p);
    assert!(
        gap >= cfg.safety_margin_m,
        "gap {gap} m to the obstacle edge at {edge} m (margin {})",
        cfg.safety_margin_m
    );
    assert!(gap < cfg.safety_margin_m + 6.0, "stopped needlessly early: gap {gap}");
    assert!(
        p.frenet[N_STEPS - 1][2].abs() < 0.5,
        "still moving at the end: {}",
        p.frenet[N_STEPS - 1][2]
    );
    assert!(p.total_cost() < p.initial_cost);
    assert!(p.frenet.iter().all(|f| f[2] > -0.2), "reverses");
}

#[test]
fn red_light_should_stop_before_the_stop_station() {
    let mut scene = straight_scene(10.0);
    scene.red_light_station_m = Some(30.0);
    let out = Refiner::new(RefinerConfig::default(), None)
        .expect("refiner")
        .refine(&batch_of(vec![scene]))
        .expect("refine");
    let p = &out.plans[0];
    assert!(front_max(p) <= 30.0, "front reaches {} m past the stop line at 30 m", front_max(p));
    assert!(front_max(p) > 20.0, "stopped far too early: {}", front_max(p));
}

#[test]
fn free_road_should_follow_the_plan_and_approach_the_speed_limit() {
    let scene = straight_scene(8.0);
    let out = Refiner::new(RefinerConfig::default(), None)
        .expect("refiner")
        .refine(&batch_of(vec![scene.clone()]))
        .expect("refine");
    let p = &out.plans[0];
    let v_end = p.frenet[N_STEPS - 1][2];
    // Progress pulls above the plan's 8 m/s, more with a larger weight, never past the limit.
    let stronger = RefinerConfig {
        w_progress: 2.0 * RefinerConfig::default().w_progress,
        ..RefinerConfig::default()
    };
    let v_stronger = Refiner::new(stronger, None)
        .expect("refiner")
        .refine(&batch_of(vec![scene.clone()]))
        .expect("refine")
        .plans[0]
        .frenet[N_STEPS - 1][2];
    assert!(
        8.05 < v_end && v_end + 0.1 < v_stronger && v_stronger <= scene.speed_limit_mps + 0.1,
        "end speeds {v_end} and {v_stronger} with twice the progress weight (plan 8, limit 12)"
    );
    for (k, (r, q)) in p.plan.iter().zip(&scene.plan).enumerate() {
        let e = ((r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2)).sqrt();
        assert!(e < 4.0, "step {k}: {e} m from the network plan");
        assert!(
            r[1].abs() < 0.05 && r[2].abs() < 0.01,
            "step {k}: leaves the straight route {r:?}"
        );
    }
    assert!(matches!(p.termination, Termination::Converged | Termination::MaxIterations));
}

#[test]
fn total_cost_never_rises_between_iterations() {
    let mut batch = opgp::refine::bench::synthetic_batch(12, 99);
    // Add a red light and an obstacle to the first two so that the hinges are active.
    batch.problems[0].red_light_station_m = Some(25.0);
    paint_obstacle(&mut batch, 1, 20.0, 24.0, 1.0);
    let mut prev: Option<Vec<f32>> = None;
    for iters in 1..=30 {
        let cfg = RefinerConfig { max_iterations: iters, ..RefinerConfig::default() };
        let out = Refiner::new(cfg, None).expect("refiner").refine(&batch).expect("refine");
        let costs: Vec<f32> = out.plans.iter().map(|p| p.total_cost()).collect();
        if let Some(prev) = &prev {
            for (b, (c, p)) in costs.iter().zip(prev).enumerate() {
                assert!(
                    *c <= p * (1.0 + 1e-6) + 1e-6,
                    "problem {b}: cost rose from {p} to {c} at iteration {iters}"
                );
            }
        }
        for (b, p) in out.plans.iter().enumerate() {
            assert!(
                p.total_cost() <= p.initial_cost * (1.0 + 1e-6),
                "problem {b} ends above its start"
            );
        }
        prev = Some(costs);
    }
}

// ---- edge cases ---------------------------------------------------------------------------

#[test]
fn edge_cases_stay_finite() {
    let batch = edge_case_batch();
    let out = Refiner::new(RefinerConfig::default(), None)
        .expect("refiner")
        .refine(&batch)
        .expect("refine");
    for (b, p) in out.plans.iter().enumerate() {
        if b == edge::NAN_PLAN || b == edge::NAN_OCCUPANCY {
            assert_eq!(p.termination, Termination::NonFiniteInput, "problem {b}");
            continue;
        }
        assert_ne!(p.termination, Termination::NonFiniteInput, "problem {b}");
        assert!(p.plan.iter().flatten().all(|x| x.is_finite()), "problem {b}: non-finite plan");
        assert!(p.costs.iter().all(|x| x.is_finite()), "problem {b}: non-finite cost");
    }
    assert!(
        out.plans[edge::STANDSTILL].frenet.iter().all(|f| f[0].abs() < 0.2),
        "standstill drifted"
    );
    let red0 = &out.plans[edge::RED_AT_ZERO];
    assert!(red0.costs[Block::RedLight as usize] == 0.0, "red light at 0 m must be inactive");
    assert!(front_max(red0) > 10.0, "red light at 0 m must not stop the ego");
    assert!(
        out.plans[edge::BLOCKED].frenet.iter().all(|f| f[0] < 1.0 && f[2] > -0.5),
        "blocked corridor: must stay put"
    );
}

#[test]
fn non_finite_inputs_are_rejected_with_a_reason() {
    let mut problems = vec![straight_scene(8.0); 6];
    problems[0].plan[10][0] = f32::NAN;
    problems[1].speed_mps = f32::INFINITY;
    problems[2].route[1] = [f32::NAN, 0.0];
    problems[3].red_light_station_m = Some(f32::NAN);
    let mut batch = batch_of(problems);
    // NaN occupancy inside the corridor (5 m ahead on the route) rejects problem 4 ...
    let pix = 128 * (96 - 8) + 64;
    batch.occupancy[4 * OCCUPANCY_LEN + 2 * GRID_PIXELS + pix] = f32::NAN;
    // ... but problem 5's NaN lies far outside the corridor and is never read.
    batch.occupancy[5 * OCCUPANCY_LEN + 127 * 128] = f32::NAN;
    let out = Refiner::new(RefinerConfig::default(), None)
        .expect("refiner")
        .refine(&batch)
        .expect("refine");
    for b in 0..5 {
        let p = &out.plans[b];
        assert_eq!(p.termination, Termination::NonFiniteInput, "problem {b}");
        assert!(p.plan.iter().flatten().all(|x| x.is_finite()), "problem {b}: NaN propagated");
        assert!(p.costs.iter().all(|x| *x == 0.0));
    }
    assert_ne!(out.plans[5].termination, Termination::NonFiniteInput);
    // Shapes are checked too.
    let mut bad = batch_of(vec![straight_scene(1.0)]);
    bad.occupancy.pop();
    assert!(Refiner::new(RefinerConfig::default(), None).expect("refiner").refine(&bad).is_err());
    // An empty batch is fine.
    assert!(
        Refiner::new(RefinerConfig::default(), None)
            .expect("refiner")
            .refine(&batch_of(vec![]))
            .expect("empty")
            .plans
            .is_empty()
    );
}
