//! The per-scenario summary printed by `opgp inspect`: counts of tracks, states and map
//! features, computed straight from the protobuf.

use serde::Serialize;

use super::proto::{Scenario, map_feature::FeatureData, track::ObjectType};

/// Tracks per object type.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TrackCounts {
    /// `TYPE_VEHICLE`.
    pub vehicle: usize,
    /// `TYPE_PEDESTRIAN`.
    pub pedestrian: usize,
    /// `TYPE_CYCLIST`.
    pub cyclist: usize,
    /// `TYPE_OTHER` and `TYPE_UNSET`.
    pub other: usize,
}

/// Map features per kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct MapFeatureCounts {
    /// Lane centres.
    pub lane: usize,
    /// Road lines.
    pub road_line: usize,
    /// Road edges.
    pub road_edge: usize,
    /// Stop signs.
    pub stop_sign: usize,
    /// Crosswalks.
    pub crosswalk: usize,
    /// Speed bumps.
    pub speed_bump: usize,
    /// Driveways.
    pub driveway: usize,
}

/// What `opgp inspect --json` prints for one scenario (these keys, in this order).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ScenarioSummary {
    /// `Scenario::scenario_id`.
    pub scenario_id: String,
    /// Number of timestamps.
    pub num_steps: usize,
    /// `Scenario::current_time_index`.
    pub current_time_index: i32,
    /// `Scenario::sdc_track_index`.
    pub sdc_track_index: i32,
    /// Tracks per type.
    pub tracks: TrackCounts,
    /// States with `valid` set, over all tracks.
    pub valid_states: usize,
    /// Map features per kind.
    pub map_features: MapFeatureCounts,
    /// Entries of `dynamic_map_states`.
    pub dynamic_map_states: usize,
    /// Lane-signal states summed over all dynamic map states.
    pub lane_states: usize,
}

impl ScenarioSummary {
    /// Counts everything in one pass.
    pub fn of(s: &Scenario) -> Self {
        let mut tracks = TrackCounts::default();
        let mut valid_states = 0;
        for t in &s.tracks {
            match t.object_type() {
                ObjectType::TypeVehicle => tracks.vehicle += 1,
                ObjectType::TypePedestrian => tracks.pedestrian += 1,
                ObjectType::TypeCyclist => tracks.cyclist += 1,
                ObjectType::TypeOther | ObjectType::TypeUnset => tracks.other += 1,
            }
            valid_states += t.states.iter().filter(|st| st.valid()).count();
        }
        let mut m = MapFeatureCounts::default();
        for f in &s.map_features {
            match &f.feature_data {
                Some(FeatureData::Lane(_)) => m.lane += 1,
                Some(FeatureData::RoadLine(_)) => m.road_line += 1,
                Some(FeatureData::RoadEdge(_)) => m.road_edge += 1,
                Some(FeatureData::StopSign(_)) => m.stop_sign += 1,
                Some(FeatureData::Crosswalk(_)) => m.crosswalk += 1,
                Some(FeatureData::SpeedBump(_)) => m.speed_bump += 1,
                Some(FeatureData::Driveway(_)) => m.driveway += 1,
                None => {}
            }
        }
        Self {
            scenario_id: s.scenario_id().to_string(),
            num_steps: s.timestamps_seconds.len(),
            current_time_index: s.current_time_index(),
            sdc_track_index: s.sdc_track_index(),
            tracks,
            valid_states,
            map_features: m,
            dynamic_map_states: s.dynamic_map_states.len(),
            lane_states: s.dynamic_map_states.iter().map(|d| d.lane_states.len()).sum(),
        }
    }

    /// A human-readable block of lines.
    pub fn to_text(&self) -> String {
        let t = &self.tracks;
        let m = &self.map_features;
        format!(
            "scenario {id}\n  steps {steps} (current index {cur}), sdc track index {sdc}\n  \
             tracks: {v} vehicle, {p} pedestrian, {c} cyclist, {o} other; {valid} valid states\n  \
             map: {lane} lane, {rl} road_line, {re} road_edge, {ss} stop_sign, {cw} crosswalk, \
             {sb} speed_bump, {dw} driveway\n  signals: {dyn_} dynamic map states, {ls} lane states",
            id = self.scenario_id,
            steps = self.num_steps,
            cur = self.current_time_index,
            sdc = self.sdc_track_index,
            v = t.vehicle,
            p = t.pedestrian,
            c = t.cyclist,
            o = t.other,
            valid = self.valid_states,
            lane = m.lane,
            rl = m.road_line,
            re = m.road_edge,
            ss = m.stop_sign,
            cw = m.crosswalk,
            sb = m.speed_bump,
            dw = m.driveway,
            dyn_ = self.dynamic_map_states,
            ls = self.lane_states,
        )
    }
}
