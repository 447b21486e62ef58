//! Property test: mutated scenarios (values set to NaN, ±inf, ±1e30, negative, zero or 1e7 m
//! away; fields removed; tracks duplicated, removed or cut; steps cut; timestamps off 10 Hz;
//! bad SDC and current indices; map points, polylines, speed limits and stop points broken)
//! go through the whole evaluation: validation → features → stage 1 → stage 2 → metrics.
//!
//! For every scene: `evaluate` succeeds (a bad scene is never a run error, never a panic);
//! it is evaluated or skipped with a known reason, once per anchor step; every repair has a
//! known reason; every sample stage 1 sees fits the config and holds only finite values. A
//! watchdog aborts the process if one scene runs past [`HANG_S`] (a hang guard, not a timing
//! measurement: a scene takes milliseconds). `OPGP_HOSTILE_CASES` scales the 2,000 cases.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::common::scenes as support;

use opgp::eval::{ConstantVelocity, EvalError, EvalInput, EvalOptions, Stage1, Stage1Output};
use opgp::features::{FeatureConfig, Repair, Sample, anchor_steps};
use opgp::refine::{Refiner, RefinerConfig};
use opgp::synth::{SynthConfig, generate};
use opgp::womd::Scenario;
use opgp::womd::proto::{MapPoint, map_feature::FeatureData};
use opgp::womd::tfrecord::RecordWriter;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

/// A scene still running after this many seconds is a hang.
const HANG_S: u64 = 120;

/// Every reason a scene may be skipped for (`FeatureError::reason`, stage 2's `no_route`).
const SKIP_REASONS: [&str; 10] = [
    "no_sdc",
    "short_scenario",
    "sdc_invalid",
    "ragged_tracks",
    "no_route",
    "bad_timestamps",
    "sdc_bad_state",
    "sdc_bad_size",
    "coordinates_out_of_range",
    "bad_config",
];

#[derive(Clone, Copy, Debug)]
enum Value {
    Nan,
    Inf,
    NegInf,
    Huge,
    NegHuge,
    Negative,
    Zero,
    Far,
    Removed,
}

impl Value {
    /// The new value of a field that was `old` (`None`: the field removed).
    fn f64(self, old: f64) -> Option<f64> {
        Some(match self {
            Self::Nan => f64::NAN,
            Self::Inf => f64::INFINITY,
            Self::NegInf => f64::NEG_INFINITY,
            Self::Huge => 1e30,
            Self::NegHuge => -1e30,
            Self::Negative => -4.0,
            Self::Zero => 0.0,
            Self::Far => old + 1e7,
            Self::Removed => return None,
        })
    }

    fn f32(self, old: f32) -> Option<f32> {
        self.f64(f64::from(old)).map(|v| v as f32)
    }
}

fn value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Nan),
        Just(Value::Inf),
        Just(Value::NegInf),
        Just(Value::Huge),
        Just(Value::NegHuge),
        Just(Value::Negative),
        Just(Value::Zero),
        Just(Value::Far),
        Just(Value::Removed),
    ]
}

#[derive(Clone, Debug)]
enum Mutation {
    /// Field `field` (0-7: x, y, heading, vx, vy, length, width, valid) of a track at one step
    /// (or every step): `who` 0 the SDC, 1 an agent near it now (those the features see),
    /// 2 any track.
    State {
        who: u8,
        track: usize,
        step: Option<usize>,
        field: u8,
        value: Value,
    },
    Duplicate {
        track: usize,
        copies: usize,
    },
    RemoveTrack(usize),
    /// Every track and the timestamps cut to `n` steps.
    CutSteps(usize),
    /// One track cut (ragged).
    CutTrack {
        track: usize,
        n: usize,
    },
    /// Timestamps: 0 scale ×2 (5 Hz), 1 one NaN, 2 removed, 3 one step late by `by` s.
    Timestamps {
        kind: u8,
        at: usize,
        by: f64,
    },
    SdcIndex(Option<i32>),
    CurrentIndex(Option<i32>),
    MapPoint {
        feature: usize,
        point: usize,
        y: bool,
        value: Value,
    },
    ClearPolyline(usize),
    ClearMap,
    SpeedLimit {
        feature: usize,
        value: Value,
    },
    StopPoint {
        step: usize,
        value: Value,
    },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let idx = any::<usize>();
    prop_oneof![
        14 => (0u8..3, idx, prop::option::of(idx), 0u8..8, value()).prop_map(
            |(who, track, step, field, value)| Mutation::State { who, track, step, field, value }
        ),
        1 => (idx, 1usize..40).prop_map(|(track, copies)| Mutation::Duplicate { track, copies }),
        1 => idx.prop_map(Mutation::RemoveTrack),
        1 => (0usize..100).prop_map(Mutation::CutSteps),
        1 => (idx, 0usize..100).prop_map(|(track, n)| Mutation::CutTrack { track, n }),
        1 => (0u8..4, idx, prop_oneof![Just(0.0005), Just(0.002), Just(-0.1), Just(1e9)])
            .prop_map(|(kind, at, by)| Mutation::Timestamps { kind, at, by }),
        1 => prop::option::of(-2i32..300).prop_map(Mutation::SdcIndex),
        1 => prop::option::of(-5i32..120).prop_map(Mutation::CurrentIndex),
        4 => (idx, idx, any::<bool>(), value())
            .prop_map(|(feature, point, y, value)| Mutation::MapPoint { feature, point, y, value }),
        1 => idx.prop_map(Mutation::ClearPolyline),
        1 => Just(Mutation::ClearMap),
        1 => (idx, value()).prop_map(|(feature, value)| Mutation::SpeedLimit { feature, value }),
        1 => (idx, value()).prop_map(|(step, value)| Mutation::StopPoint { step, value }),
    ]
}

fn apply(sc: &mut Scenario, m: &Mutation) {
    let n_tracks = sc.tracks.len();
    match *m {
        Mutation::State { who, track, step, field, value } => {
            if n_tracks == 0 {
                return;
            }
            let sdc =
                sc.sdc_track_index.and_then(|i| usize::try_from(i).ok()).filter(|&i| i < n_tracks);
            let cur = sc.current_time_index().max(0) as usize;
            let now = |t: usize| {
                sc.tracks[t]
                    .states
                    .get(cur)
                    .filter(|s| s.valid())
                    .map(|s| (s.center_x(), s.center_y()))
            };
            let near: Vec<usize> = match sdc.and_then(now) {
                Some((x, y)) => (0..n_tracks)
                    .filter(|&t| {
                        Some(t) != sdc && now(t).is_some_and(|p| (p.0 - x).hypot(p.1 - y) < 40.0)
                    })
                    .collect(),
                None => Vec::new(),
            };
            let t = match (who, sdc) {
                (0, Some(i)) => i,
                (1, _) if !near.is_empty() => near[track % near.len()],
                _ => track % n_tracks,
            };
            let states = &mut sc.tracks[t].states;
            if states.is_empty() {
                return;
            }
            // One step: mostly around the current one, where features look.
            let steps: Vec<usize> = match step {
                Some(s) => {
                    vec![if s % 2 == 0 { (s % 21).min(states.len() - 1) } else { s % states.len() }]
                }
                None => (0..states.len()).collect(),
            };
            for i in steps {
                let s = &mut states[i];
                match field {
                    0 => s.center_x = value.f64(s.center_x()),
                    1 => s.center_y = value.f64(s.center_y()),
                    2 => s.heading = value.f32(s.heading()),
                    3 => s.velocity_x = value.f32(s.velocity_x()),
                    4 => s.velocity_y = value.f32(s.velocity_y()),
                    5 => s.length = value.f32(s.length()),
                    6 => s.width = value.f32(s.width()),
                    _ => {
                        s.valid =
                            if matches!(value, Value::Removed) { None } else { Some(!s.valid()) }
                    }
                }
            }
        }
        Mutation::Duplicate { track, copies } => {
            if n_tracks > 0 {
                let t = sc.tracks[track % n_tracks].clone();
                sc.tracks.extend(std::iter::repeat_n(t, copies));
            }
        }
        Mutation::RemoveTrack(t) => {
            if n_tracks > 0 {
                sc.tracks.remove(t % n_tracks);
            }
        }
        Mutation::CutSteps(n) => {
            sc.tracks.iter_mut().for_each(|t| t.states.truncate(n));
            sc.timestamps_seconds.truncate(n);
        }
        Mutation::CutTrack { track, n } => {
            if n_tracks > 0 {
                sc.tracks[track % n_tracks].states.truncate(n);
            }
        }
        Mutation::Timestamps { kind, at, by } => {
            let ts = &mut sc.timestamps_seconds;
            let n = ts.len();
            match kind {
                0 => ts.iter_mut().for_each(|t| *t *= 2.0),
                1 if n > 0 => ts[at % n] = f64::NAN,
                2 => ts.clear(),
                _ if n > 0 => ts[at % n..].iter_mut().for_each(|t| *t += by),
                _ => {}
            }
        }
        Mutation::SdcIndex(i) => sc.sdc_track_index = i,
        Mutation::CurrentIndex(i) => sc.current_time_index = i,
        Mutation::MapPoint { feature, point, y, value } => {
            let n = sc.map_features.len();
            if n == 0 {
                return;
            }
            if let Some(pts) =
                sc.map_features[feature % n].feature_data.as_mut().and_then(FeatureData::points_mut)
                && !pts.is_empty()
            {
                let k = point % pts.len();
                let p = &mut pts[k];
                if y {
                    p.y = value.f64(p.y());
                } else {
                    p.x = value.f64(p.x());
                }
            }
        }
        Mutation::ClearPolyline(f) => {
            let n = sc.map_features.len();
            if n > 0
                && let Some(pts) =
                    sc.map_features[f % n].feature_data.as_mut().and_then(FeatureData::points_mut)
            {
                pts.clear();
            }
        }
        Mutation::ClearMap => sc.map_features.clear(),
        Mutation::SpeedLimit { feature, value } => {
            let lanes: Vec<usize> = (0..sc.map_features.len())
                .filter(|&i| matches!(sc.map_features[i].feature_data, Some(FeatureData::Lane(_))))
                .collect();
            if lanes.is_empty() {
                return;
            }
            if let Some(FeatureData::Lane(l)) =
                &mut sc.map_features[lanes[feature % lanes.len()]].feature_data
            {
                l.speed_limit_mph = value.f64(l.speed_limit_mph());
            }
        }
        Mutation::StopPoint { step, value } => {
            let n = sc.dynamic_map_states.len();
            if n == 0 {
                return;
            }
            for ls in &mut sc.dynamic_map_states[step % n].lane_states {
                let p = ls.stop_point.get_or_insert_with(|| MapPoint::new(0.0, 0.0, 0.0));
                p.x = value.f64(p.x());
            }
        }
    }
}

/// Stage 1 = the constant-velocity baseline, after checking every sample it is given.
struct Checked<'a> {
    cfg: &'a FeatureConfig,
    bad: &'a Mutex<Vec<String>>,
}

impl Stage1 for Checked<'_> {
    fn name(&self) -> String {
        "checked-cv".into()
    }

    fn predict(&self, samples: &[Sample]) -> Result<Stage1Output, EvalError> {
        for s in samples {
            if let Err(e) = s.check_shapes(self.cfg) {
                self.bad.lock().unwrap_or_else(|e| e.into_inner()).push(e);
            }
        }
        ConstantVelocity.predict(samples)
    }
}

/// Bases: hand-made, synthetic (several families) and, where present, the real scenario.
fn bases() -> Vec<Scenario> {
    let mk = |id: i32, x: f64, y: f64, t: i32| {
        support::track(
            id,
            t,
            (0..91)
                .map(|s| support::state(x + 0.3 * s as f64, y, 0.0, 4.0, 2.0, 3.0, 0.0))
                .collect(),
        )
    };
    let mut v = vec![support::straight_scene(
        8.0,
        vec![mk(1, 12.0, 3.5, 1), mk(2, -6.0, -3.0, 2), mk(3, 20.0, 6.0, 3)],
    )];
    v.extend((0..5).map(|i| generate(&SynthConfig::default(), 1001, i)));
    v.extend(support::real_scenario());
    v
}

#[test]
fn mutated_scenes_are_evaluated_or_skipped_with_a_reason() {
    let cases: u32 =
        std::env::var("OPGP_HOSTILE_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(2000);
    let cfg = FeatureConfig::opgp();
    let bases = bases();
    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("m.tfrecord");
    let repair_reasons: Vec<&str> = Repair::ALL.iter().map(|r| r.reason()).collect();

    // Watchdog: the start of the running case (ms since `t0`, 0 = none) and its description.
    let t0 = Instant::now();
    let running = AtomicU64::new(0);
    let current = Mutex::new(String::new());
    let done = AtomicU64::new(0);
    let tally = Mutex::new((0u64, 0u64, 0u64)); // evaluated, skipped, repaired scenes
    let reasons = Mutex::new(std::collections::BTreeMap::<String, u64>::new());
    std::thread::scope(|scope| {
        scope.spawn(|| {
            while done.load(Ordering::Relaxed) == 0 {
                std::thread::sleep(Duration::from_millis(200));
                let start = running.load(Ordering::Relaxed);
                let now = t0.elapsed().as_millis() as u64 + 1;
                if start > 0 && now.saturating_sub(start) > HANG_S * 1000 {
                    eprintln!(
                        "scene still running after {HANG_S} s: {}",
                        current.lock().unwrap_or_else(|e| e.into_inner())
                    );
                    std::process::abort();
                }
            }
        });
        let config = Config { cases, failure_persistence: None, ..Config::default() };
        let mut runner =
            TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[11; 32]));
        let strategy = (0..bases.len(), prop::collection::vec(mutation(), 1..5));
        let result = runner.run(&strategy, |(base, muts)| {
            let mut sc = bases[base].clone();
            for m in &muts {
                apply(&mut sc, m);
            }
            *current.lock().unwrap_or_else(|e| e.into_inner()) =
                format!("base {base}, mutations {muts:?}");
            running.store(t0.elapsed().as_millis() as u64 + 1, Ordering::Relaxed);
            let mut w = RecordWriter::new(std::fs::File::create(&file).expect("create"));
            w.write_scenario(&sc).expect("write");
            w.finish().expect("finish");
            let bad = Mutex::new(Vec::new());
            let stage1 = Checked { cfg: &cfg, bad: &bad };
            let input = EvalInput::TfRecord { files: vec![file.clone()], features: cfg.clone() };
            let out = opgp::eval::evaluate(&input, &stage1, &refiner, &EvalOptions::default());
            running.store(0, Ordering::Relaxed);
            let out = match out {
                Ok(o) => o,
                Err(e) => return Err(TestCaseError::fail(format!("evaluate failed: {e}"))),
            };
            let acc = &out.partial.accumulator;
            let bad = bad.into_inner().unwrap_or_else(|e| e.into_inner());
            prop_assert!(bad.is_empty(), "stage 1 got samples that do not fit: {:?}", bad);
            let skipped: u64 = acc.skipped.values().sum();
            prop_assert_eq!(
                acc.scenes + skipped,
                anchor_steps(&sc, &cfg).len() as u64,
                "evaluated {} + skipped {:?}",
                acc.scenes,
                &acc.skipped
            );
            for reason in acc.skipped.keys() {
                prop_assert!(SKIP_REASONS.contains(&reason.as_str()), "skip reason {}", reason);
            }
            for reason in acc.repaired.keys() {
                prop_assert!(repair_reasons.contains(&reason.as_str()), "repair reason {}", reason);
            }
            let mut t = tally.lock().unwrap_or_else(|e| e.into_inner());
            t.0 += acc.scenes;
            t.1 += skipped;
            t.2 += u64::from(!acc.repaired.is_empty());
            let mut r = reasons.lock().unwrap_or_else(|e| e.into_inner());
            for (k, v) in acc.skipped.iter().chain(&acc.repaired) {
                *r.entry(k.clone()).or_default() += v;
            }
            Ok(())
        });
        done.store(1, Ordering::Relaxed);
        result.expect("every mutated scene is evaluated or skipped with a reason");
    });
    let (evaluated, skipped, repaired) = *tally.lock().unwrap_or_else(|e| e.into_inner());
    eprintln!(
        "{cases} mutated scenes: {evaluated} evaluated ({repaired} scenes with repairs), {skipped} skipped; skips and repairs by reason {:?}",
        reasons.lock().unwrap_or_else(|e| e.into_inner())
    );
    // The mutations must reach all three outcomes, or they test nothing.
    let tenth = u64::from(cases) / 10;
    assert!(
        evaluated > tenth && skipped > tenth && repaired > tenth,
        "{evaluated} / {skipped} / {repaired}"
    );
}
