//! Scenario validation (`features::validation`): clean scenes pass untouched; every violation
//! is the documented skip or the documented, counted repair; route building stays bounded on
//! a far lane vertex; cached records that do not fit the config are typed errors; `eval` and
//! `preprocess` report the same skips and repairs.

use crate::common::scenes as support;

use opgp::cache::{CacheError, CacheReader, FailuresFile, ShardWriter, build_shard, failures_path};
use opgp::eval::{ConstantVelocity, EvalInput, EvalOptions, EvalReport, evaluate};
use opgp::features::{
    FeatureConfig, FeatureError, Repair, Sample, build_sample, sample_at, scenario_samples,
    validate,
};
use opgp::refine::{Refiner, RefinerConfig};
use opgp::synth::{SynthConfig, generate};
use opgp::womd::Scenario;
use opgp::womd::proto::{MapFeature, MapPoint, map_feature::FeatureData};
use opgp::womd::tfrecord::RecordWriter;
use support::*;

/// The straight scene with three agents around the SDC (tracks 1..=3).
fn scene() -> Scenario {
    let mk = |id: i32, x: f64, y: f64, t: i32| {
        track(
            id,
            t,
            (0..91).map(|s| state(x + 0.3 * s as f64, y, 0.0, 4.0, 2.0, 3.0, 0.0)).collect(),
        )
    };
    straight_scene(8.0, vec![mk(1, 12.0, 3.5, 1), mk(2, -6.0, -3.0, 2), mk(3, 20.0, 6.0, 3)])
}

fn cfg() -> FeatureConfig {
    FeatureConfig::opgp()
}

/// The lane polyline of the straight scene.
fn lane_points(sc: &mut Scenario) -> &mut Vec<MapPoint> {
    match &mut sc.map_features[0].feature_data {
        Some(FeatureData::Lane(l)) => &mut l.polyline,
        _ => panic!("the straight scene's first map feature is its lane"),
    }
}

fn skip_reason(sc: &Scenario) -> &'static str {
    match validate(sc, &cfg()) {
        Ok(v) => panic!("expected a skip, got repairs {:?}", v.repairs()),
        Err(e) => e.reason(),
    }
}

#[test]
fn clean_scenes_pass_without_a_copy_or_a_repair() {
    let mut scenes = vec![scene()];
    scenes.extend((0..6).map(|i| generate(&SynthConfig::default(), 1001, i)));
    if let Some(real) = real_scenario() {
        scenes.push(real);
    }
    for sc in &scenes {
        let v = validate(sc, &cfg()).unwrap_or_else(|e| panic!("{}: {e}", sc.scenario_id()));
        assert!(v.repairs().is_empty(), "{}: {:?}", sc.scenario_id(), v.repairs());
        assert!(std::ptr::eq(v.scenario(), sc), "a clean scenario is borrowed, not copied");
    }
}

#[test]
fn every_skip_is_the_documented_reason() {
    type Edit = fn(&mut Scenario);
    let cases: [(&str, Edit, &str); 13] = [
        ("5 Hz", |s| s.timestamps_seconds.iter_mut().for_each(|t| *t *= 2.0), "bad_timestamps"),
        ("no timestamps", |s| s.timestamps_seconds.clear(), "bad_timestamps"),
        ("a NaN timestamp", |s| s.timestamps_seconds[40] = f64::NAN, "bad_timestamps"),
        // 0.1 + 0.0015 s: outside the 0.001 s tolerance.
        (
            "one slow step",
            |s| s.timestamps_seconds[50..].iter_mut().for_each(|t| *t += 0.0015),
            "bad_timestamps",
        ),
        ("SDC invalid now", |s| s.tracks[0].states[10].valid = Some(false), "sdc_invalid"),
        (
            "SDC heading NaN now",
            |s| s.tracks[0].states[10].heading = Some(f32::NAN),
            "sdc_bad_state",
        ),
        ("SDC at 1000 m/s", |s| s.tracks[0].states[10].velocity_x = Some(1000.0), "sdc_bad_state"),
        (
            "zero-size SDC",
            |s| {
                s.tracks[0].states[10].length = Some(0.0);
                s.tracks[0].states[10].width = Some(0.0);
            },
            "sdc_bad_size",
        ),
        ("30 m SDC", |s| s.tracks[0].states[10].length = Some(30.0), "sdc_bad_size"),
        (
            "shifted by 1e7 m",
            |s| {
                for t in &mut s.tracks {
                    for st in &mut t.states {
                        st.center_x = Some(st.center_x() + 1e7);
                    }
                }
            },
            "coordinates_out_of_range",
        ),
        ("SDC index out of range", |s| s.sdc_track_index = Some(99), "no_sdc"),
        (
            "11 steps",
            |s| {
                s.tracks.iter_mut().for_each(|t| t.states.truncate(11));
                s.timestamps_seconds.truncate(11);
            },
            "short_scenario",
        ),
        (
            "a ragged track",
            |s| {
                s.tracks[2].states.pop();
            },
            "ragged_tracks",
        ),
    ];
    for (what, edit, want) in cases {
        let mut sc = scene();
        edit(&mut sc);
        assert_eq!(skip_reason(&sc), want, "{what}");
        // The same reason reaches every pipeline: a whole-scenario skip.
        assert_eq!(scenario_samples(&sc, &cfg()).map(|_| ()).map_err(|e| e.reason()), Err(want));
    }
    // Within the tolerance: real WOMD steps are 0.09995-0.10003 s.
    let mut sc = scene();
    sc.timestamps_seconds[50..].iter_mut().for_each(|t| *t += 0.0003);
    assert!(validate(&sc, &cfg()).is_ok());
}

#[test]
fn every_repair_is_counted_and_does_what_it_says() {
    let clean = build_sample(&scene(), &cfg(), 10).expect("clean sample");
    assert_eq!(&clean.agents.track[..5], &[0, 2, 1, 3, -1], "the SDC, then by distance");
    let repaired = |sc: &Scenario, r: Repair, n: u64| -> Sample {
        let v = validate(sc, &cfg()).expect("repaired, not skipped");
        assert_eq!(v.repairs().get(r), n, "{r:?}: {:?}", v.repairs());
        assert_eq!(v.repairs().total(), n, "only {r:?}: {:?}", v.repairs());
        let s = sample_at(&v, &cfg(), 10).expect("sample of the repaired scene");
        s.check_shapes(&cfg()).expect("repaired sample fits the config and is finite");
        s
    };

    // Agent 2 with a NaN position at one history step: dropped whole, the rest unchanged.
    let mut sc = scene();
    sc.tracks[2].states[5].center_x = Some(f64::NAN);
    let s = repaired(&sc, Repair::AgentNonFinite, 1);
    assert!(!s.agents.track.contains(&2), "{:?}", &s.agents.track[..4]);
    assert!(s.agents.track.contains(&1) && s.agents.track.contains(&3));

    // Negative and oversized boxes.
    let mut sc = scene();
    sc.tracks[1].states[30].length = Some(-4.0);
    sc.tracks[3].states[0].width = Some(60.0);
    let s = repaired(&sc, Repair::AgentBadSize, 2);
    assert_eq!(&s.agents.track[..2], &[0, 2]);

    // An agent 20 km away at one step, one at 300 m/s.
    let mut sc = scene();
    sc.tracks[1].states[80].center_y = Some(20_000.0);
    sc.tracks[2].states[3].velocity_y = Some(300.0);
    repaired(&sc, Repair::AgentOutOfRange, 2);

    // Duplicated tracks are dropped: the sample is exactly the clean one.
    let mut sc = scene();
    let copies = [sc.tracks[1].clone(), sc.tracks[3].clone(), sc.tracks[1].clone()];
    sc.tracks.extend(copies);
    assert_eq!(repaired(&sc, Repair::DuplicateTrack, 3), clean);

    // A NaN SDC state in the future: that state only is dropped (its target step invalid).
    let mut sc = scene();
    sc.tracks[0].states[30].heading = Some(f32::INFINITY);
    let s = repaired(&sc, Repair::SdcStateDropped, 1);
    assert_eq!(s.ego_future_valid[19], 0, "step 30 = future step 20");
    assert_eq!(s.ego_future_valid.iter().filter(|&&v| v == 0).count(), 1);

    // Lane vertices at NaN, +inf and 1e30 m: removed, the route is still built along y = 0.
    let mut sc = scene();
    let pts = lane_points(&mut sc);
    let n = pts.len();
    pts[210].x = Some(f64::NAN);
    pts[230].y = Some(f64::INFINITY);
    pts[250].x = Some(1e30);
    let v = validate(&sc, &cfg()).expect("repaired");
    assert_eq!(v.repairs().get(Repair::MapPointNonFinite), 2);
    assert_eq!(v.repairs().get(Repair::MapPointOutOfRange), 1);
    assert_eq!(lane_points(&mut v.scenario().clone()).len(), n - 3);
    let s = sample_at(&v, &cfg(), 10).expect("route despite the bad vertices");
    assert!(s.route.y.iter().all(|y| y.abs() < 0.05), "route along the lane");

    // A NaN speed limit is cleared (0 = none), a NaN stop point removed.
    let mut sc = scene();
    if let Some(FeatureData::Lane(l)) = &mut sc.map_features[0].feature_data {
        l.speed_limit_mph = Some(f64::NAN);
    }
    let s = repaired(&sc, Repair::SpeedLimitCleared, 1);
    assert!(s.route.speed_limit.iter().all(|&v| v == 0.0));
    let mut sc = scene();
    for d in &mut sc.dynamic_map_states {
        d.lane_states[0].stop_point = Some(MapPoint::new(f64::NAN, 0.0, 0.0));
    }
    let s = repaired(&sc, Repair::MapPointNonFinite, 91);
    assert_eq!(s.route.red_light_station, None, "no stop point, no red-light station");
    assert_eq!(clean.route.red_light_s().map(|v| v.round()), Some(30.0));
}

/// A lane vertex far out (within the distance bound, or with the bound lifted) makes a long
/// route spline: the station search, which walks it every 0.1 m, is refused past
/// `max_length_m` instead of running for hours (1e9 m / 0.1 m = 1e10 evaluations).
#[test]
fn a_far_lane_vertex_cannot_make_route_building_run_long() {
    let far_exit = |x: f64| {
        let mut sc = scene();
        if let Some(FeatureData::Lane(l)) = &mut sc.map_features[0].feature_data {
            l.exit_lanes = vec![7];
        }
        // The lane ahead ends at x = 300; its exit runs out to x.
        sc.map_features.push(MapFeature {
            id: Some(7),
            feature_data: Some(FeatureData::Lane(opgp::womd::proto::LaneCenter {
                polyline: vec![MapPoint::new(300.0, 0.0, 0.0), MapPoint::new(x, 0.0, 0.0)],
                ..Default::default()
            })),
        });
        sc
    };
    let mut c = cfg();
    c.route.extension_stride = 1; // every exit vertex becomes a route control point
    let sample = |sc: &Scenario, c: &FeatureConfig| build_sample(sc, c, 10);
    assert!(sample(&far_exit(400.0), &c).is_ok(), "a normal exit lane");
    match sample(&far_exit(9_000.0), &c) {
        Err(FeatureError::NoRoute(m)) => assert!(m.contains("max_length_m"), "{m}"),
        other => panic!("expected no_route, got {:?}", other.map(|_| ())),
    }
    c.validation.max_distance_m = 1e12;
    assert!(matches!(sample(&far_exit(1e9), &c), Err(FeatureError::NoRoute(_))));
    // With the default bound the 1e9 m vertex is a removed map point instead.
    let far = far_exit(1e9);
    let v = validate(&far, &cfg()).expect("repaired");
    assert_eq!(v.repairs().get(Repair::MapPointOutOfRange), 1);
}

#[test]
fn a_crc_valid_record_that_does_not_fit_the_config_is_a_typed_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let good = build_sample(&scene(), &cfg(), 10).expect("sample");
    let mut short = good.clone();
    short.agents.states.pop();
    let mut nan = good.clone();
    nan.lanes.points[5] = f32::NAN;
    let mut small = FeatureConfig::opgp();
    small.grid.height = 64;
    small.grid.sdc_row = 48;
    let other_grid = build_sample(&scene(), &small, 10).expect("64-row sample");
    let mut bad_flow = good.clone();
    bad_flow.flow.cells.push(u32::MAX);
    bad_flow.flow.dxdy.push([1, 1]);
    let path = dir.path().join("s.opgc");
    let mut w = ShardWriter::create(&path, &cfg()).expect("shard");
    for s in [&good, &short, &nan, &other_grid, &bad_flow] {
        w.push(s).expect("push");
    }
    w.finish().expect("finish");
    let r = CacheReader::open(&path, &cfg()).expect("open");
    assert_eq!(r.get(0).expect("the good record"), good);
    let wants =
        ["agents.states", "lanes.points[5] is NaN", "history: 33 planes of 64 x 128", "flow:"];
    for (i, want) in (1..5).zip(wants) {
        match r.get(i) {
            Err(CacheError::BadRecord { record, reason, .. }) => {
                assert_eq!(record, i);
                assert!(reason.contains(want), "record {i}: {reason}");
            }
            other => panic!("record {i}: expected BadRecord, got {:?}", other.map(|_| ())),
        }
    }
    // Evaluation counts them as skips and goes on.
    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let input = EvalInput::Cache { path: dir.path().to_path_buf(), features: cfg() };
    let out = evaluate(&input, &ConstantVelocity, &refiner, &EvalOptions::default()).expect("eval");
    assert_eq!(out.partial.accumulator.scenes, 1);
    assert_eq!(out.partial.accumulator.skipped.get("bad_record"), Some(&4));
}

/// Three scenes (clean, 2 duplicated tracks + a NaN agent, 5 Hz): `eval` from TFRecords and
/// `eval` from the cache `preprocess` builds report the same skips and repairs.
#[test]
fn eval_and_preprocess_report_the_same_skips_and_repairs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut repaired = scene();
    repaired.scenario_id = Some("repaired".into());
    let copies = [repaired.tracks[1].clone(), repaired.tracks[2].clone()];
    repaired.tracks.extend(copies);
    repaired.tracks[3].states[12].velocity_x = Some(f32::NAN);
    let mut five_hz = scene();
    five_hz.scenario_id = Some("five_hz".into());
    five_hz.timestamps_seconds.iter_mut().for_each(|t| *t *= 2.0);
    let file = dir.path().join("h.tfrecord");
    let mut w = RecordWriter::new(std::fs::File::create(&file).expect("create"));
    for s in [&scene(), &repaired, &five_hz] {
        w.write_scenario(s).expect("write");
    }
    w.finish().expect("finish");

    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let opts = EvalOptions::default();
    let from_tf = evaluate(
        &EvalInput::TfRecord { files: vec![file.clone()], features: cfg() },
        &ConstantVelocity,
        &refiner,
        &opts,
    )
    .expect("eval from TFRecords");
    let acc = &from_tf.partial.accumulator;
    assert_eq!(acc.scenes, 2);
    assert_eq!(acc.skipped, [("bad_timestamps".to_string(), 1)].into_iter().collect());
    let want_repairs = [("agent_non_finite".to_string(), 1), ("duplicate_track".to_string(), 2)];
    assert_eq!(acc.repaired, want_repairs.clone().into_iter().collect());
    let json: serde_json::Value = serde_json::from_str(
        &EvalReport::new(acc, &from_tf.partial.device, &from_tf.partial.stage1).to_json(),
    )
    .expect("report JSON");
    assert_eq!(json["repaired"]["duplicate_track"], 2);
    assert_eq!(json["skipped"]["bad_timestamps"], 1);

    let cache = dir.path().join("cache");
    std::fs::create_dir_all(&cache).expect("cache dir");
    let shard = cache.join("h.tfrecord.opgc");
    let report =
        build_shard(&file, &shard, &cfg(), Default::default(), |_| {}).expect("preprocess");
    assert_eq!(report.samples, 2);
    let f = FailuresFile::read(&failures_path(&shard)).expect("read").expect("failures file");
    assert_eq!(f.skipped.len(), 1);
    assert_eq!(
        (f.skipped[0].scenario_id.as_str(), f.skipped[0].reason.as_str()),
        ("five_hz", "bad_timestamps")
    );
    assert!(f.repaired.iter().all(|r| r.scenario_id == "repaired"));
    let from_cache = evaluate(
        &EvalInput::Cache { path: cache.clone(), features: cfg() },
        &ConstantVelocity,
        &refiner,
        &opts,
    )
    .expect("eval from the cache");
    let c = &from_cache.partial.accumulator;
    assert_eq!((c.scenes, &c.skipped, &c.repaired), (acc.scenes, &acc.skipped, &acc.repaired));
    assert_eq!(c.opgp, acc.opgp, "same samples, same Table I");
}
