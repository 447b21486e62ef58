//! Scenario fixtures of the feature and cache tests: locating the real WOMD data and building
//! small hand-made scenarios whose grids can be derived by hand.

use std::path::PathBuf;

use opgp::womd::proto::{
    DynamicMapState, LaneCenter, MapFeature, MapPoint, ObjectState, Scenario, Track,
    TrafficSignalLaneState, map_feature::FeatureData,
};

use super::womd as common_womd;

/// `../shared/womd` next to the crate; None (with a message) if absent.
pub fn womd_dir() -> Option<PathBuf> {
    common_womd::womd_dir("feature tests")
}

/// The real scenario, if present.
pub fn real_scenario() -> Option<Scenario> {
    let dir = womd_dir()?;
    let path = dir.join("waymo-open-dataset/motion_data_one_scenario.tfrecord");
    // Present but unreadable is a failure, not a skip.
    let mut v = opgp::womd::tfrecord::read_scenarios(path, Default::default())
        .expect("read the real scenario");
    if v.is_empty() { None } else { Some(v.remove(0)) }
}

/// A valid state.
pub fn state(
    x: f64,
    y: f64,
    heading: f32,
    length: f32,
    width: f32,
    vx: f32,
    vy: f32,
) -> ObjectState {
    ObjectState {
        center_x: Some(x),
        center_y: Some(y),
        center_z: Some(0.0),
        length: Some(length),
        width: Some(width),
        height: Some(1.5),
        heading: Some(heading),
        velocity_x: Some(vx),
        velocity_y: Some(vy),
        valid: Some(true),
    }
}

/// An invalid state.
pub fn missing() -> ObjectState {
    ObjectState { valid: Some(false), ..Default::default() }
}

/// A track of `object_type` (1 vehicle, 2 pedestrian, 3 cyclist) with per-step states.
pub fn track(id: i32, object_type: i32, states: Vec<ObjectState>) -> Track {
    Track { id: Some(id), object_type: Some(object_type), states }
}

/// A straight lane along +x from x0 to x1 at y, vertices every 0.5 m.
pub fn straight_lane(id: i64, x0: f64, x1: f64, y: f64, speed_mph: f64) -> MapFeature {
    let n = ((x1 - x0) / 0.5).round() as usize;
    let polyline = (0..=n).map(|i| MapPoint::new(x0 + 0.5 * i as f64, y, 0.0)).collect();
    MapFeature {
        id: Some(id),
        feature_data: Some(FeatureData::Lane(LaneCenter {
            speed_limit_mph: Some(speed_mph),
            r#type: Some(2),
            polyline,
            ..Default::default()
        })),
    }
}

/// 91 steps, current step 10: the SDC (track 0) drives along +x at `speed` m/s through the
/// origin at step 10, heading +x, on one long straight lane (id 1) with a red signal whose
/// stop point is at x = 30; `others` are appended.
pub fn straight_scene(speed: f64, others: Vec<Track>) -> Scenario {
    let sdc_states = (0..91)
        .map(|t| state(speed * (t as f64 - 10.0) * 0.1, 0.0, 0.0, 4.5, 2.0, speed as f32, 0.0))
        .collect();
    let mut tracks = vec![track(0, 1, sdc_states)];
    tracks.extend(others);
    let signal = TrafficSignalLaneState {
        lane: Some(1),
        state: Some(4),
        stop_point: Some(MapPoint::new(30.0, 0.0, 0.0)),
    };
    Scenario {
        scenario_id: Some("hand_made".into()),
        timestamps_seconds: (0..91).map(|t| t as f64 * 0.1).collect(),
        tracks,
        sdc_track_index: Some(0),
        current_time_index: Some(10),
        dynamic_map_states: (0..91)
            .map(|_| DynamicMapState { lane_states: vec![signal] })
            .collect(),
        map_features: vec![straight_lane(1, -100.0, 300.0, 0.0, 25.0)],
        ..Default::default()
    }
}
