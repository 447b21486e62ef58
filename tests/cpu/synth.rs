//! `opgp synth`: plausibility of 200 generated scenes (the figures), determinism,
//! read-back through our TFRecord reader and `ScenarioSummary`, and the WOMD structure the
//! rest of the pipeline relies on (SDC route in the lane graph, signals with stop points,
//! 0.5 m lane sampling, families).

use std::collections::{HashMap, HashSet};
use std::path::Path;

use glam::DVec2;
use opgp::synth::{
    Family, SynthConfig, check::Figures, family_of, generate, scenario_id, shard_name, write_shards,
};
use opgp::womd::ScenarioSummary;
use opgp::womd::proto::{
    Scenario, map_feature::FeatureData, track::ObjectType, traffic_signal_lane_state::State,
};
use opgp::womd::tfrecord::{ReaderOptions, RecordReader, ScenarioStream};
use prost::Message;

const N: u64 = 200;
const SEED: u64 = 2026;

fn read_dir_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .expect("dir")
        .map(|e| {
            let e = e.expect("entry");
            (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).expect("read"))
        })
        .collect();
    v.sort();
    v
}

/// The 200 scenes of the plausibility test, written to one shard and read back with our reader.
fn scenes() -> &'static [(Family, Scenario)] {
    static CELL: std::sync::OnceLock<Vec<(Family, Scenario)>> = std::sync::OnceLock::new();
    CELL.get_or_init(|| {
        let cfg = SynthConfig::default();
        let dir = tempfile::tempdir().expect("tempdir");
        let paths = write_shards(&cfg, dir.path(), N, SEED, 1, &|_| {}).expect("write");
        let mut reader = RecordReader::open(&paths[0], ReaderOptions::default()).expect("open");
        let mut out = Vec::new();
        while let Some(r) = reader.next_scenario() {
            let (_, s) = r.expect("record decodes");
            out.push((cfg.family_for(out.len() as u64), s));
        }
        out
    })
}

#[test]
fn plausibility_over_200_scenes() {
    let all = scenes();
    assert_eq!(all.len() as u64, N);
    let mut fig = Figures::default();
    let mut per_family: HashMap<Family, Figures> = HashMap::new();
    for (f, s) in all {
        fig.add(s, Some(*f));
        per_family.entry(*f).or_default().add(s, Some(*f));
    }
    println!("{}", fig.to_text());
    assert_eq!(fig.any_overlaps, 0, "boxes of valid agents overlap");
    assert_eq!(fig.vehicle_overlaps, 0);
    assert_eq!(fig.speed_violations, 0, "worst speed ratio {}", fig.worst_speed_ratio);
    assert!(fig.worst_speed_ratio <= 1.1);
    assert_eq!(fig.hard_accels, 0, "worst |acc| {}", fig.worst_accel);
    assert!(fig.worst_accel <= 6.0);
    assert_eq!(fig.red_light_runs, 0);
    for f in Family::ALL {
        assert!(
            fig.families.get(f.name()).copied().unwrap_or(0) >= 33,
            "family {f} under-represented: {:?}",
            fig.families
        );
    }
    assert!(
        fig.cv_conflict_fraction() >= 0.2,
        "CV-plan conflicts {:.2}",
        fig.cv_conflict_fraction()
    );
    assert!(fig.failures(&Family::ALL).is_empty(), "{:?}", fig.failures(&Family::ALL));
    // Every occluded scene has an agent that is first seen after the current step.
    let occ = &per_family[&Family::Occluded];
    assert_eq!(occ.occluded_agent_scenes, occ.scenes);
    // Interactions exist in every family (a plan that ignores others would collide).
    for f in Family::ALL {
        assert!(per_family[&f].cv_conflict_scenes > 0, "family {f} has no CV-plan conflict");
    }
}

#[test]
fn velocity_and_heading_match_the_motion() {
    // The logged velocity is the time derivative of the logged centre: compare it with
    // central differences, and the heading with the direction of travel, for moving vehicles.
    let (mut err, mut n, mut worst_heading) = (0.0, 0usize, 0.0f64);
    for (_, s) in scenes() {
        for t in s.tracks.iter().filter(|t| t.object_type() == ObjectType::TypeVehicle) {
            for w in t.states.windows(3) {
                if !(w[0].valid() && w[1].valid() && w[2].valid()) {
                    continue;
                }
                let fd = DVec2::new(
                    w[2].center_x() - w[0].center_x(),
                    w[2].center_y() - w[0].center_y(),
                ) / 0.2;
                let v = DVec2::new(w[1].velocity_x() as f64, w[1].velocity_y() as f64);
                err += (fd - v).length();
                n += 1;
                if v.length() > 2.0 {
                    let h = w[1].heading() as f64;
                    let d = (v.y.atan2(v.x) - h + std::f64::consts::PI)
                        .rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI;
                    worst_heading = worst_heading.max(d.abs());
                }
            }
        }
    }
    let mean = err / n as f64;
    assert!(mean < 0.05, "mean |finite difference − velocity| = {mean} m/s");
    assert!(worst_heading < 0.02, "heading off the velocity by {worst_heading} rad");
}

#[test]
fn womd_layout_and_summary() {
    let mut signal_states = HashSet::new();
    let mut spacing = (0.0, 0usize);
    let mut with_predict = 0;
    for (f, s) in scenes() {
        let sum = ScenarioSummary::of(s);
        assert_eq!(sum.num_steps, 91);
        assert_eq!(sum.current_time_index, 10);
        assert_eq!(sum.dynamic_map_states, 91);
        assert!(
            s.timestamps_seconds
                .iter()
                .enumerate()
                .all(|(i, &t)| (t - i as f64 * 0.1).abs() < 1e-12)
        );
        assert_eq!(s.timestamps_seconds[90], 9.0);
        let id = s.scenario_id();
        assert!(family_of(id).is_some(), "{id}: a synthetic id names its family");
        let sdc = &s.tracks[s.sdc_track_index() as usize];
        assert_eq!(sdc.object_type(), ObjectType::TypeVehicle);
        assert!(sdc.states.iter().all(|st| st.valid()), "the SDC is always observed");
        assert!(s.tracks.iter().all(|t| t.states.len() == 91));
        let ids: HashSet<i32> = s.tracks.iter().map(|t| t.id()).collect();
        assert_eq!(ids.len(), s.tracks.len(), "track ids unique");
        with_predict += usize::from(!s.tracks_to_predict.is_empty());
        for p in &s.tracks_to_predict {
            let k = p.track_index() as usize;
            assert!(k < s.tracks.len() && k != s.sdc_track_index() as usize);
            assert!(s.tracks[k].states[10].valid());
        }
        assert!(sum.map_features.lane > 0 && sum.map_features.road_edge > 0);
        match f {
            Family::Intersection => {
                assert!(sum.map_features.crosswalk == 4 && sum.lane_states > 0);
            }
            Family::TJunction | Family::Occluded => assert!(sum.map_features.stop_sign > 0),
            Family::Straight | Family::Fork => assert!(sum.map_features.road_line > 0),
            Family::Parking => assert!(sum.tracks.pedestrian >= 5, "{:?}", sum.tracks),
        }
        if *f == Family::Fork {
            assert!(sum.tracks.cyclist > 0);
        }
        let lanes = lanes_of(s);
        for d in &s.dynamic_map_states {
            for ls in &d.lane_states {
                signal_states.insert(ls.state() as i32);
                let sp = ls.stop_point.expect("stop point");
                let first = lanes[&ls.lane()].pts[0];
                assert!(
                    first.distance(DVec2::new(sp.x(), sp.y())) < 1e-6,
                    "stop point at the controlled lane's start"
                );
            }
        }
        for l in lanes.values() {
            for w in l.pts.windows(2) {
                spacing.0 += w[0].distance(w[1]);
                spacing.1 += 1;
            }
        }
    }
    for st in [
        State::LaneStateGo,
        State::LaneStateCaution,
        State::LaneStateStop,
        State::LaneStateArrowGo,
        State::LaneStateArrowStop,
    ] {
        assert!(signal_states.contains(&(st as i32)), "signal state {st:?} never shown");
    }
    assert!(
        with_predict as u64 >= N * 95 / 100,
        "only {with_predict} scenes have tracks to predict"
    );
    let mean = spacing.0 / spacing.1 as f64;
    assert!((0.45..=0.5 + 1e-9).contains(&mean), "lane points every {mean} m");
}

struct LaneInfo {
    pts: Vec<DVec2>,
    exit: Vec<i64>,
}

fn lanes_of(s: &Scenario) -> HashMap<i64, LaneInfo> {
    s.map_features
        .iter()
        .filter_map(|f| match &f.feature_data {
            Some(FeatureData::Lane(l)) => Some((
                f.id(),
                LaneInfo {
                    pts: l.polyline.iter().map(|p| DVec2::new(p.x(), p.y())).collect(),
                    exit: l.exit_lanes.clone(),
                },
            )),
            _ => None,
        })
        .collect()
}

/// Distance from `p` to a polyline and the polyline direction there.
fn near(p: DVec2, pts: &[DVec2]) -> (f64, DVec2) {
    let mut best = (f64::INFINITY, DVec2::X);
    for w in pts.windows(2) {
        let ab = w[1] - w[0];
        let u = ((p - w[0]).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
        let d = p.distance(w[0] + ab * u);
        if d < best.0 {
            best = (d, ab.normalize_or_zero());
        }
    }
    best
}

#[test]
fn sdc_future_follows_a_lane_route() {
    // From the current step on, the SDC stays on a chain of lanes linked by exit_lanes (what
    // the reference-route code reconstructs), within 0.3 m of the centre lines.
    for (f, s) in scenes() {
        let lanes = lanes_of(s);
        let sdc = &s.tracks[s.sdc_track_index() as usize];
        // Every lane the SDC could be on (lanes leaving the same point overlap at first).
        let mut cur: Option<HashSet<i64>> = None;
        for st in &sdc.states[10..] {
            let p = DVec2::new(st.center_x(), st.center_y());
            let h = DVec2::new((st.heading() as f64).cos(), (st.heading() as f64).sin());
            let cands: HashSet<i64> = lanes
                .iter()
                .filter(|(_, l)| {
                    let (d, t) = near(p, &l.pts);
                    d < 0.3 && t.dot(h) > 0.9
                })
                .map(|(id, _)| *id)
                .collect();
            let next: HashSet<i64> = match &cur {
                None => cands,
                Some(c) => cands
                    .into_iter()
                    .filter(|n| c.contains(n) || c.iter().any(|x| lanes[x].exit.contains(n)))
                    .collect(),
            };
            assert!(
                !next.is_empty(),
                "{f} {}: the SDC leaves its lane chain ({cur:?})",
                s.scenario_id()
            );
            cur = Some(next);
        }
    }
}
#[test]
fn deterministic_bytes_and_seed_sensitivity() {
    let cfg = SynthConfig::default();
    let (a, b, c) = (
        tempfile::tempdir().expect("t"),
        tempfile::tempdir().expect("t"),
        tempfile::tempdir().expect("t"),
    );
    write_shards(&cfg, a.path(), 13, 5, 3, &|_| {}).expect("a");
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
    one.install(|| write_shards(&cfg, b.path(), 13, 5, 3, &|_| {})).expect("b");
    let (fa, fb) = (read_dir_bytes(a.path()), read_dir_bytes(b.path()));
    assert_eq!(
        fa.iter().map(|x| x.0.as_str()).collect::<Vec<_>>(),
        (0..3)
            .map(|k| shard_name(k, 3))
            .collect::<Vec<_>>()
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>()
    );
    assert!(fa == fb, "same seed, different thread count: bytes differ");
    // Scene 7 is the same whatever N or the split: compare with a standalone generate().
    let all: Vec<Scenario> = ScenarioStream::new(
        fa.iter().map(|x| a.path().join(&x.0)).collect(),
        ReaderOptions::default(),
    )
    .map(|r| r.expect("read").1)
    .collect();
    assert_eq!(all.len(), 13);
    assert_eq!(all[7].encode_to_vec(), generate(&cfg, 5, 7).encode_to_vec());
    assert_eq!(all[7].scenario_id(), scenario_id(5, 7, cfg.family_for(7)));
    // Another seed: different scenes, different ids.
    write_shards(&cfg, c.path(), 13, 6, 3, &|_| {}).expect("c");
    let fc = read_dir_bytes(c.path());
    for (x, y) in fa.iter().zip(&fc) {
        assert_ne!(x.1, y.1);
    }
    assert_ne!(generate(&cfg, 5, 0).scenario_id(), generate(&cfg, 6, 0).scenario_id());
}

#[test]
fn family_names_and_selection() {
    for f in Family::ALL {
        assert_eq!(f.name().parse::<Family>().ok(), Some(f));
    }
    let err = "roundabout".parse::<Family>().err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("roundabout") && err.contains("t-junction"), "{err}");
    let cfg =
        SynthConfig { families: vec![Family::Parking, Family::Fork], ..SynthConfig::default() };
    assert_eq!(cfg.family_for(0), Family::Parking);
    assert_eq!(cfg.family_for(3), Family::Fork);
    let s = generate(&cfg, 1, 0);
    assert!(ScenarioSummary::of(&s).tracks.pedestrian >= 5);
}

#[test]
fn family_ids_keep_the_training_split_of_bare_ids() {
    // The hashed validation split of `opgp train` sees the same key in `synth-<family>-<hex>`
    // as in the bare 16-hex-digit ids the generator wrote before the family went into the id.
    let cfg = SynthConfig::default();
    let mut val = 0;
    for i in 0..400u64 {
        let id = scenario_id(11, i, cfg.family_for(i));
        let bare = id.rsplit('-').next().expect("hex part");
        assert_eq!(bare.len(), 16);
        let v = opgp::train::is_validation(&id, 0.1);
        assert_eq!(v, opgp::train::is_validation(bare, 0.1), "{id}");
        val += usize::from(v);
    }
    assert!((20..=60).contains(&val), "{val} of 400 in a 10 % split");
}
