//! Closed-loop simulation and evaluation: hand-derived IDM and tracker cases, the log ego in
//! log-replay traffic reproducing the log bit for bit, the log ego in IDM traffic without
//! invented collisions (while agents do react), an IDM follower stopping behind a braking ego
//! through a gap in its log (absent steps stay absent), fallbacks and skips counted,
//! hand-derived closed-loop metrics, and sharded closed-loop runs merging to the single run.

use std::path::PathBuf;

use crate::cli::{last_json, opgp};

use opgp::eval::closed_loop::{ClosedLoopAccumulator, ClosedLoopConfig, METHODS, Method};
use opgp::eval::exact::Moments;
use opgp::eval::run::merge_partials;
use opgp::eval::{
    ConstantVelocity, EvalError, EvalInput, EvalOptions, EvalReport, ShardSpec, evaluate,
};
use opgp::features::FeatureConfig;
use opgp::refine::{Refiner, RefinerConfig};
use opgp::sim::agents::{INVALID_PATH, SHORT_PATH};
use opgp::sim::config::IdmParams;
use opgp::sim::idm::{Leader, desired_gap, idm_accel};
use opgp::sim::tracker::{Control, EgoState, TrackPlan, control, integrate};
use opgp::sim::world::{SDC_INVALID, SHORT_LOG};
use opgp::sim::{
    AgentConfig, AgentMode, Driver, MetricConfig, Rollout, RolloutMetrics, Scene, SceneGeometry,
    TrackerConfig, score,
};
use opgp::synth::{SynthConfig, generate};
use opgp::womd::Scenario;
use opgp::womd::proto::{MapFeature, MapPoint, RoadEdge, map_feature::FeatureData};
use opgp::womd::tfrecord::{ReaderOptions, read_scenarios};

use crate::common::scenes::{missing, state, straight_scene, track};

fn bundled() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/data/val/synth-00000-of-00001.tfrecord")
}

fn bundled_scenes() -> Vec<Scenario> {
    read_scenarios(bundled(), ReaderOptions::default()).expect("bundled shard reads")
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn idm_matches_hand_derived_values() {
    let p = IdmParams::vehicle(); // v0 30, a 2, b 4, s0 2, T 1, δ 4
    // Free road at 10 m/s: 2·(1 − (10/30)⁴) = 2·80/81.
    close(idm_accel(&p, 10.0, None), 160.0 / 81.0, 1e-12, "free road");
    // Leader 20 m ahead at 5 m/s: s* = 2 + 10·1 + 10·5/(2·√8) = 20.838834764831844,
    // a = 2·(80/81 − (s*/20)²) = −0.19597652980451286.
    close(desired_gap(&p, 10.0, 5.0), 20.838834764831844, 1e-12, "s*");
    let a = idm_accel(&p, 10.0, Some(Leader { gap_m: 20.0, speed_mps: 5.0 }));
    close(a, -0.19597652980451286, 1e-12, "car following");
    // A faster leader cannot make s* smaller than s0: 1·1 + 1·(1 − 10)/(2√8) < 0 → s* = 2.
    close(desired_gap(&p, 1.0, 10.0), 2.0, 1e-12, "s* floor");
    // Standing at s0 behind a standing leader: 2·(1 − 0 − 1) = 0, the IDM's equilibrium.
    close(
        idm_accel(&p, 0.0, Some(Leader { gap_m: 2.0, speed_mps: 0.0 })),
        0.0,
        1e-12,
        "at rest at s0",
    );
    // Gaps below 0.1 m count as 0.1 m: 2·(1 − (2/0.1)²) = −798.
    close(idm_accel(&p, 0.0, Some(Leader { gap_m: 0.0, speed_mps: 0.0 })), -798.0, 1e-9, "min gap");
}

fn straight_plan(v: f64, n: usize) -> TrackPlan {
    TrackPlan::new((0..=n).map(|i| [v * 0.1 * i as f64, 0.0]).collect()).expect("finite plan")
}

#[test]
fn tracker_follows_a_straight_plan_exactly() {
    let cfg = TrackerConfig::default();
    let plan = straight_plan(10.0, 50);
    let mut s = EgoState { pos: [0.0, 0.0], heading: 0.0, speed: 10.0 };
    for j in 0..10 {
        let c = control(&cfg, &s, &plan, j, 0.1);
        s = integrate(&s, c, &cfg, 0.1);
        close(s.pos[0], (j + 1) as f64, 1e-9, "x");
        close(s.pos[1], 0.0, 1e-12, "y");
        close(s.speed, 10.0, 1e-9, "speed");
    }
}

#[test]
fn tracker_stays_on_a_circular_plan() {
    // A left circle of radius 20 m through the origin, tangent to +x, at 5 m/s: pure pursuit
    // on a vertex of the circle asks for exactly 1/R, and the exact-arc step stays on it.
    let (r, v) = (20.0, 5.0);
    let pts: Vec<[f64; 2]> = (0..=50)
        .map(|i| {
            let phi = v * 0.1 * i as f64 / r;
            [r * phi.sin(), r * (1.0 - phi.cos())]
        })
        .collect();
    let plan = TrackPlan::new(pts).expect("finite");
    let cfg = TrackerConfig::default();
    let mut s = EgoState { pos: [0.0, 0.0], heading: 0.0, speed: v };
    for j in 0..20 {
        let c = control(&cfg, &s, &plan, j, 0.1);
        close(c.curvature, 1.0 / r, 1e-9, "curvature");
        s = integrate(&s, c, &cfg, 0.1);
        let radius = s.pos[0].hypot(s.pos[1] - r);
        close(radius, r, 1e-9, "on the circle");
        // Heading = the tangent there: the angle swept from the centre.
        let swept = s.pos[0].atan2(r - s.pos[1]);
        close(s.heading, swept, 1e-9, "tangent heading");
        // Along the circle at the plan's pace (its chords are 2.5 cm shorter per metre).
        close(swept * r, v * 0.1 * (j + 1) as f64, 2e-3, "arc length");
    }
}

#[test]
fn tracker_respects_its_acceleration_and_curvature_limits() {
    let cfg = TrackerConfig::default(); // +4 / −8 m/s², |κ| ≤ 0.3
    // A plan accelerating at 20 m/s² from rest: the ego accelerates at 4 m/s² exactly, so
    // after 10 steps v = 4 and x = 0.1·Σ 0.4·i = 2.2 (v'·dt per step).
    let plan = TrackPlan::new((0..=50).map(|i| [10.0 * (0.1 * i as f64).powi(2), 0.0]).collect())
        .expect("finite");
    let mut s = EgoState { pos: [0.0, 0.0], heading: 0.0, speed: 0.0 };
    for j in 0..10 {
        s = integrate(&s, control(&cfg, &s, &plan, j, 0.1), &cfg, 0.1);
    }
    close(s.speed, 4.0, 1e-9, "speed at the acceleration limit");
    close(s.pos[0], 2.2, 1e-9, "distance at the acceleration limit");
    // Brake with −100: v drops by 8·0.1 per step and stops at 0, never reverses.
    let mut b = EgoState { pos: [0.0, 0.0], heading: 0.0, speed: 2.0 };
    b = integrate(&b, Control { accel: -100.0, curvature: 0.0 }, &cfg, 0.1);
    close(b.speed, 1.2, 1e-12, "braking limit");
    for _ in 0..5 {
        b = integrate(&b, Control { accel: -100.0, curvature: 0.0 }, &cfg, 0.1);
    }
    close(b.speed, 0.0, 0.0, "stopped");
    // Curvature 1.0 is clamped to 0.3: the step is an arc of length v'·dt on the circle of
    // radius 1/0.3 tangent to the ego.
    let s0 = EgoState { pos: [0.0, 0.0], heading: 0.0, speed: 10.0 };
    let s1 = integrate(&s0, Control { accel: 0.0, curvature: 1.0 }, &cfg, 0.1);
    let rad = 1.0 / 0.3;
    close(s1.pos[0].hypot(s1.pos[1] - rad), rad, 1e-9, "on the limit circle");
    close(s1.heading, 0.3 * 1.0, 1e-12, "heading change κ·v'·dt");
    // A point to the left of the ego asks pure pursuit for 2y / (x² + y²).
    let far = TrackPlan::new(vec![[0.0, 0.0], [4.0, 1.0], [8.0, 2.0]]).expect("finite");
    let c = control(&cfg, &EgoState { pos: [0.0, 0.0], heading: 0.0, speed: 1.0 }, &far, 0, 0.1);
    close(c.curvature, 2.0 / 17.0, 1e-12, "pure pursuit on (4, 1)");
}

fn scene_of(sc: &Scenario, mode: AgentMode) -> Scene<'_> {
    Scene::new(sc, 80, 10, mode, &AgentConfig::default()).expect("the scene can be simulated")
}

fn run(scene: &Scene<'_>, driver: Driver, plan: Option<Vec<[f64; 2]>>) -> Rollout {
    let mut r = Rollout::new(scene, driver, None);
    if driver == Driver::Tracker {
        r.set_plan(plan);
    }
    while !r.done(scene) {
        r.step(scene, &AgentConfig::default(), &TrackerConfig::default());
    }
    r
}

#[test]
fn log_ego_in_log_traffic_reproduces_the_log_exactly() {
    for sc in bundled_scenes() {
        let scene = scene_of(&sc, AgentMode::Log);
        let r = run(&scene, Driver::Log, None);
        assert_eq!(r.states.len(), scene.steps() + 1);
        for (k, states) in r.states.iter().enumerate() {
            for (t, s) in states.iter().enumerate() {
                assert_eq!(*s, scene.log_state(t, k), "{} track {t} step {k}", sc.scenario_id());
            }
        }
        let g = SceneGeometry::new(&scene);
        let m = score(&scene, &g, &r, &MetricConfig::default());
        assert_eq!(m.log_divergence_m, 0.0);
        assert!(!m.overlap, "synthetic logs have no overlaps");
        if let Some(p) = m.progress_ratio {
            assert_eq!(p, 1.0, "{}", sc.scenario_id());
        }
    }
}

/// States of `r` that differ from the log (agents that reacted).
fn reacted(scene: &Scene<'_>, r: &Rollout) -> usize {
    r.states
        .iter()
        .enumerate()
        .map(|(k, s)| s.iter().enumerate().filter(|(t, st)| **st != scene.log_state(*t, k)).count())
        .sum()
}

#[test]
fn log_ego_in_idm_traffic_has_no_invented_collisions() {
    let mut scenes = bundled_scenes();
    let cfg = SynthConfig::default();
    scenes.extend((0..60).map(|i| generate(&cfg, 3_131, i)));
    let (mut overlaps, mut reactions, mut progress) = (0, 0, Vec::new());
    for sc in &scenes {
        let scene = scene_of(sc, AgentMode::Idm);
        let r = run(&scene, Driver::Log, None);
        let g = SceneGeometry::new(&scene);
        let m = score(&scene, &g, &r, &MetricConfig::default());
        overlaps += usize::from(m.overlap);
        reactions += reacted(&scene, &r);
        progress.extend(m.progress_ratio);
        // The ego itself is the log.
        for (k, s) in r.states.iter().enumerate() {
            assert_eq!(s[scene.sdc], scene.log_state(scene.sdc, k));
        }
    }
    assert_eq!(overlaps, 0, "the replayed log ego overlaps in IDM traffic");
    assert!(reactions > 0, "some agent reacts to the ego in 84 scenes");
    assert!(progress.iter().all(|&p| p == 1.0));
}

/// Agent-steps off their logs in the log ego's IDM rollouts of `scenes` with `cfg`, and all
/// agent-steps present.
fn off_log(scenes: &[Scenario], cfg: &AgentConfig) -> (usize, usize) {
    let (mut off, mut all) = (0, 0);
    for sc in scenes {
        let scene = Scene::new(sc, 80, 10, AgentMode::Idm, cfg).expect("scene");
        let mut r = Rollout::new(&scene, Driver::Log, None);
        while !r.done(&scene) {
            r.step(&scene, cfg, &TrackerConfig::default());
        }
        for (k, s) in r.states.iter().enumerate() {
            for (t, st) in s.iter().enumerate().filter(|(t, st)| *t != scene.sdc && st.valid()) {
                all += 1;
                off += usize::from(*st != scene.log_state(t, k));
            }
        }
    }
    (off, all)
}

#[test]
fn with_the_log_ego_agents_stay_on_their_logs_unlike_pure_waymax_idm() {
    // The default reacts to the ego and to agents that left their logs, with a 1 s headway;
    // pure Waymax IDM reacts to everyone with 2 s and so invents traffic around a log ego
    // that changes nothing (the reason for the default, `AgentConfig::react_to_log_agents`).
    let scenes = bundled_scenes();
    let (off, all) = off_log(&scenes, &AgentConfig::default());
    let mut waymax = AgentConfig { react_to_log_agents: true, ..AgentConfig::default() };
    waymax.vehicle.time_headway_s = 2.0;
    let (off_w, all_w) = off_log(&scenes, &waymax);
    assert_eq!(all, all_w, "the same agents are present");
    assert!((off as f64) < 0.01 * all as f64, "{off} of {all} agent-steps off their logs");
    assert!(off_w > 3 * off.max(1), "pure Waymax IDM: {off_w} of {all_w} off their logs");
}

/// The straight hand-made scene (SDC at x = t − 10 at 10 m/s) with a follower 20 m behind
/// the SDC at the same speed, absent from the log at steps 30..=35.
fn follower_scene() -> Scenario {
    let states = (0..91)
        .map(|t| {
            if (30..=35).contains(&t) {
                missing()
            } else {
                state((t as f64 - 10.0) - 20.0, 0.0, 0.0, 4.5, 2.0, 10.0, 0.0)
            }
        })
        .collect();
    straight_scene(10.0, vec![track(1, 1, states)])
}

#[test]
fn idm_follower_stops_behind_a_braking_ego_and_stays_absent_where_the_log_is() {
    let sc = follower_scene();
    let scene = scene_of(&sc, AgentMode::Idm);
    // The ego's plan: stand still where it is (it brakes at 8 m/s² to a stop).
    let stop = vec![[0.0, 0.0]; 51];
    let r = run(&scene, Driver::Tracker, Some(stop));
    let ego_x = |k: usize| r.states[k][0].center_x();
    // v_i = 10 − 0.8·i for 12 steps, then 0: Σ v_i·0.1 = 5.76 m.
    close(ego_x(scene.steps()), 5.76, 1e-6, "the ego's stopping distance");
    for (k, s) in r.states.iter().enumerate() {
        let abs = scene.start + k;
        let f = &s[1];
        assert_eq!(f.valid(), !(30..=35).contains(&abs), "follower presence at step {abs}");
        if f.valid() {
            // Bumper to bumper: never touching the ego.
            let gap = ego_x(k) - f.center_x() - 4.5;
            assert!(gap > 0.5, "gap {gap} at step {abs}");
        }
    }
    // At the end the follower has left its log (it would be 60 m ahead of where it is) and
    // stands behind the ego near the IDM's s0 = 2 m.
    let last = &r.states[scene.steps()][1];
    assert!(last.velocity_x().abs() < 0.05, "follower stopped: {}", last.velocity_x());
    let gap = ego_x(scene.steps()) - last.center_x() - 4.5;
    assert!((1.5..4.0).contains(&gap), "standing gap {gap}");
    assert!(last.center_x() < scene.log_state(1, scene.steps()).center_x() - 50.0);
}

#[test]
fn unusable_agent_paths_fall_back_to_replay_and_bad_scenes_are_skipped() {
    let one = (0..91)
        .map(|t| if t == 40 { state(5.0, 10.0, 0.0, 4.5, 2.0, 1.0, 0.0) } else { missing() });
    let jump = (0..91).map(|t| {
        state(if t < 50 { t as f64 } else { 500.0 + t as f64 }, 10.0, 0.0, 4.5, 2.0, 10.0, 0.0)
    });
    let nan = (0..91)
        .map(|t| state(if t == 60 { f64::NAN } else { t as f64 }, -10.0, 0.0, 4.5, 2.0, 10.0, 0.0));
    let sc = straight_scene(
        10.0,
        vec![track(1, 1, one.collect()), track(2, 1, jump.collect()), track(3, 1, nan.collect())],
    );
    let scene = scene_of(&sc, AgentMode::Idm);
    assert_eq!(scene.fallbacks.get(SHORT_PATH), Some(&1));
    assert_eq!(scene.fallbacks.get(INVALID_PATH), Some(&2));
    // They replay: the log ego's rollout is the log for them (compared as text: NaN ≠ NaN).
    let r = run(&scene, Driver::Log, None);
    for (k, s) in r.states.iter().enumerate() {
        for t in 1..4 {
            assert_eq!(format!("{:?}", s[t]), format!("{:?}", scene.log_state(t, k)));
        }
    }
    // The NaN state is no obstacle and no overlap: the metrics stay finite.
    let m = score(&scene, &SceneGeometry::new(&scene), &r, &MetricConfig::default());
    assert!(m.log_divergence_m.is_finite() && !m.overlap);
    // Scenes: the SDC missing at the current step; a log that ends right after it.
    let mut bad = straight_scene(10.0, vec![]);
    bad.tracks[0].states[10] = missing();
    assert_eq!(
        Scene::new(&bad, 80, 10, AgentMode::Idm, &AgentConfig::default()).err(),
        Some(SDC_INVALID)
    );
    let mut short = straight_scene(10.0, vec![]);
    short.tracks[0].states.truncate(15);
    assert_eq!(
        Scene::new(&short, 80, 10, AgentMode::Idm, &AgentConfig::default()).err(),
        Some(SHORT_LOG)
    );
}

/// The straight scene with road edges at y = ±3.5 and, if `parked`, a parked car at
/// x = 40, y = 0.
fn metric_scene(parked: bool) -> Scenario {
    let mut others = Vec::new();
    if parked {
        others.push(track(
            1,
            1,
            (0..91).map(|_| state(40.0, 0.0, 0.0, 4.5, 2.0, 0.0, 0.0)).collect(),
        ));
    }
    let mut sc = straight_scene(10.0, others);
    for (id, y) in [(10, 3.5), (11, -3.5)] {
        sc.map_features.push(MapFeature {
            id: Some(id),
            feature_data: Some(FeatureData::RoadEdge(RoadEdge {
                r#type: Some(1),
                polyline: vec![MapPoint::new(-100.0, y, 0.0), MapPoint::new(300.0, y, 0.0)],
            })),
        });
    }
    sc
}

fn metrics_of(sc: &Scenario, driver: Driver, plan: Option<Vec<[f64; 2]>>) -> RolloutMetrics {
    let scene = scene_of(sc, AgentMode::Log);
    let r = run(&scene, driver, plan);
    score(&scene, &SceneGeometry::new(&scene), &r, &MetricConfig::default())
}

#[test]
fn closed_loop_metrics_match_hand_derived_values() {
    // The log drives through the red light at x = 30 (front x + 2.25 passes 30 between
    // k = 27 and 28) and follows the lane: a red-light run; constant speed: feasible.
    let log = metrics_of(&metric_scene(false), Driver::Log, None);
    assert!(log.red_light && !log.overlap && !log.offroad && !log.offroute && !log.infeasible);
    assert_eq!(log.progress_ratio, Some(1.0));
    close(log.acc, 0.0, 1e-6, "acc");
    // With a parked car centred at x = 40: the fronts touch when x + 2.25 ≥ 37.75, i.e.
    // x = 36 → k = 36, 3.6 s.
    let hit = metrics_of(&metric_scene(true), Driver::Log, None);
    assert!(hit.overlap);
    close(hit.first_overlap_s.expect("overlaps"), 3.6, 1e-9, "time to first overlap");
    // A stop plan: braking at the tracker's 8 m/s² is infeasible (|a| > 6), the ego stops
    // after 10²/(2·8) ≈ 6.25 m (+ one step), short of the stop line; progress = that / 80 m.
    let stop = metrics_of(&metric_scene(false), Driver::Tracker, Some(vec![[0.0, 0.0]; 51]));
    assert!(stop.infeasible && !stop.red_light && !stop.overlap);
    let p = stop.progress_ratio.expect("the log advances 80 m");
    assert!((0.07..0.1).contains(&p), "progress ratio {p}");
    // A plan that drifts 6 m left over 5 s at 10 m/s: it crosses the edge at y = 3.5 (its
    // box at y ≥ 2.5) and gets more than 5 m from the route (the log's path, y = 0).
    let drift: Vec<[f64; 2]> = (0..=50).map(|i| [i as f64, 6.0 * i as f64 / 50.0]).collect();
    let off = metrics_of(&metric_scene(false), Driver::Tracker, Some(drift));
    assert!(off.offroad && off.offroute);
    assert!(off.log_divergence_m > 1.0);
}

#[test]
fn accumulator_sums_are_exact_and_paired_counts_hand_derived() {
    let mut s = Moments::default();
    for x in [1.0, 2.0, 3.0, 4.0] {
        s.add(x);
    }
    close(s.mean().expect("four values"), 2.5, 1e-12, "mean");
    // Sample sd of 1..4 = √(5/3); t(0.975, 3) = 3.182446305284263.
    let half = 3.182446305284263 * (5.0f64 / 3.0).sqrt() / 2.0;
    let ci = s.ci95();
    close(ci[0], 2.5 - half, 1e-9, "ci lo");
    close(ci[1], 2.5 + half, 1e-9, "ci hi");
    let cfg = ClosedLoopConfig::default();
    let mut acc = ClosedLoopAccumulator::new(&cfg);
    let m = |overlap: bool| RolloutMetrics { overlap, ..Default::default() };
    // IL overlaps in scenes 0, 1; OPGP in 1, 2: one removed, one added.
    for (i, (il, op)) in
        [(true, false), (true, true), (false, true), (false, false)].iter().enumerate()
    {
        acc.add_scene(&format!("s{i}"), &[m(false), m(false), m(*il), m(*op)]);
    }
    assert_eq!(acc.paired[0].first_only, 1, "removed");
    assert_eq!(acc.paired[0].second_only, 1, "added");
    assert_eq!(acc.methods[Method::Opgp.index()].rates[0].k, 2);
    assert_eq!(acc.worst.first().map(|w| w.scenario_id.as_str()), Some("s1"));
    assert_eq!(METHODS.len(), acc.methods.len());
}

fn refiner() -> Refiner<'static> {
    Refiner::new(RefinerConfig::default(), None).expect("default refiner config is valid")
}

fn options(shard: ShardSpec, batch: usize) -> EvalOptions {
    EvalOptions {
        shard,
        batch_items: batch,
        closed_loop: Some(ClosedLoopConfig { horizon_s: 4.0, ..ClosedLoopConfig::default() }),
        ..EvalOptions::default()
    }
}

#[test]
fn closed_loop_shards_merge_to_the_single_run() {
    let input = EvalInput::TfRecord { files: vec![bundled()], features: FeatureConfig::opgp() };
    let r = refiner();
    let whole = evaluate(&input, &ConstantVelocity, &r, &options(ShardSpec::default(), 8))
        .expect("single run");
    let part = whole.partial.closed_loop.as_ref().expect("closed-loop part");
    assert_eq!(part.accumulator.scenes, 24);
    assert_eq!(part.timings.scene_steps, 24 * 40);
    let json = |p: &opgp::eval::Partial| {
        EvalReport::new(&p.accumulator, &p.device, &p.stage1)
            .with_closed_loop(p.closed_loop.as_ref())
            .to_json()
    };
    let mut parts = Vec::new();
    for i in (0..3).rev() {
        let o = options(ShardSpec::new(i, 3).expect("shard"), 5);
        parts.push(evaluate(&input, &ConstantVelocity, &r, &o).expect("shard run").partial);
    }
    let (merged, missing) = merge_partials(&parts).expect("merge");
    assert!(missing.is_empty());
    assert_eq!(json(&merged), json(&whole.partial), "merged shards equal the single run");
    let v: serde_json::Value = serde_json::from_str(&json(&whole.partial)).expect("JSON");
    let c = &v["closed_loop"];
    assert_eq!(c["agents"], "idm");
    assert_eq!(c["replan_s"], 1.0);
    for m in ["log", "constant_velocity", "vanilla_il", "opgp"] {
        for k in [
            "overlap_rate",
            "offroad_rate",
            "offroute_rate",
            "red_light_rate",
            "progress_ratio",
            "kinematic_infeasibility_rate",
            "log_divergence_m",
            "jerk",
            "acc",
            "lat_acc",
            "time_to_first_overlap_s",
        ] {
            assert!(c[m].get(k).is_some(), "closed_loop.{m}.{k}");
            // An interval exactly where there is a value (a mean over no scenes has neither).
            assert_eq!(
                c[m]["ci95"][k].is_array(),
                c[m][k].is_number(),
                "closed_loop.{m}.ci95.{k} beside {}",
                c[m][k]
            );
        }
    }
    for k in ["overlap_rate", "offroad_rate", "progress_ratio", "log_divergence_m"] {
        assert!(c["opgp"][k].is_number(), "closed_loop.opgp.{k} is a number on these scenes");
    }
    assert!(c["opgp_vs_il"]["overlap_rate"]["p_value"].is_number());
    // Constant-velocity stage 1: the Vanilla-IL plan is the constant-velocity plan, so both
    // rows are one and the same rollout.
    assert_eq!(c["vanilla_il"]["overlap_rate"], c["constant_velocity"]["overlap_rate"]);
    assert_eq!(c["log"]["overlap_rate"], 0.0);
}

#[test]
fn closed_loop_refuses_a_cache_and_bad_settings() {
    let cache =
        EvalInput::Cache { path: PathBuf::from("/nonexistent"), features: FeatureConfig::opgp() };
    let err = evaluate(&cache, &ConstantVelocity, &refiner(), &options(ShardSpec::default(), 8));
    assert!(matches!(err, Err(EvalError::Config(m)) if m.contains("TFRecord")));
    for bad in [
        ClosedLoopConfig { replan_s: 0.25, ..ClosedLoopConfig::default() },
        ClosedLoopConfig { replan_s: 6.0, ..ClosedLoopConfig::default() },
        ClosedLoopConfig { horizon_s: -1.0, ..ClosedLoopConfig::default() },
    ] {
        assert!(bad.validate().is_err(), "{bad:?}");
    }
    assert!(ClosedLoopConfig::default().validate().is_ok());
}

/// `eval --closed-loop` end to end: the JSON section, the Markdown table, and an animated PNG
/// per rendered scene (an `acTL` chunk with one frame per 0.2 s, IL and OPGP side by side);
/// closed-loop options without `--closed-loop` and a cache input are one-line errors.
#[test]
fn eval_closed_loop_cli_prints_the_section_and_draws_animated_rollouts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("cl");
    let data = bundled();
    let (ok, json, err) = opgp(&[
        "eval",
        "--baseline",
        "cv",
        "--data",
        data.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
        "--closed-loop",
        "--agents",
        "log",
        "--horizon-s",
        "2",
        "--render-worst",
        "1",
        "--json",
    ]);
    assert!(ok, "eval --closed-loop: {err}");
    let v = last_json(&json);
    assert_eq!(v["closed_loop"]["agents"], "log");
    assert_eq!(v["closed_loop"]["horizon_s"], 2.0);
    assert_eq!(v["closed_loop"]["scenes"], 24);
    assert!(err.contains("scene-steps/s"), "throughput line in {err}");
    let md = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    assert!(md.contains("Closed loop (log agents") && md.contains("| OPGP |"), "{md}");
    let apng: Vec<_> = std::fs::read_dir(&out)
        .expect("out dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("closed-loop-"))
        .collect();
    assert_eq!(apng.len(), 1, "one rollout picture; stderr: {err}");
    let bytes = std::fs::read(apng[0].path()).expect("png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let actl = bytes.windows(4).position(|w| w == b"acTL").expect("an animated PNG");
    let frames = u32::from_be_bytes(bytes[actl + 4..actl + 8].try_into().expect("4 bytes"));
    assert_eq!(frames, 11, "2 s at one frame per 0.2 s, both ends");
    let (ok, _, err) = opgp(&["eval", "--agents", "idm", "--out", out.to_str().expect("utf-8")]);
    assert!(!ok && err.contains("--closed-loop"), "{err}");
}
