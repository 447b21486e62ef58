//! Plans integrated along the reference route (`plan.frame = "route"`): hand-derived poses
//! on a straight and a circular route, the clamp at the route's end, the gradient against
//! finite differences, the host-side resampling of the cached route, and fine-tuning only the
//! planning head of a trained network into the route frame (`train.trainable = "plan_head"`).

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use opgp::features::route::RefRoute;
use opgp::model::batching::{route_stations, training_batch};
use opgp::model::{
    InputConfig, OpgpConfig, PlanConfig, PlanFrame, Trainable, integrate_route, integrate_unicycle,
};
use opgp::train::{load_run, train};

use crate::common::rng::rng_lock;
use crate::score_context::{options, trained_base};
use crate::train::tiny;

const S: usize = 50;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

fn route_config() -> PlanConfig {
    PlanConfig { frame: PlanFrame::Route, ..PlanConfig::default() }
}

/// `[1, 1, 50, 2]` actions repeating (accel, lateral speed).
fn actions(accel: f32, lateral: f32, device: &Device) -> Tensor<4> {
    let a: Vec<f32> = (0..S).flat_map(|_| [accel, lateral]).collect();
    Tensor::from_data(TensorData::new(a, [1, 1, S, 2]), device)
}

fn ego(speed: f32, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(vec![0.0, 0.0, 0.0, speed, 0.0], [1, 5]), device)
}

/// A route `[1, R, 3]` through `f(s)` = (x, y, heading) at s = 0, 1, … m.
fn route(points: usize, f: impl Fn(f32) -> [f32; 3], device: &Device) -> Tensor<3> {
    let v: Vec<f32> = (0..points).flat_map(|j| f(j as f32)).collect();
    Tensor::from_data(TensorData::new(v, [1, points, 3]), device)
}

fn offset(d: f32, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(vec![d], [1, 1]), device)
}

#[test]
fn a_straight_route_is_the_unicycle_at_zero_yaw_rate_plus_the_lateral_offset() {
    let device = Device::ndarray();
    let line = route(256, |s| [s, 0.0, 0.0], &device);
    let cfg = route_config();
    for accel in [1.0f32, 7.0, -5.0] {
        let along = values(integrate_route(
            actions(accel, 0.0, &device),
            ego(10.0, &device),
            line.clone(),
            offset(0.0, &device),
            1.0,
            &cfg,
        ));
        let uni =
            values(integrate_unicycle(actions(accel, 0.0, &device), ego(10.0, &device), &cfg));
        for (i, (a, u)) in along.iter().zip(&uni).enumerate() {
            assert!((a - u).abs() < 2e-3, "a = {accel}, value {i}: route {a} vs unicycle {u}");
        }
    }
    // Offset 0.5 m left at the start, then 0.2 m/s left: y_n = 0.5 + 0.02 n; 3 m/s is
    // clamped to max_lateral_speed = 2: y_n = 0.5 + 0.2 n.
    for (lateral, per_step) in [(0.2f32, 0.02f32), (3.0, 0.2)] {
        let p = values(integrate_route(
            actions(0.0, lateral, &device),
            ego(10.0, &device),
            line.clone(),
            offset(0.5, &device),
            1.0,
            &cfg,
        ));
        for n in [1usize, 25, 50] {
            let (x, y, h) = (p[(n - 1) * 3], p[(n - 1) * 3 + 1], p[(n - 1) * 3 + 2]);
            assert!((x - n as f32).abs() < 1e-3, "step {n}: x {x}");
            assert!((y - (0.5 + per_step * n as f32)).abs() < 1e-4, "step {n}: y {y}");
            assert_eq!(h, 0.0);
        }
    }
}

#[test]
fn a_circular_route_is_followed_at_its_arc_length_and_offset_along_its_normal() {
    // A left turn of radius 40 m about (0, 40): at arc length s the pose is
    // (40 sin(s/40), 40 (1 − cos(s/40)), s/40). At 7.3 m/s the plan is at s_n = 0.73 n, between
    // stations; the chord between stations 1 m apart is at most 1/(8 · 40) = 0.003 m inside
    // the arc. An offset d to the left puts the pose on the circle of radius 40 − d.
    let device = Device::ndarray();
    let rc = 40.0f32;
    let arc = route(256, |s| [rc * (s / rc).sin(), rc * (1.0 - (s / rc).cos()), s / rc], &device);
    for d in [0.0f32, 1.5] {
        let p = values(integrate_route(
            actions(0.0, 0.0, &device),
            ego(7.3, &device),
            arc.clone(),
            offset(d, &device),
            1.0,
            &route_config(),
        ));
        for n in [1usize, 17, 50] {
            let s = 0.73 * n as f32;
            let got = &p[(n - 1) * 3..n * 3];
            let (sin, cos) = (s / rc).sin_cos();
            let want = [(rc - d) * sin, rc - (rc - d) * cos];
            let off = ((got[0] - want[0]).powi(2) + (got[1] - want[1]).powi(2)).sqrt();
            assert!(off < 4e-3, "d {d}, step {n}: ({}, {}) vs {want:?}", got[0], got[1]);
            assert!((got[2] - s / rc).abs() < 1e-5, "heading {} vs {}", got[2], s / rc);
        }
    }
}

#[test]
fn progress_stops_at_the_last_station_and_the_heading_turns_the_short_way() {
    let device = Device::ndarray();
    // 11 stations, 10 m: at 30 m/s the plan reaches the end after 0.4 s and stays there.
    let short = route(11, |s| [s, 0.0, 0.0], &device);
    let p = values(integrate_route(
        actions(0.0, 0.0, &device),
        ego(30.0, &device),
        short,
        offset(0.0, &device),
        1.0,
        &route_config(),
    ));
    for n in [4usize, 10, 50] {
        let x = p[(n - 1) * 3];
        assert!((9.99..=10.0).contains(&x), "step {n}: x {x}");
    }
    // Heading from 3.1 to −3.1 rad over one station (0.083 rad the short way round): halfway
    // it is π, not 0.
    let wrap = route(3, |s| [s, 0.0, if s < 0.5 { 3.1 } else { -3.1 }], &device);
    let v = Tensor::<2>::from_data(TensorData::new(vec![0.0, 0.0, 0.0, 5.0, 0.0], [1, 5]), &device);
    let p = values(integrate_route(
        actions(0.0, 0.0, &device).narrow(2, 0, 1),
        v,
        wrap,
        offset(0.0, &device),
        1.0,
        &route_config(),
    ));
    // s = 0.5 m: 3.1 + 0.5 · (2π − 6.2).
    let want = 3.1 + 0.5 * (2.0 * std::f32::consts::PI - 6.2);
    assert!((p[2] - want).abs() < 1e-4, "heading {} vs {want}", p[2]);
}

#[test]
fn the_route_integration_gradient_matches_finite_differences() {
    // d(x_50 + 2 y_50 + h_50)/d(actions) on the circular route with varying actions.
    let rc = 40.0f32;
    let f = |s: f32| [rc * (s / rc).sin(), rc * (1.0 - (s / rc).cos()), s / rc];
    let a: Vec<f32> = (0..S)
        .flat_map(|i| [0.8 * ((i as f32) * 0.3).sin(), 0.3 * ((i as f32) * 0.2).cos()])
        .collect();
    let objective = |a: &[f32], device: &Device| -> Tensor<1> {
        let acts = Tensor::<4>::from_data(TensorData::new(a.to_vec(), [1, 1, S, 2]), device);
        let p = integrate_route(
            acts,
            ego(8.0, device),
            route(256, f, device),
            offset(0.4, device),
            1.0,
            &route_config(),
        )
        .narrow(2, S - 1, 1)
        .reshape([3]);
        let w = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 2.0, 1.0], [3]), device);
        (p * w).sum()
    };
    let ad = Device::ndarray().autodiff();
    let acts = Tensor::<4>::from_data(TensorData::new(a.clone(), [1, 1, S, 2]), &ad).require_grad();
    let p = integrate_route(
        acts.clone(),
        ego(8.0, &ad),
        route(256, f, &ad),
        offset(0.4, &ad),
        1.0,
        &route_config(),
    )
    .narrow(2, S - 1, 1)
    .reshape([3]);
    let w = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 2.0, 1.0], [3]), &ad);
    let grads = (p * w).sum().backward();
    let g = values(acts.grad(&grads).expect("action gradient"));
    let cpu = Device::ndarray();
    let eps = 2e-3f32;
    for i in [0usize, 1, 20, 21, 60, 61, 98, 99] {
        let bump = |d: f32| {
            let mut v = a.clone();
            v[i] += d;
            f64::from(objective(&v, &cpu).into_scalar::<f32>())
        };
        let fd = (bump(eps) - bump(-eps)) / (2.0 * f64::from(eps));
        assert!(
            (f64::from(g[i]) - fd).abs() < 1e-2 * (1.0 + fd.abs()),
            "d/daction[{i}] {} vs {fd}",
            g[i]
        );
    }
    // The acceleration of step 1 moves the end by about dt² · 50 = 0.5 m along the route.
    assert!(g[0] > 0.3, "{}", g[0]);
}

/// A cached route: stations every 0.1 m along y = 0.01 x² from x = −20 to 100, the SDC's
/// station at x = 0.
fn parabola() -> RefRoute {
    let xs: Vec<f32> = (0..=1200).map(|i| -20.0 + 0.1 * i as f32).collect();
    RefRoute {
        spacing_m: 0.1,
        ego_index: 200,
        y: xs.iter().map(|x| 0.01 * x * x).collect(),
        yaw: xs.iter().map(|x| (0.02 * x).atan()).collect(),
        curvature: vec![0.0; xs.len()],
        speed_limit: vec![10.0; xs.len()],
        crosswalk: vec![0; xs.len()],
        x: xs,
        red_light_station: None,
    }
}

#[test]
fn the_cached_route_is_resampled_from_the_sdc_station_and_continued_along_its_tangent() {
    let cfg = InputConfig { route_points: 300, route_step_m: 1.0, ..InputConfig::default() };
    // The "stations" are 0.1 m apart in x, not in arc length: station j of the resampling is
    // cached station 200 + 10 j.
    let r = parabola();
    let (st, off) = route_stations(&r, [0.0, -0.3], &cfg);
    assert_eq!(st.len(), 300);
    for j in [0usize, 1, 37, 100] {
        let x = j as f32;
        assert!(
            (st[j][0] - x).abs() < 1e-3 && (st[j][1] - 0.01 * x * x).abs() < 1e-2,
            "{j}: {:?}",
            st[j]
        );
        assert!((st[j][2] - (0.02 * x).atan()).abs() < 1e-4);
    }
    // Past the end (x = 100, y = 100) along the last chord's direction, 0.1 m per cached
    // station: station 150 is 50 · 10 · 0.1 m = 50 m further.
    let (tx, ty) = (0.1f32, 0.01 * (100.0f32.powi(2) - 99.9f32.powi(2)));
    let n = (tx * tx + ty * ty).sqrt();
    let want = [100.0 + 50.0 * tx / n, 100.0 + 50.0 * ty / n];
    assert!(
        (st[150][0] - want[0]).abs() < 2e-2 && (st[150][1] - want[1]).abs() < 2e-2,
        "{:?} vs {want:?}",
        st[150]
    );
    // The SDC 0.3 m to the right of a route heading 0 at its station.
    assert!((off + 0.3).abs() < 1e-6, "offset {off}");
    // Half-station resampling interpolates: 0.05 m → between cached stations 200 and 201.
    let half = InputConfig { route_step_m: 0.05, ..cfg.clone() };
    let (st, _) = route_stations(&r, [0.0, 0.0], &half);
    assert!((st[1][0] - 0.05).abs() < 1e-5 && (st[1][1] - 0.0).abs() < 1e-4);
    // No route: the straight line along the SDC's heading.
    let (st, off) = route_stations(&RefRoute::default(), [0.0, 0.0], &cfg);
    assert_eq!((st[7], off), ([7.0, 0.0, 0.0], 0.0));
}

#[test]
fn fine_tuning_the_plan_head_into_the_route_frame_keeps_the_occupancy() {
    let _rng = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let (samples, cache, base, _) = trained_base(dir.path(), 5);
    let device = Device::ndarray();

    let mut cfg = tiny();
    cfg.train.seed = 5;
    cfg.plan.frame = PlanFrame::Route;
    cfg.train.trainable = Trainable::PlanHead;
    cfg.train.epochs = 2;
    cfg.train.lr = 1e-2;
    let err = train(&options(cfg.clone(), &cache, &dir.path().join("x"), None), &device)
        .expect_err("plan_head without --init");
    assert!(err.to_string().contains("plan_head") && err.to_string().contains("--init"), "{err}");

    let tuned = dir.path().join("tuned");
    let history = train(&options(cfg, &cache, &tuned, Some(&base)), &device).expect("fine-tune");
    let (a, _) = load_run(&base, &device).expect("base run");
    let (b, b_cfg) = load_run(&tuned, &device).expect("tuned run");
    assert_eq!(b_cfg.plan.frame, PlanFrame::Route);
    let refs: Vec<&_> = samples.iter().collect();
    let batch = training_batch(&refs, &b_cfg.input).expect("batch");
    let input = batch.input.to_tensors(&b_cfg, &device).expect("tensors");
    let (oa, ob) = (a.forward(&input), b.forward(&input));
    assert_eq!(values(oa.occupancy.clone()), values(ob.occupancy.clone()), "occupancy untouched");
    assert_ne!(values(oa.plans().expect("plans")), values(ob.plans().expect("plans")));
    assert!(history[1].train_plan < history[0].train_plan, "the plan loss falls: {history:?}");
}

#[test]
fn the_route_config_is_small_in_the_route_frame() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/configs");
    let route = OpgpConfig::from_file(dir.join("route.toml")).expect("route.toml");
    let small = OpgpConfig::from_file(dir.join("small.toml")).expect("small.toml");
    assert_eq!(route.plan.frame, PlanFrame::Route);
    assert_eq!(small.plan.frame, PlanFrame::Unicycle);
    let mut plan = route.plan.clone();
    plan.frame = PlanFrame::Unicycle;
    assert_eq!(plan, small.plan);
    assert_eq!(
        (&route.input, &route.visual, &route.vector),
        (&small.input, &small.visual, &small.vector)
    );
    assert_eq!((&route.occupancy, &route.loss), (&small.occupancy, &small.loss));
    // A negative lateral clamp is a config error.
    let mut bad = small;
    bad.plan.max_lateral_speed = -1.0;
    assert!(bad.validate().expect_err("negative clamp").to_string().contains("max_lateral_speed"));
}
