//! prost messages for WOMD's `scenario.proto` and `map.proto` (package `waymo.open_dataset`,
//! proto2), written by hand with the official field numbers and enum values so that no
//! `protoc` is needed at build time.
//!
//! Naming follows what `prost-build` would generate (nested enums live in a module named after
//! their message, e.g. [`track::ObjectType`]), so code written against generated bindings reads
//! the same. Every proto2 `optional` scalar is an `Option<T>` so that presence round-trips;
//! prost's derive adds a getter of the same name that returns the proto default when unset
//! (`state.center_x()`, `track.object_type()`).
//!
//! Decoding follows standard protobuf rules: unknown fields (e.g. the lidar and camera fields 12
//! and 13 of `Scenario`, which we do not model) are skipped, fields may come in any order, and
//! repeated scalars are accepted packed or unpacked whatever the schema says. Fields are declared
//! in field-number order, so encoding writes them in the order the official serialiser does.

/// One scenario: 9.1 s (91 steps at 10 Hz) of tracks, the map and traffic signals.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Scenario {
    /// One timestamp per step, seconds.
    #[prost(double, repeated, packed = "false", tag = "1")]
    pub timestamps_seconds: Vec<f64>,
    /// All agents; every track has one state per timestamp.
    #[prost(message, repeated, tag = "2")]
    pub tracks: Vec<Track>,
    /// Track **ids** (not indices) with interactive behaviour.
    #[prost(int32, repeated, packed = "false", tag = "4")]
    pub objects_of_interest: Vec<i32>,
    /// Unique id, e.g. `637f20cafde22ff8`.
    #[prost(string, optional, tag = "5")]
    pub scenario_id: Option<String>,
    /// Index into `tracks` of the self-driving car.
    #[prost(int32, optional, tag = "6")]
    pub sdc_track_index: Option<i32>,
    /// Traffic-signal states, one entry per timestamp.
    #[prost(message, repeated, tag = "7")]
    pub dynamic_map_states: Vec<DynamicMapState>,
    /// Static map: lanes, road lines and edges, stop signs, crosswalks, speed bumps, driveways.
    #[prost(message, repeated, tag = "8")]
    pub map_features: Vec<MapFeature>,
    /// Index of the current step; later steps are the future (10 in WOMD).
    #[prost(int32, optional, tag = "10")]
    pub current_time_index: Option<i32>,
    /// Tracks whose future the motion task scores.
    #[prost(message, repeated, tag = "11")]
    pub tracks_to_predict: Vec<RequiredPrediction>,
}

/// One agent over all steps.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Track {
    /// Non-negative unique id.
    #[prost(int32, optional, tag = "1")]
    pub id: Option<i32>,
    /// Vehicle, pedestrian, cyclist or other.
    #[prost(enumeration = "track::ObjectType", optional, tag = "2")]
    pub object_type: Option<i32>,
    /// One state per timestamp; `valid == false` marks a missing observation.
    #[prost(message, repeated, tag = "3")]
    pub states: Vec<ObjectState>,
}

/// Enums nested in `Track`.
pub mod track {
    /// Agent class.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum ObjectType {
        /// Not set.
        TypeUnset = 0,
        /// Car, truck, bus, ...
        TypeVehicle = 1,
        /// Pedestrian.
        TypePedestrian = 2,
        /// Cyclist.
        TypeCyclist = 3,
        /// Anything else.
        TypeOther = 4,
    }
}

/// An agent's box at one step, in the scenario's world frame.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct ObjectState {
    /// Box centre x, m.
    #[prost(double, optional, tag = "2")]
    pub center_x: Option<f64>,
    /// Box centre y, m.
    #[prost(double, optional, tag = "3")]
    pub center_y: Option<f64>,
    /// Box centre z, m.
    #[prost(double, optional, tag = "4")]
    pub center_z: Option<f64>,
    /// Box length (along the heading), m.
    #[prost(float, optional, tag = "5")]
    pub length: Option<f32>,
    /// Box width, m.
    #[prost(float, optional, tag = "6")]
    pub width: Option<f32>,
    /// Box height, m.
    #[prost(float, optional, tag = "7")]
    pub height: Option<f32>,
    /// Heading, rad, counter-clockwise from +x, in [-π, π).
    #[prost(float, optional, tag = "8")]
    pub heading: Option<f32>,
    /// Velocity x, m/s.
    #[prost(float, optional, tag = "9")]
    pub velocity_x: Option<f32>,
    /// Velocity y, m/s.
    #[prost(float, optional, tag = "10")]
    pub velocity_y: Option<f32>,
    /// False where the agent was not observed at this step.
    #[prost(bool, optional, tag = "11")]
    pub valid: Option<bool>,
}

/// Traffic-signal states at one step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct DynamicMapState {
    /// One state per signal-controlled lane.
    #[prost(message, repeated, tag = "1")]
    pub lane_states: Vec<TrafficSignalLaneState>,
}

/// A track whose future the motion task scores.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct RequiredPrediction {
    /// Index into `Scenario::tracks`.
    #[prost(int32, optional, tag = "1")]
    pub track_index: Option<i32>,
    /// How hard the prediction is.
    #[prost(enumeration = "required_prediction::DifficultyLevel", optional, tag = "2")]
    pub difficulty: Option<i32>,
}

/// Enums nested in `RequiredPrediction`.
pub mod required_prediction {
    /// Prediction difficulty.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum DifficultyLevel {
        /// Not rated.
        None = 0,
        /// Level 1.
        Level1 = 1,
        /// Level 2 (harder).
        Level2 = 2,
    }
}

/// The signal state of one lane at one step.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct TrafficSignalLaneState {
    /// `MapFeature::id` of the controlled lane.
    #[prost(int64, optional, tag = "1")]
    pub lane: Option<i64>,
    /// Signal state.
    #[prost(enumeration = "traffic_signal_lane_state::State", optional, tag = "2")]
    pub state: Option<i32>,
    /// Where vehicles on this lane stop.
    #[prost(message, optional, tag = "3")]
    pub stop_point: Option<MapPoint>,
}

/// Enums nested in `TrafficSignalLaneState`.
pub mod traffic_signal_lane_state {
    /// Signal state of a lane.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum State {
        /// Unknown.
        LaneStateUnknown = 0,
        /// Red arrow.
        LaneStateArrowStop = 1,
        /// Yellow arrow.
        LaneStateArrowCaution = 2,
        /// Green arrow.
        LaneStateArrowGo = 3,
        /// Red.
        LaneStateStop = 4,
        /// Yellow.
        LaneStateCaution = 5,
        /// Green.
        LaneStateGo = 6,
        /// Flashing red.
        LaneStateFlashingStop = 7,
        /// Flashing yellow.
        LaneStateFlashingCaution = 8,
    }

    impl State {
        /// Red in any form (stop, arrow stop, flashing stop): vehicles must not pass the stop
        /// point.
        pub fn is_stop(self) -> bool {
            matches!(
                self,
                Self::LaneStateStop | Self::LaneStateArrowStop | Self::LaneStateFlashingStop
            )
        }
    }
}

/// One static map element.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MapFeature {
    /// Unique id; lanes refer to each other and signals refer to lanes by it.
    #[prost(int64, optional, tag = "1")]
    pub id: Option<i64>,
    /// What the feature is.
    #[prost(oneof = "map_feature::FeatureData", tags = "3, 4, 5, 7, 8, 9, 10")]
    pub feature_data: Option<map_feature::FeatureData>,
}

/// The `feature_data` oneof of `MapFeature`.
pub mod map_feature {
    /// The kind of map feature and its data.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum FeatureData {
        /// Lane centre line.
        #[prost(message, tag = "3")]
        Lane(super::LaneCenter),
        /// Painted road line.
        #[prost(message, tag = "4")]
        RoadLine(super::RoadLine),
        /// Road edge (curb, median).
        #[prost(message, tag = "5")]
        RoadEdge(super::RoadEdge),
        /// Stop sign.
        #[prost(message, tag = "7")]
        StopSign(super::StopSign),
        /// Crosswalk polygon.
        #[prost(message, tag = "8")]
        Crosswalk(super::Crosswalk),
        /// Speed bump polygon.
        #[prost(message, tag = "9")]
        SpeedBump(super::SpeedBump),
        /// Driveway polygon.
        #[prost(message, tag = "10")]
        Driveway(super::Driveway),
    }

    impl FeatureData {
        /// The feature's polyline (lanes, lines, edges) or polygon (crosswalks, speed bumps,
        /// driveways); `None` for a stop sign, which is one position.
        pub fn points(&self) -> Option<&[super::MapPoint]> {
            match self {
                FeatureData::Lane(l) => Some(&l.polyline),
                FeatureData::RoadLine(l) => Some(&l.polyline),
                FeatureData::RoadEdge(e) => Some(&e.polyline),
                FeatureData::Crosswalk(c) => Some(&c.polygon),
                FeatureData::SpeedBump(b) => Some(&b.polygon),
                FeatureData::Driveway(d) => Some(&d.polygon),
                FeatureData::StopSign(_) => None,
            }
        }

        /// [`Self::points`], mutable (the validation's point repair, mutation tests).
        pub fn points_mut(&mut self) -> Option<&mut Vec<super::MapPoint>> {
            match self {
                FeatureData::Lane(l) => Some(&mut l.polyline),
                FeatureData::RoadLine(l) => Some(&mut l.polyline),
                FeatureData::RoadEdge(e) => Some(&mut e.polyline),
                FeatureData::Crosswalk(c) => Some(&mut c.polygon),
                FeatureData::SpeedBump(b) => Some(&mut b.polygon),
                FeatureData::Driveway(d) => Some(&mut d.polygon),
                FeatureData::StopSign(_) => None,
            }
        }
    }
}

/// A map point, m.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct MapPoint {
    /// x, m.
    #[prost(double, optional, tag = "1")]
    pub x: Option<f64>,
    /// y, m.
    #[prost(double, optional, tag = "2")]
    pub y: Option<f64>,
    /// z, m.
    #[prost(double, optional, tag = "3")]
    pub z: Option<f64>,
}

/// A stretch of a lane bounded by one road line or edge.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct BoundarySegment {
    /// First lane polyline index covered.
    #[prost(int32, optional, tag = "1")]
    pub lane_start_index: Option<i32>,
    /// Last lane polyline index covered.
    #[prost(int32, optional, tag = "2")]
    pub lane_end_index: Option<i32>,
    /// Id of the `RoadLine` or `RoadEdge`.
    #[prost(int64, optional, tag = "3")]
    pub boundary_feature_id: Option<i64>,
    /// Line type; unknown when the boundary is a road edge.
    #[prost(enumeration = "road_line::RoadLineType", optional, tag = "4")]
    pub boundary_type: Option<i32>,
}

/// An adjacent lane over a stretch of this lane.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LaneNeighbor {
    /// Neighbour lane id.
    #[prost(int64, optional, tag = "1")]
    pub feature_id: Option<i64>,
    /// First index on this lane.
    #[prost(int32, optional, tag = "2")]
    pub self_start_index: Option<i32>,
    /// Last index on this lane.
    #[prost(int32, optional, tag = "3")]
    pub self_end_index: Option<i32>,
    /// First index on the neighbour.
    #[prost(int32, optional, tag = "4")]
    pub neighbor_start_index: Option<i32>,
    /// Last index on the neighbour.
    #[prost(int32, optional, tag = "5")]
    pub neighbor_end_index: Option<i32>,
    /// Lines between the two lanes.
    #[prost(message, repeated, tag = "6")]
    pub boundaries: Vec<BoundarySegment>,
}

/// A lane centre line.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LaneCenter {
    /// Speed limit, mph.
    #[prost(double, optional, tag = "1")]
    pub speed_limit_mph: Option<f64>,
    /// Freeway, surface street or bike lane.
    #[prost(enumeration = "lane_center::LaneType", optional, tag = "2")]
    pub r#type: Option<i32>,
    /// True for lanes inside intersections that interpolate between real lanes.
    #[prost(bool, optional, tag = "3")]
    pub interpolating: Option<bool>,
    /// Centre-line points, about every 0.5 m.
    #[prost(message, repeated, tag = "8")]
    pub polyline: Vec<MapPoint>,
    /// Lanes that lead into this one.
    #[prost(int64, repeated, tag = "9")]
    pub entry_lanes: Vec<i64>,
    /// Lanes this one leads into.
    #[prost(int64, repeated, tag = "10")]
    pub exit_lanes: Vec<i64>,
    /// Lanes to the left.
    #[prost(message, repeated, tag = "11")]
    pub left_neighbors: Vec<LaneNeighbor>,
    /// Lanes to the right.
    #[prost(message, repeated, tag = "12")]
    pub right_neighbors: Vec<LaneNeighbor>,
    /// Road lines / edges on the left.
    #[prost(message, repeated, tag = "13")]
    pub left_boundaries: Vec<BoundarySegment>,
    /// Road lines / edges on the right.
    #[prost(message, repeated, tag = "14")]
    pub right_boundaries: Vec<BoundarySegment>,
}

/// Enums nested in `LaneCenter`.
pub mod lane_center {
    /// Lane type.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum LaneType {
        /// Undefined.
        TypeUndefined = 0,
        /// Freeway.
        TypeFreeway = 1,
        /// Surface street.
        TypeSurfaceStreet = 2,
        /// Bike lane.
        TypeBikeLane = 3,
    }
}

/// A painted road line.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RoadLine {
    /// Line type.
    #[prost(enumeration = "road_line::RoadLineType", optional, tag = "1")]
    pub r#type: Option<i32>,
    /// Points along the line.
    #[prost(message, repeated, tag = "2")]
    pub polyline: Vec<MapPoint>,
}

/// Enums nested in `RoadLine`.
pub mod road_line {
    /// Road line type.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum RoadLineType {
        /// Unknown.
        TypeUnknown = 0,
        /// Broken single white.
        TypeBrokenSingleWhite = 1,
        /// Solid single white.
        TypeSolidSingleWhite = 2,
        /// Solid double white.
        TypeSolidDoubleWhite = 3,
        /// Broken single yellow.
        TypeBrokenSingleYellow = 4,
        /// Broken double yellow.
        TypeBrokenDoubleYellow = 5,
        /// Solid single yellow.
        TypeSolidSingleYellow = 6,
        /// Solid double yellow.
        TypeSolidDoubleYellow = 7,
        /// Passing double yellow.
        TypePassingDoubleYellow = 8,
    }
}

/// A road edge.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RoadEdge {
    /// Edge type.
    #[prost(enumeration = "road_edge::RoadEdgeType", optional, tag = "1")]
    pub r#type: Option<i32>,
    /// Points along the edge.
    #[prost(message, repeated, tag = "2")]
    pub polyline: Vec<MapPoint>,
}

/// Enums nested in `RoadEdge`.
pub mod road_edge {
    /// Road edge type.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum RoadEdgeType {
        /// Unknown.
        TypeUnknown = 0,
        /// Physical road boundary (curb).
        TypeRoadEdgeBoundary = 1,
        /// Median between opposite directions.
        TypeRoadEdgeMedian = 2,
    }
}

/// A stop sign.
#[derive(Clone, PartialEq, prost::Message)]
pub struct StopSign {
    /// Ids of the lanes it controls.
    #[prost(int64, repeated, packed = "false", tag = "1")]
    pub lane: Vec<i64>,
    /// Where the sign stands.
    #[prost(message, optional, tag = "2")]
    pub position: Option<MapPoint>,
}

/// A crosswalk polygon.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Crosswalk {
    /// Closed polygon.
    #[prost(message, repeated, tag = "1")]
    pub polygon: Vec<MapPoint>,
}

/// A speed bump polygon.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SpeedBump {
    /// Closed polygon.
    #[prost(message, repeated, tag = "1")]
    pub polygon: Vec<MapPoint>,
}

/// A driveway polygon.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Driveway {
    /// Closed polygon.
    #[prost(message, repeated, tag = "1")]
    pub polygon: Vec<MapPoint>,
}

impl MapPoint {
    /// A point from coordinates.
    pub fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x: Some(x), y: Some(y), z: Some(z) }
    }
}
