//! CPU-only tests of the stage-2 refiner: closed-form Jacobians against central finite
//! differences, the banded normal equations against dense JᵀJ, the banded Cholesky against a
//! dense solve, the safety cost against brute force on a hand-painted grid, Frenet geometry,
//! behaviour on constructed scenes, and edge cases. No GPU needed.

use crate::common::refine as common_refine;

use common_refine::{batch_of, edge, edge_case_batch, paint, straight_scene};
use opgp::refine::cpu::gauss_newton::{
    BAND, Band, ConstBand, band_cholesky, band_solve, block_costs, eval_s, linearize_d, linearize_s,
};
use opgp::refine::layout::{GnParams, GnProblem};
use opgp::refine::problem::{self, ProblemView};
use opgp::refine::{
    Block, N_BLOCKS, N_VARS, ReferenceLine, RefineBatch, RefinedPlan, Refiner, RefinerConfig,
    Termination, cpu,
};
use opgp::shapes::{N_FRAMES, N_STEPS};

/// Small deterministic generator for the random problems.
struct Rng(u64);
impl Rng {
    fn f(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// A random problem: its parameters, the ego, the targets, occupancy tables and positions.
struct Random {
    params: GnParams,
    problem: GnProblem,
    targets: [[f32; 2]; N_STEPS],
    pq: Vec<[f32; 2]>,
    next: Vec<u32>,
    x: [f64; N_VARS],
}

impl Random {
    fn view(&self) -> ProblemView<'_> {
        ProblemView {
            params: &self.params,
            problem: &self.problem,
            targets: &self.targets,
            pq: &self.pq,
            next: &self.next,
        }
    }
}

/// A random problem with a red light, random column masses (a confident stretch in every
/// frame) and random positions.
fn random_problem(rng: &mut Rng) -> Random {
    // Half of them with the defaults, half with a time headway (the safety offset then depends
    // on the problem's speed) and a rear window.
    let cfg = if rng.f(0.0, 1.0) < 0.5 {
        RefinerConfig::default()
    } else {
        RefinerConfig {
            safety_headway_s: rng.f(0.0, 1.5) as f32,
            rear_margin_m: rng.f(2.0, 12.0) as f32,
            rear_weight: rng.f(0.05, 1.0) as f32,
            ..Default::default()
        }
    };
    let params = cfg.gn_params(1);
    let fp = cfg.frenet_params(1, 0);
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
        ego_rear_m: 2.4,
        lateral_spacing_m: cfg.lateral_spacing(2.0),
        has_red: 1,
        status: 0,
    };
    let mut targets = [[0.0f32; 2]; N_STEPS];
    for (k, t) in targets.iter_mut().enumerate() {
        *t = [(k as f64 * 0.1 * rng.f(5.0, 12.0)) as f32, rng.f(-1.0, 1.0) as f32];
    }
    let mut mass = vec![0.0f32; N_FRAMES * s_n];
    for f in 0..N_FRAMES {
        let first = rng.f(50.0, 400.0) as usize;
        for i in first..s_n {
            mass[f * s_n + i] = rng.f(0.0, 3.0) as f32;
        }
    }
    let mut pq = vec![[0.0f32; 2]; N_FRAMES * (s_n + 1)];
    let mut next = vec![0u32; N_FRAMES * (s_n + 1)];
    cpu::occupancy_cost(&fp, &mass, &mut pq, &mut next);
    let mut x = [0.0f64; N_VARS];
    let mut s = 0.0;
    for k in 0..N_STEPS {
        s += 0.1 * rng.f(-1.0, 12.0);
        x[k] = s;
        x[N_STEPS + k] = rng.f(-1.0, 1.0);
    }
    Random { params, problem, targets, pq, next, x }
}

#[test]
fn jacobian_matches_finite_difference() {
    let mut rng = Rng(1);
    let h = 1e-6;
    for trial in 0..8 {
        let r = random_problem(&mut rng);
        let view = r.view();
        let j = problem::jacobian(&view, &r.x);
        let mut worst = [0.0f64; N_BLOCKS];
        for i in 0..N_VARS {
            let (mut up, mut dn) = (r.x, r.x);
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
    let mut rear_seen = false;
    for _ in 0..8 {
        let mut r = random_problem(&mut rng);
        let costs = problem::block_costs(&r.view(), &r.x);
        for (s, c) in seen.iter_mut().zip(costs) {
            *s |= c > 0.0;
        }
        // The rear window is part of the safety block: it must change it somewhere.
        r.params.rear_margin_m = 0.0;
        let ahead_only = problem::block_costs(&r.view(), &r.x)[Block::Safety as usize];
        rear_seen |= ahead_only != costs[Block::Safety as usize];
    }
    assert!(seen.iter().all(|s| *s), "blocks with zero cost everywhere: {seen:?}");
    assert!(rear_seen, "the rear window never counted any mass");
}

#[test]
fn banded_normal_equations_match_dense_jtj() {
    let mut rng = Rng(3);
    for _ in 0..5 {
        let r = random_problem(&mut rng);
        let view = r.view();
        let (h, b) = problem::normal_equations(&view, &r.x);
        let p: [f32; N_STEPS] = std::array::from_fn(|k| r.x[k] as f32);
        let q: [f32; N_STEPS] = std::array::from_fn(|k| r.x[N_STEPS + k] as f32);
        let (mut hs, mut gs): (Band, _) = ([[0.0; BAND]; N_STEPS], [0.0f32; N_STEPS]);
        let (mut hd, mut gd): (Band, _) = ([[0.0; BAND]; N_STEPS], [0.0f32; N_STEPS]);
        linearize_s(&view, &p, &mut gs, &mut hs);
        linearize_d(&view, &q, &mut gd, &mut hd);
        let close = |a: f64, e: f64| (a - e).abs() <= 2e-3 * (1.0 + e.abs());
        for i in 0..N_STEPS {
            for jj in 0..N_STEPS.min(i + 1) {
                let (es, ed) = (h[i * N_VARS + jj], h[(N_STEPS + i) * N_VARS + N_STEPS + jj]);
                let off = i - jj;
                let (gs_ij, gd_ij) = if off < BAND {
                    (f64::from(hs[i][off]), f64::from(hd[i][off]))
                } else {
                    (0.0, 0.0)
                };
                assert!(close(gs_ij, es), "H_s[{i}][{jj}] {gs_ij} vs {es}");
                assert!(close(gd_ij, ed), "H_d[{i}][{jj}] {gd_ij} vs {ed}");
                // Outside the band the dense matrix is exactly 0, and the parts do not couple.
                if off >= BAND {
                    assert_eq!((es, ed), (0.0, 0.0), "H[{i}][{jj}] outside the band");
                }
                assert_eq!(h[i * N_VARS + N_STEPS + jj], 0.0);
            }
            assert!(close(f64::from(gs[i]), b[i]), "g_s[{i}] {} vs {}", gs[i], b[i]);
            assert!(
                close(f64::from(gd[i]), b[N_STEPS + i]),
                "g_d[{i}] {} vs {}",
                gd[i],
                b[N_STEPS + i]
            );
        }
        let x32: [f32; N_VARS] = r.x.map(|x| x as f32);
        let (c32, c64) = (block_costs(&view, &x32), problem::block_costs(&view, &r.x));
        for b in 0..N_BLOCKS {
            assert!(
                (f64::from(c32[b]) - c64[b]).abs() <= 2e-3 * (1.0 + c64[b]),
                "cost {b}: {} vs {}",
                c32[b],
                c64[b]
            );
        }
    }
}

#[test]
fn banded_cholesky_solves_like_a_dense_solve() {
    // A random SPD band (diagonally dominant), solved banded and checked by multiplying back.
    let mut rng = Rng(4);
    let mut h: Band = [[0.0; BAND]; N_STEPS];
    for (i, row) in h.iter_mut().enumerate() {
        for (off, v) in row.iter_mut().enumerate() {
            if off <= i {
                *v = if off == 0 { rng.f(8.0, 12.0) as f32 } else { rng.f(-1.0, 1.0) as f32 };
            }
        }
    }
    let b: [f32; N_STEPS] = std::array::from_fn(|_| rng.f(-5.0, 5.0) as f32);
    let mut l = h;
    assert!(band_cholesky(&mut l));
    let mut x = b;
    band_solve(&l, &mut x);
    for i in 0..N_STEPS {
        let mut ax = 0.0f64;
        for j in 0..N_STEPS {
            let (hi, lo) = (i.max(j), i.min(j));
            if hi - lo < BAND {
                ax += f64::from(h[hi][hi - lo]) * f64::from(x[j]);
            }
        }
        assert!((ax - f64::from(b[i])).abs() < 1e-4, "row {i}: {ax} vs {}", b[i]);
    }
    // A matrix that is not positive definite is refused.
    let mut bad = h;
    bad[7][0] = -1.0;
    assert!(!band_cholesky(&mut bad));
}

/// The column masses of problem 0 of `batch` by brute force: every lateral cell's nearest
/// pixel, written from the definition independently of the gather's skips.
fn brute_force_masses(cfg: &RefinerConfig, batch: &RefineBatch) -> Vec<f32> {
    let line = ReferenceLine::from_polyline(
        &batch.problems[0].route,
        [0.0, 0.0],
        cfg.n_stations as usize,
        cfg.station_spacing_m,
    )
    .expect("line");
    let spacing = cfg.lateral_spacing(batch.problems[0].ego_width_m);
    let (s_n, d_n) = (cfg.n_stations as usize, cfg.n_lateral as usize);
    let occ = batch.occupancy_of(0);
    let mut out = vec![0.0f32; N_FRAMES * s_n];
    for i in 0..s_n {
        let (p, t) = (line.points[i], line.tangents[i]);
        for j in 0..d_n {
            let d = (j as f32 - 0.5 * (d_n as f32 - 1.0)) * spacing;
            let (x, y) = (p[0] - d * t[1], p[1] + d * t[0]);
            let row = (96.5 - 1.6 * x).floor();
            let col = (64.5 - 1.6 * y).floor();
            if (0.0..128.0).contains(&row) && (0.0..128.0).contains(&col) {
                let pix = row as usize * 128 + col as usize;
                for f in 0..N_FRAMES {
                    out[f * s_n + i] += f32::from(occ[f * 128 * 128 + pix]);
                }
            }
        }
    }
    out.iter_mut().for_each(|m| *m /= 255.0);
    out
}

#[test]
fn safety_cost_equals_brute_force_on_a_painted_grid() {
    // A straight route; a car 20-24 m ahead now, one 14-17 m ahead at t = 1 s, a half-certain
    // smear at 30-40 m at t = 2..5 s, and a follower 6-9 m behind the ego in every frame.
    for (headway, rear, rear_weight) in [(0.0, 0.0, 1.0), (0.6, 0.0, 1.0), (0.0, 6.0, 0.3)] {
        safety_cost_against_brute_force(RefinerConfig {
            safety_headway_s: headway,
            rear_margin_m: rear,
            rear_weight,
            ..RefinerConfig::default()
        });
    }
}

fn safety_cost_against_brute_force(cfg: RefinerConfig) {
    let mut batch = batch_of(vec![straight_scene(10.0)]);
    paint(&mut batch, 0, 0..1, 20.0, 24.0, 0.8, 255);
    paint(&mut batch, 0, 1..2, 14.0, 17.0, 1.0, 200);
    paint(&mut batch, 0, 2..6, 30.0, 40.0, 1.5, 128);
    paint(&mut batch, 0, 0..6, -9.0, -6.0, 0.9, 255);
    let prep = opgp::refine::batch::prepare(&cfg, &batch.problems[0]);
    let line = prep.line.as_ref().expect("line");
    let geometry: Vec<[f32; 4]> = line.geometry().collect();
    let fp = cfg.frenet_params(1, 0);
    let s_n = cfg.n_stations as usize;
    let mut mass = vec![0.0f32; N_FRAMES * s_n];
    cpu::frenet_gather(&fp, &[prep.problem], &geometry, batch.occupancy_of(0), &mut mass);
    let brute = brute_force_masses(&cfg, &batch);
    for (i, (m, w)) in mass.iter().zip(&brute).enumerate() {
        assert!((m - w).abs() < 1e-6, "mass {i}: gather {m} vs brute force {w}");
    }
    assert!(brute.iter().any(|&m| m > 0.0), "the painted grid reaches the corridor");
    let mut pq = vec![[0.0f32; 2]; N_FRAMES * (s_n + 1)];
    let mut next = vec![0u32; N_FRAMES * (s_n + 1)];
    cpu::occupancy_cost(&fp, &mass, &mut pq, &mut next);
    let gp = cfg.gn_params(1);
    let view = ProblemView {
        params: &gp,
        problem: &prep.problem,
        targets: &prep.targets,
        pq: &pq,
        next: &next,
    };
    // c_safe at several constant-speed plans against Σ (x − s_i)·C(i) over the stations from
    // the first confident one ahead of the planned rear, per frame, interpolated in time.
    for v in [0.0f32, 3.0, 8.0, 12.0, 20.0] {
        let p: [f32; N_STEPS] = std::array::from_fn(|k| v * (k + 1) as f32 * 0.1);
        let e = eval_s(&view, &ConstBand::new(&gp), &p, None);
        // Each frame's obstacle starts at the first confident station at or ahead of the
        // planned rear at the frame's time (now, then steps 9, 19, ...), never past the
        // previous frame's start.
        let mut starts = [0usize; N_FRAMES];
        let mut prev = s_n;
        for (f, st) in starts.iter_mut().enumerate() {
            let rear = if f == 0 { 0.0 } else { p[10 * f - 1] } - prep.problem.ego_rear_m;
            let from = ((f64::from(rear) / 0.1).ceil().max(0.0) as usize).min(prev);
            let m = &brute[f * s_n..(f + 1) * s_n];
            *st = problem::safety_brute_force(m, cfg.epsilon, 0.0, from, 0.1).1;
            prev = *st;
        }
        let mut want = 0.0f64;
        for k in 0..N_STEPS {
            let (f0, alpha) = problem::frame_weight(k, gp.dt, gp.frame_dt, gp.n_frames);
            // The offset by hand: margin + slack + headway at the current speed (10 m/s).
            let offset = cfg.safety_margin_m + cfg.safety_slack_m + cfg.safety_headway_s * 10.0;
            let x = f64::from(p[k] + prep.problem.ego_front_m + offset);
            // The rear window [b − margin, b) behind the planned rear b, from its first
            // confident station on, each station's penetration s_i − (b − margin).
            // The window's ends are counted in stations as the solver counts them (f32): the
            // cost jumps where a station crosses the rear, so f64 rounding would move a whole
            // station's worth.
            let b32 = p[k] - prep.problem.ego_rear_m;
            let a32 = b32 - cfg.rear_margin_m;
            let a = f64::from(a32);
            let station = |s: f32| (s / 0.1f32).ceil().max(0.0) as usize;
            // It ends where the frame's obstacle ahead starts: no station counts twice.
            let rear = |m: &[f32], ahead: usize| {
                if cfg.rear_margin_m == 0.0 {
                    return 0.0;
                }
                let (from, to) = (station(a32), station(b32).min(s_n).min(ahead));
                let Some(i0) = (from..to).find(|&i| m[i] > cfg.epsilon) else { return 0.0 };
                let c: f64 = (i0..to).map(|i| (i as f64 * 0.1 - a) * f64::from(m[i])).sum();
                f64::from(cfg.rear_weight) * c
            };
            let c = |f: usize| {
                let m = &brute[f * s_n..(f + 1) * s_n];
                let ahead = problem::safety_brute_force(m, cfg.epsilon, x, starts[f], 0.1).0;
                ahead + rear(m, starts[f])
            };
            let r = f64::from(gp.w_safety)
                * ((1.0 - f64::from(alpha)) * c(f0) + f64::from(alpha) * c(f0 + 1));
            want += 0.5 * r * r;
        }
        let got = f64::from(e.costs[4]);
        assert!(
            (got - want).abs() <= 1e-3 * (1.0 + want),
            "v = {v}, headway {} s, rear margin {} m: safety {got} vs brute force {want}",
            cfg.safety_headway_s,
            cfg.rear_margin_m
        );
        if v == 0.0 && cfg.safety_headway_s == 0.0 {
            // Standing still, the follower behind never counts; the cars ahead are beyond the
            // front plus margin.
            assert_eq!(got, 0.0, "the follower behind the ego must not cost anything");
        }
        if v == 12.0 {
            assert!(got > 0.0, "at 12 m/s the ego runs into the car at 14-17 m");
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
            (line.curvature(i) - 1.0 / r).abs() < 2e-3,
            "curvature {} at {i}",
            line.curvature(i)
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
    for t in [
        Termination::Converged,
        Termination::MaxIterations,
        Termination::NonFiniteInput,
        Termination::Stalled,
    ] {
        assert_eq!(Termination::from_code(t.code()), t);
    }
    // The corridor follows the ego's width: 2.0 m + 2 x 0.25 m over 20 cells.
    assert!((c.lateral_spacing(2.0) - 2.5 / 19.0).abs() < 1e-7);
}

// ---- constructed scenes -------------------------------------------------------------------

fn front_max(p: &RefinedPlan) -> f32 {
    p.frenet.iter().map(|f| f[0]).fold(f32::MIN, f32::max) + 2.4
}

fn refine_one(cfg: RefinerConfig, batch: &RefineBatch) -> RefinedPlan {
    Refiner::new(cfg, None).expect("refiner").refine(batch).expect("refine").plans[0].clone()
}

#[test]
fn static_obstacle_should_stop_behind_it_with_the_margin() {
    let cfg = RefinerConfig::default();
    let mut batch = batch_of(vec![straight_scene(10.0)]);
    let edge = paint(&mut batch, 0, 0..N_FRAMES, 30.0, 34.0, 1.0, 255);
    let p = refine_one(cfg.clone(), &batch);
    let gap = edge - front_max(&p);
    assert!(
        gap >= cfg.safety_margin_m,
        "gap {gap} m to the obstacle edge at {edge} m (margin {})",
        cfg.safety_margin_m
    );
    assert!(gap < cfg.safety_margin_m + 6.0, "stopped needlessly early: gap {gap}");
    assert!(p.frenet[N_STEPS - 1][2].abs() < 0.5, "still moving: {}", p.frenet[N_STEPS - 1][2]);
    assert!(p.total_cost() < p.initial_cost);
    assert!(p.frenet.iter().all(|f| f[2] > -0.2), "reverses");
    // With a 1 s headway at 10 m/s the ego keeps 10 m more: margin + 10 m, stopped.
    let far = RefinerConfig { safety_headway_s: 1.0, ..cfg.clone() };
    let q = refine_one(far, &batch);
    let gap = edge - front_max(&q);
    let want = cfg.safety_margin_m + 10.0;
    assert!(gap >= want && gap < want + 6.0, "headway 1 s: gap {gap} m (want >= {want} m)");
    assert!(q.frenet[N_STEPS - 1][2].abs() < 0.5, "still moving: {}", q.frenet[N_STEPS - 1][2]);
}

#[test]
fn a_follower_closing_in_from_behind_does_not_stop_the_plan() {
    // A car closing in from behind: at every frame it sits behind the network plan's rear,
    // inside the corridor. Counted from the ego's current position it
    // would read as an obstacle "ahead" of stations 0..; counted from the planned rear it is
    // not, and the refined plan keeps the network plan's pace.
    let v = 8.0;
    let mut batch = batch_of(vec![straight_scene(v)]);
    for f in 0..N_FRAMES {
        // Its front 3 m behind the ego's rear now, 0.5 m/s faster: 0.5 m behind at t = 5 s.
        let t = f as f32;
        let front = v * t - 2.4 - (3.0 - 0.5 * t);
        paint(&mut batch, 0, f..f + 1, front - 4.5, front, 1.0, 255);
    }
    let p = refine_one(RefinerConfig::default(), &batch);
    let plan_end = v * 5.0;
    assert!(
        (p.frenet[N_STEPS - 1][0] - plan_end).abs() < 2.0,
        "the follower stopped the plan: ends at {} m instead of about {plan_end} m",
        p.frenet[N_STEPS - 1][0]
    );
    assert!(
        p.costs[Block::Safety as usize] == 0.0,
        "safety cost {}",
        p.costs[Block::Safety as usize]
    );
}

#[test]
fn a_rear_margin_moves_the_plan_ahead_of_a_closing_follower() {
    // The network plan keeps 6 m/s; a follower at 6.8 m/s whose front is 5 m behind the ego's
    // rear now would be 1 m from it at t = 5 s. With a 5 m rear margin the follower enters the
    // window at once, and the refined plan pulls ahead; without it, it costs nothing.
    let v = 6.0;
    let mut batch = batch_of(vec![straight_scene(v)]);
    let follower_front = |t: f32| -2.4 - 5.0 + 6.8 * t;
    for f in 0..N_FRAMES {
        let front = follower_front(f as f32);
        paint(&mut batch, 0, f..f + 1, front - 4.5, front, 1.0, 255);
    }
    let gap = |p: &RefinedPlan, f: usize| p.frenet[10 * f - 1][0] - 2.4 - follower_front(f as f32);
    let plain = refine_one(RefinerConfig::default(), &batch);
    let cfg = RefinerConfig { rear_margin_m: 5.0, rear_weight: 0.1, ..Default::default() };
    let rear = refine_one(cfg, &batch);
    assert_eq!(plain.costs[Block::Safety as usize], 0.0, "off, the follower costs nothing");
    for f in 1..=5 {
        let (g0, g1) = (gap(&plain, f), gap(&rear, f));
        assert!(g1 > g0 + 0.3 * f as f32, "t = {f} s: gap {g1} m with the window, {g0} m without");
    }
    assert!(gap(&rear, 5) > 5.0, "only {} m ahead of the follower at 5 s", gap(&rear, 5));
    // It speeds up (at this mass, to about 14.5 m/s), but stays bounded.
    let vmax = rear.frenet.iter().map(|s| s[2]).fold(0.0f32, f32::max);
    assert!(vmax < 18.0, "ran away: {vmax} m/s");
}

#[test]
fn a_pedestrian_crossing_ahead_stops_the_refined_plan() {
    // A pedestrian (already ×10 and clamped: 255) crosses the corridor 26-27 m ahead between
    // t = 2 s and t = 4 s; the network plan drives through at 10 m/s (at 20-40 m then).
    let cfg = RefinerConfig::default();
    let mut batch = batch_of(vec![straight_scene(10.0)]);
    let edge = paint(&mut batch, 0, 2..5, 26.0, 27.0, 1.2, 255);
    let p = refine_one(cfg.clone(), &batch);
    for k in 19..40 {
        let front = p.frenet[k][0] + 2.4;
        assert!(
            front <= edge - cfg.safety_margin_m + 0.1,
            "step {k}: front at {front} m while the pedestrian crosses at {edge} m"
        );
    }
    assert!(p.frenet[29][2] < 1.0, "still {} m/s at t = 3 s", p.frenet[29][2]);
    // The network plan alone would have driven into the pedestrian.
    assert!(batch.problems[0].plan[29][0] + 2.4 > edge);
}

#[test]
fn red_light_stops_the_front_with_its_margin() {
    let cfg = RefinerConfig::default();
    let mut scene = straight_scene(10.0);
    scene.red_light_station_m = Some(30.0);
    let p = refine_one(cfg.clone(), &batch_of(vec![scene]));
    let front = front_max(&p);
    let stop = 30.0 - cfg.red_light_margin_m;
    assert!(front <= stop + 0.05, "front at {front} m, past the stop at {stop} m");
    assert!(front > stop - 1.5, "stopped far too early: {front} m");
    // A larger margin stops earlier by about the difference.
    let wide = RefinerConfig { red_light_margin_m: 3.0, ..cfg };
    let mut scene = straight_scene(10.0);
    scene.red_light_station_m = Some(30.0);
    let front_wide = front_max(&refine_one(wide, &batch_of(vec![scene])));
    assert!(front_wide <= 27.05 && front_wide < front - 1.5, "{front_wide} vs {front}");
    assert!(front_wide > 27.0 - 1.5, "stopped far too early: {front_wide} m");
}

#[test]
fn free_road_should_follow_the_plan_and_approach_the_speed_limit() {
    let scene = straight_scene(8.0);
    let p = refine_one(RefinerConfig::default(), &batch_of(vec![scene.clone()]));
    let v_end = p.frenet[N_STEPS - 1][2];
    // Progress pulls above the plan's 8 m/s, more with a larger weight, never past the limit.
    let stronger = RefinerConfig {
        w_progress: 2.0 * RefinerConfig::default().w_progress,
        ..RefinerConfig::default()
    };
    let v_stronger = refine_one(stronger, &batch_of(vec![scene.clone()])).frenet[N_STEPS - 1][2];
    assert!(
        8.05 < v_end && v_end + 0.1 < v_stronger && v_stronger <= scene.speed_limit_mps + 0.1,
        "end speeds {v_end} and {v_stronger} with twice the progress weight (plan 8, limit 12)"
    );
    for (k, (r, q)) in p.plan.iter().zip(&scene.plan).enumerate() {
        let e = ((r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2)).sqrt();
        assert!(e < 4.0, "step {k}: {e} m from the network plan");
        assert!(r[1].abs() < 0.05 && r[2].abs() < 0.01, "step {k}: leaves the route {r:?}");
    }
    assert_eq!(p.termination, Termination::Converged);
}

#[test]
fn a_damping_that_runs_out_is_reported_as_stalled() {
    // With the convergence tests off, the solver keeps trying after the optimum: every step is
    // rejected, λ grows past λ_max, and that is reported as Stalled, not as converged.
    let cfg = RefinerConfig {
        cost_tol_rel: 0.0,
        cost_tol_abs: 0.0,
        grad_tol: 0.0,
        lambda_max: 1e3,
        ..RefinerConfig::default()
    };
    let p = refine_one(cfg, &batch_of(vec![straight_scene(8.0)]));
    assert_eq!(p.termination, Termination::Stalled);
    assert!(p.iterations < 50 && p.total_cost() <= p.initial_cost);
}

#[test]
fn total_cost_never_rises_between_iterations() {
    let mut batch = opgp::refine::bench::synthetic_batch(12, 99);
    // Add a red light and an obstacle to the first two so that the hinges are active.
    batch.problems[0].red_light_station_m = Some(25.0);
    paint(&mut batch, 1, 0..N_FRAMES, 20.0, 24.0, 1.0, 255);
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
    assert_eq!(out.plans.len(), edge::COUNT);
    for (b, p) in out.plans.iter().enumerate() {
        if b == edge::NAN_PLAN || b == edge::ZERO_WIDTH {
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
    assert!(front_max(&out.plans[edge::SHORT_ROUTE]) > 30.0, "short route: drives on");
    assert!(
        out.plans[edge::BLOCKED].frenet.iter().all(|f| f[0] < 1.0 && f[2] > -0.5),
        "blocked corridor: must stay put"
    );
}

#[test]
fn non_finite_inputs_are_rejected_with_a_reason() {
    let mut problems = vec![straight_scene(8.0); 5];
    problems[0].plan[10][0] = f32::NAN;
    problems[1].speed_mps = f32::INFINITY;
    problems[2].route[1] = [f32::NAN, 0.0];
    problems[3].red_light_station_m = Some(f32::NAN);
    problems[4].ego_length_m = -1.0;
    let batch = batch_of(problems);
    let out = Refiner::new(RefinerConfig::default(), None)
        .expect("refiner")
        .refine(&batch)
        .expect("refine");
    for (b, p) in out.plans.iter().enumerate() {
        assert_eq!(p.termination, Termination::NonFiniteInput, "problem {b}");
        assert!(p.plan.iter().flatten().all(|x| x.is_finite()), "problem {b}: NaN propagated");
        assert!(p.costs.iter().all(|x| *x == 0.0));
    }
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
