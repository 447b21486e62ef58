//! Feature pipeline: the rasteriser against Waymo's official grids of the real scenario (cell
//! for cell), hand-derived rasteriser cases, the reference route and the vectors.

use crate::common::scenes as support;

use opgp::features::raster::rasterise;
use opgp::features::{FeatureConfig, build_sample};
use opgp::metrics::occupancy::{OccupancyAccumulator, WaypointGrids};
use support::*;

fn reference_json() -> Option<serde_json::Value> {
    let dir = womd_dir()?;
    let text = std::fs::read_to_string(dir.join("reference/reference_values.json"))
        .expect("read reference_values.json");
    Some(serde_json::from_str(&text).expect("parse reference_values.json"))
}

fn ref_grid(tag: &str, class: &str) -> Option<Vec<u8>> {
    let dir = womd_dir()?;
    let path =
        dir.join(format!("reference/scenario_637f20cafde22ff8__{tag}_{class}_occupancy_u8.bin"));
    Some(std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

const CLASSES: [&str; 3] = ["vehicles", "pedestrians", "cyclists"];

/// Compares our observed / occluded planes with the official [K][3][H][W] file at `ref_k`.
fn assert_grids_equal(cfg: &FeatureConfig, tag: &str, ref_k: &[usize], with_origin: bool) {
    let Some(scenario) = real_scenario() else { return };
    let (_, _, r) = rasterise(&scenario, cfg, 10).expect("rasterise the real scenario");
    let hw = cfg.grid.height * cfg.grid.width;
    for (c, class) in CLASSES.iter().enumerate() {
        let official = ref_grid(tag, class).expect("reference grid file");
        assert!(
            official.len().is_multiple_of(3 * hw)
                && official.len() / (3 * hw) > *ref_k.iter().max().unwrap_or(&0),
            "{tag} {class}: unexpected file size"
        );
        for (k, &rk) in ref_k.iter().enumerate() {
            let mut channels = vec![(0, &r.observed, "observed"), (1, &r.occluded, "occluded")];
            if with_origin {
                channels.push((2, &r.flow_origin, "flow origin"));
            }
            for (ch, ours, name) in channels {
                let a = &official[(rk * 3 + ch) * hw..(rk * 3 + ch + 1) * hw];
                let b = ours.plane_u8(k * 3 + c);
                let diff = a.iter().zip(&b).filter(|(x, y)| (**x != 0) != (**y != 0)).count();
                assert_eq!(
                    diff,
                    0,
                    "{tag} {class} {name} waypoint {rk}: {diff} cells differ (official has {})",
                    a.iter().filter(|&&v| v != 0).count()
                );
            }
        }
    }
}

#[test]
fn challenge_grids_equal_official() {
    assert_grids_equal(
        &FeatureConfig::challenge(),
        "challenge_cumulative_false",
        &[0, 1, 2, 3, 4, 5, 6, 7],
        true,
    );
}

#[test]
fn opgp_grids_equal_official_at_1s_frames() {
    // The official 128 grid has 10 waypoints of 0.5 s; ours are its 1 s frames. (Its flow
    // origin is 0.5 s back, ours 1 s, so only observed / occluded compare.)
    assert_grids_equal(&FeatureConfig::opgp(), "opgp_128_1p6_5s_10wp", &[1, 3, 5, 7, 9], false);
}

/// Flow sums and cell counts against the JSON, for the challenge config and the cumulative one.
#[test]
fn flow_and_counts_match_reference_values() {
    let (Some(scenario), Some(refv)) = (real_scenario(), reference_json()) else { return };
    let mut cum = FeatureConfig::challenge();
    cum.cumulative_waypoints = true;
    for (tag, cfg) in [
        ("challenge_cumulative_false", FeatureConfig::challenge()),
        ("unittest_cumulative_true", cum),
    ] {
        let (_, _, r) = rasterise(&scenario, &cfg, 10).expect("rasterise");
        let hw = cfg.grid.height * cfg.grid.width;
        let real = &refv["real"]["scenario_637f20cafde22ff8"][tag];
        for (c, class) in CLASSES.iter().enumerate() {
            let v = &real[*class];
            assert_eq!(
                r.history.count(10 * 3 + c) as u64,
                v["current_cells"].as_u64().unwrap_or(0),
                "{tag} {class} current"
            );
            for (t, want) in v["past_cells_per_step"].as_array().expect("past").iter().enumerate() {
                assert_eq!(
                    r.history.count(t * 3 + c) as u64,
                    want.as_u64().unwrap_or(0),
                    "{tag} {class} past step {t}"
                );
            }
            for w in v["waypoints"].as_array().expect("waypoints") {
                let k = w["k"].as_u64().unwrap_or(0) as usize;
                let p = k * 3 + c;
                assert_eq!(
                    r.observed.count(p) as u64,
                    w["observed_cells"].as_u64().unwrap_or(0),
                    "{tag} {class} k={k} observed"
                );
                assert_eq!(
                    r.occluded.count(p) as u64,
                    w["occluded_cells"].as_u64().unwrap_or(0),
                    "{tag} {class} k={k} occluded"
                );
                assert_eq!(
                    r.flow_origin.count(p) as u64,
                    w["flow_origin_cells"].as_u64().unwrap_or(0),
                    "{tag} {class} k={k} origin"
                );
                let f = &r.flow[p * hw * 2..(p + 1) * hw * 2];
                let nz = f.chunks_exact(2).filter(|d| d[0] != 0.0 || d[1] != 0.0).count();
                assert_eq!(
                    nz as u64,
                    w["flow_nonzero_cells"].as_u64().unwrap_or(0),
                    "{tag} {class} k={k} flow cells"
                );
                for (off, key) in [(0, "flow_dx_sum"), (1, "flow_dy_sum")] {
                    let got: f64 = f.iter().skip(off).step_by(2).map(|&x| f64::from(x)).sum();
                    let want = w[key].as_f64().unwrap_or(f64::NAN);
                    assert!(
                        (got - want).abs() <= 1e-3 * want.abs().max(1.0),
                        "{tag} {class} k={k} {key}: {got} vs {want}"
                    );
                }
            }
        }
    }
}

/// End to end: our grids as truth and as prediction give the official metric values.
#[test]
fn official_metrics_from_our_grids() {
    let (Some(scenario), Some(refv)) = (real_scenario(), reference_json()) else { return };
    let mut cum = FeatureConfig::challenge();
    cum.cumulative_waypoints = true;
    for (tag, cfg) in [
        ("challenge_cumulative_false", FeatureConfig::challenge()),
        ("unittest_cumulative_true", cum),
    ] {
        let (_, _, r) = rasterise(&scenario, &cfg, 10).expect("rasterise");
        let hw = cfg.grid.height * cfg.grid.width;
        let f32s = |b: &opgp::features::BitPlanes, p: usize| -> Vec<f32> {
            b.plane_u8(p).into_iter().map(f32::from).collect()
        };
        let (obs, occ, org): (Vec<_>, Vec<_>, Vec<_>) = (
            (0..8).map(|k| f32s(&r.observed, k * 3)).collect(),
            (0..8).map(|k| f32s(&r.occluded, k * 3)).collect(),
            (0..8).map(|k| f32s(&r.flow_origin, k * 3)).collect(),
        );
        let truth: Vec<WaypointGrids> = (0..8)
            .map(|k| WaypointGrids {
                observed: &obs[k],
                occluded: &occ[k],
                flow: &r.flow[k * 3 * hw * 2..(k * 3 + 1) * hw * 2],
                flow_origin: &org[k],
            })
            .collect();
        let mut acc = OccupancyAccumulator::new(8);
        acc.add(&truth, &truth, 256, 256);
        let m = acc.finish();
        let v = &refv["real"]["scenario_637f20cafde22ff8"][tag]["metrics"]["pred_equals_gt"];
        for (got, key) in [
            (m.flow_warped_occupancy_auc, "vehicles_flow_warped_occupancy_auc"),
            (m.flow_warped_occupancy_iou, "vehicles_flow_warped_occupancy_iou"),
            (m.observed_auc, "vehicles_observed_auc"),
            (m.flow_epe, "vehicles_flow_epe"),
        ] {
            let want = v[key].as_f64().unwrap_or(f64::NAN);
            assert!((got - want).abs() <= 1e-5, "{tag} {key}: {got} vs official {want}");
        }
    }
}

fn small_cfg() -> FeatureConfig {
    FeatureConfig::opgp()
}

/// A static 3 m x 1.5 m vehicle 10 m ahead: x in [8.5, 11.5] m → rows 96 − round(1.6x) =
/// 78..=82; y in [−0.75, 0.75] → cols 64 − round(1.6y) = 63..=65. The SDC (4.5 x 2 m at the
/// origin): rows 92..=100, cols 62..=66.
#[test]
fn hand_derived_boxes() {
    let other = track(7, 1, (0..91).map(|_| state(10.0, 0.0, 0.0, 3.0, 1.5, 0.0, 0.0)).collect());
    let sc = straight_scene(2.5, vec![other]);
    let (_, _, r) = rasterise(&sc, &small_cfg(), 10).expect("rasterise");
    let cur = 10 * 3; // current step, vehicles
    let mut want = std::collections::BTreeSet::new();
    for row in 78..=82 {
        for col in 63..=65 {
            want.insert((row, col));
        }
    }
    for row in 92..=100 {
        for col in 62..=66 {
            want.insert((row, col));
        }
    }
    let got: std::collections::BTreeSet<(usize, usize)> = (0..128)
        .flat_map(|row| (0..128).map(move |col| (row, col)))
        .filter(|&(row, col)| r.history.get(cur, row, col))
        .collect();
    assert_eq!(got, want);
    // The SDC alone in the ego mask.
    assert_eq!(r.history_ego.count(10), 45);
    // Backward flow at 1 s: the SDC moved 2.5 m = 4 cells up, so each of its cells points 4 rows
    // down (dy = +4, dx = 0); the static vehicle has zero flow.
    let hw = 128 * 128;
    let f = &r.flow[..hw * 2];
    for row in 88..=96 {
        for col in 62..=66 {
            let i = row * 128 + col;
            assert_eq!((f[2 * i], f[2 * i + 1]), (0.0, 4.0), "flow at ({row}, {col})");
        }
    }
    assert_eq!(f.chunks_exact(2).filter(|d| d[0] != 0.0 || d[1] != 0.0).count(), 45);
}

/// Observed = valid at any history step; occluded = valid only in the future.
#[test]
fn observed_versus_occluded() {
    let ped = track(
        8,
        2,
        (0..91)
            .map(|t| if t >= 15 { state(5.0, 5.0, 0.0, 0.6, 0.6, 0.0, 0.0) } else { missing() })
            .collect(),
    );
    let cyc = track(
        9,
        3,
        (0..91)
            .map(|t| {
                if t == 0 || t >= 20 {
                    state(5.0, -5.0, 0.0, 1.8, 0.6, 0.0, 0.0)
                } else {
                    missing()
                }
            })
            .collect(),
    );
    let sc = straight_scene(0.0, vec![ped, cyc]);
    let (_, _, r) = rasterise(&sc, &small_cfg(), 10).expect("rasterise");
    for k in 0..5 {
        assert!(
            r.occluded.count(k * 3 + 1) > 0 && r.observed.count(k * 3 + 1) == 0,
            "pedestrian is occluded at k={k}"
        );
        assert!(
            r.observed.count(k * 3 + 2) > 0 && r.occluded.count(k * 3 + 2) == 0,
            "cyclist is observed at k={k}"
        );
    }
    assert_eq!(r.history.count(10 * 3 + 1), 0);
    assert!(r.history.count(2) > 0, "the cyclist is drawn at step 0, where it is valid");
}

/// Round half to even, with one sample point per box and 1 px/m: a centre 2.5 m right of the
/// SDC lands in col 64 + 2, 3.5 m in col 64 + 4.
#[test]
fn round_half_to_even() {
    let a = track(5, 2, (0..91).map(|_| state(0.0, -2.5, 0.0, 0.5, 0.5, 0.0, 0.0)).collect());
    let b = track(6, 2, (0..91).map(|_| state(0.0, -3.5, 0.0, 0.5, 0.5, 0.0, 0.0)).collect());
    let sc = straight_scene(0.0, vec![a, b]);
    let mut cfg = small_cfg();
    cfg.grid.pixels_per_meter = 1.0;
    cfg.grid.points_per_side_length = 1;
    cfg.grid.points_per_side_width = 1;
    let (_, _, r) = rasterise(&sc, &cfg, 10).expect("rasterise");
    let p = 10 * 3 + 1;
    assert!(r.history.get(p, 96, 66) && r.history.get(p, 96, 68));
    assert_eq!(r.history.count(p), 2);
}

/// Boxes partly outside the grid keep only their in-grid cells.
#[test]
fn clipped_at_the_grid_edge() {
    // 40 m left of the SDC: y·1.6 = 64 → col 0; a 3 m wide box spans cols −2..=2 → 0..=2.
    let a = track(5, 1, (0..91).map(|_| state(0.0, 40.0, 0.0, 3.0, 3.0, 0.0, 0.0)).collect());
    let sc = straight_scene(0.0, vec![a]);
    let (_, _, r) = rasterise(&sc, &small_cfg(), 10).expect("rasterise");
    let cols: std::collections::BTreeSet<usize> = (0..128)
        .flat_map(|row| (0..3).map(move |c| (row, c)))
        .filter(|&(row, c)| r.history.get(30, row, c))
        .map(|x| x.1)
        .collect();
    assert_eq!(cols, [0, 1, 2].into_iter().collect());
}

/// The straight-lane route: 0.1 m stations from 20 m behind to 100 m ahead along y = 0, speed
/// limit 25 mph, red stop at x = 30.
#[test]
fn straight_route_properties() {
    let sc = straight_scene(10.0, vec![]);
    let s = build_sample(&sc, &small_cfg(), 10).expect("sample");
    let r = &s.route;
    assert_eq!(r.len(), 1200);
    assert_eq!(r.ego_index, 200);
    for i in 0..r.len() {
        let want_x = (i as f32 - 200.0) * 0.1;
        assert!(
            (r.x[i] - want_x).abs() < 0.02
                && r.y[i].abs() < 1e-3
                && r.yaw[i].abs() < 1e-3
                && r.curvature[i].abs() < 1e-3,
            "station {i}: ({}, {})",
            r.x[i],
            r.y[i]
        );
        assert!((r.speed_limit[i] - 25.0 * 0.44704).abs() < 1e-4);
    }
    let red = r.red_light_s().expect("red light on the route");
    assert!((red - 30.0).abs() < 0.11, "red light at {red}");
    // Ego future: 10 m/s straight ahead, 50 steps.
    assert!((s.ego_future[0] - 1.0).abs() < 1e-4 && (s.ego_future[49 * 5] - 50.0).abs() < 1e-3);
    assert!((s.ego_future[3] - 10.0).abs() < 1e-4, "vx");
    // Agents: the SDC first, 1 s of history behind it.
    assert_eq!(s.agents.track[0], 0);
    assert!(
        (s.agents.states[0] + 10.0).abs() < 1e-4
            && (s.agents.states[10 * 5 + 2] - 10.0).abs() < 1e-4
    );
    assert_eq!(&s.agents.types[..4], &[1, 0, 0, 0]);
    // Route lanes: the lane ahead, every 1 m, speed limit feature, red signal feature (4).
    assert_eq!(s.lanes.valid[0], 1);
    assert!(
        s.lanes.points[0].abs() < 0.5
            && (s.lanes.points[17] - s.lanes.points[0] - 1.0).abs() < 1e-3
    );
    assert_eq!(s.lanes.points[13], 4.0);
}

/// Neighbours sorted by distance; agents outside the grid are left out.
#[test]
fn neighbours_sorted_by_distance() {
    let mk = |id: i32, x: f64, y: f64| {
        track(id, 1, (0..91).map(|_| state(x, y, 0.0, 4.0, 2.0, 0.0, 0.0)).collect())
    };
    let sc = straight_scene(
        0.0,
        vec![mk(1, 30.0, 0.0), mk(2, 0.0, -8.0), mk(3, 500.0, 0.0), mk(4, -12.0, 3.0)],
    );
    let s = build_sample(&sc, &small_cfg(), 10).expect("sample");
    assert_eq!(&s.agents.track[..5], &[0, 2, 4, 1, -1]);
}

#[test]
fn real_route_properties() {
    let Some(sc) = real_scenario() else { return };
    let s = build_sample(&sc, &FeatureConfig::opgp(), 10).expect("sample of the real scenario");
    let r = &s.route;
    assert_eq!(r.len(), 1200);
    let e = r.ego_index as usize;
    assert!(r.x[e].hypot(r.y[e]) < 1.5, "route passes the SDC: ({}, {})", r.x[e], r.y[e]);
    assert!(r.yaw[e].abs() < 0.2, "route heading at the SDC {}", r.yaw[e]);
    for i in 1..r.len() {
        let d = (r.x[i] - r.x[i - 1]).hypot(r.y[i] - r.y[i - 1]);
        assert!((d - 0.1).abs() < 0.01, "station spacing {d} at {i}");
    }
    // The SDC waits at a red light a few metres ahead.
    let red = r.red_light_s().expect("red light");
    assert!(red > 0.0 && red < 15.0, "red light at {red} m");
    assert!(r.speed_limit[e] > 0.0);
    assert!(
        s.history.count(10 * 3) > 0
            && s.lanes.valid[0] == 1
            && s.agents.track[0] == sc.sdc_track_index()
    );
}

/// Lanes are drawn as segments: the straight lane through the SDC (y = 0) covers column 64
/// from the top row to the bottom row without gaps; the red signal marks it in the stop plane.
#[test]
fn roadgraph_draws_segments() {
    use opgp::features::frame::EgoFrame;
    use opgp::features::roadgraph::render_roadgraph;
    let sc = straight_scene(0.0, vec![]);
    let cfg = small_cfg();
    let frame = EgoFrame::of_scenario(&sc, 10).expect("frame");
    let rg = render_roadgraph(&sc, &frame, &cfg.grid, 10);
    for row in 0..128 {
        assert!(rg.get(0, row, 64), "lane plane, row {row}");
        assert!(rg.get(6, row, 64), "red-signal plane, row {row}");
    }
    assert_eq!(rg.count(0), 128, "one cell wide");
    assert_eq!(rg.count(8), 0, "no green lanes");
}

/// A signalised junction whose through lane and left-turn lane start at the same stop line
/// (x = 0), as WOMD's junction lanes do. The SDC drives straight from x = −25 m through the
/// junction on lanes 1 → 2 → 4; lane 3 turns left. `through` and `left` are the two lanes'
/// signal states (WOMD codes: 1 arrow stop, 4 stop, 6 go), both with their stop point at the
/// shared start (0, 0).
fn junction(through: i32, left: i32) -> opgp::womd::Scenario {
    use opgp::womd::proto::{
        DynamicMapState, LaneCenter, MapFeature, MapPoint, TrafficSignalLaneState,
        map_feature::FeatureData,
    };
    let lane = |id: i64, pts: Vec<(f64, f64)>, entry: Vec<i64>, exit: Vec<i64>| MapFeature {
        id: Some(id),
        feature_data: Some(FeatureData::Lane(LaneCenter {
            speed_limit_mph: Some(25.0),
            r#type: Some(2),
            polyline: pts.into_iter().map(|(x, y)| MapPoint::new(x, y, 0.0)).collect(),
            entry_lanes: entry,
            exit_lanes: exit,
            ..Default::default()
        })),
    };
    let line = |x0: f64, x1: f64| {
        let n = ((x1 - x0) / 0.5).round() as usize;
        (0..=n).map(|i| (x0 + 0.5 * i as f64, 0.0)).collect::<Vec<_>>()
    };
    // Left turn: a quarter circle of radius 12 m from (0, 0), heading +x, turning left.
    let arc = (0..=40)
        .map(|i| {
            let th = std::f64::consts::FRAC_PI_2 * f64::from(i) / 40.0;
            (12.0 * th.sin(), 12.0 * (1.0 - th.cos()))
        })
        .collect();
    let signal = |lane: i64, state: i32| TrafficSignalLaneState {
        lane: Some(lane),
        state: Some(state),
        stop_point: Some(MapPoint::new(0.0, 0.0, 0.0)),
    };
    let mut sc = straight_scene(10.0, vec![]);
    for (t, st) in sc.tracks[0].states.iter_mut().enumerate() {
        st.center_x = Some(-25.0 + 10.0 * (t as f64 - 10.0) * 0.1);
    }
    sc.map_features = vec![
        lane(1, line(-150.0, 0.0), vec![], vec![2, 3]),
        lane(2, line(0.0, 30.0), vec![1], vec![4]),
        lane(3, arc, vec![1], vec![]),
        lane(4, line(30.0, 300.0), vec![2], vec![]),
    ];
    sc.dynamic_map_states = (0..91)
        .map(|_| DynamicMapState { lane_states: vec![signal(2, through), signal(3, left)] })
        .collect();
    sc
}

/// The red light is the signal of a lane the route follows (matched by lane id): a red left
/// arrow beside a green through light puts no red light on a straight route, while a red
/// through light stops it at the stop line, 25 m ahead.
#[test]
fn red_light_is_the_signal_of_a_route_lane() {
    let cfg = small_cfg();
    let green_through = build_sample(&junction(6, 1), &cfg, 10).expect("sample");
    assert_eq!(green_through.route.red_light_s(), None, "a red left arrow is not the route's");
    let red_through = build_sample(&junction(4, 6), &cfg, 10).expect("sample");
    let red = red_through.route.red_light_s().expect("the through light is red");
    assert!((red - 25.0).abs() < 0.11, "red light at {red} m");
}

/// Future boxes: every other agent's logged pose at each of the 50 future steps, in the ego
/// frame, quantised to 1/64 m; invalid steps are invalid; the SDC is not among them.
#[test]
fn future_boxes_follow_the_log() {
    // A car 20 m ahead at 5 m/s along +x, invisible for the first 3 future steps.
    let states = (0..91)
        .map(|t| {
            if (11..14).contains(&t) {
                missing()
            } else {
                state(20.0 + 5.0 * (t as f64 - 10.0) * 0.1, 0.3, 0.1, 4.0, 1.9, 5.0, 0.0)
            }
        })
        .collect();
    let sc = straight_scene(10.0, vec![track(7, 1, states)]);
    let s = build_sample(&sc, &small_cfg(), 10).expect("sample");
    let b = &s.future_boxes;
    assert_eq!((b.len(), b.steps), (1, 50));
    assert_eq!((b.size[0], b.class[0]), ([4.0, 1.9], 0));
    for k in 0..50 {
        let want_x = 20.0 + 5.0 * (k + 1) as f32 * 0.1;
        match b.at(0, k) {
            None => assert!(k < 3, "step {k} should be valid"),
            Some(p) => {
                assert!(k >= 3, "step {k} should be invalid");
                assert!((p[0] - want_x).abs() <= 1.0 / 128.0 + 1e-4, "x {} vs {want_x}", p[0]);
                assert!((p[1] - 0.3).abs() <= 1.0 / 128.0 && (p[2] - 0.1).abs() < 1e-4);
                assert_eq!(p[0] * 64.0, (p[0] * 64.0).round(), "quantised to 1/64 m");
            }
        }
    }
}
