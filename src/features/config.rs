//! [`FeatureConfig`]: every number of the feature pipeline, with documented defaults.
//!
//! The default is the `opgp` preset (DESIGN.md "Fixed numbers"); `challenge` is Waymo's
//! occupancy-flow challenge grid (`OccupancyFlowTaskConfig` defaults). The config is hashed into
//! every cache header ([`FeatureConfig::hash`]) so a cache built with other numbers is refused.

use serde::{Deserialize, Serialize};

use super::FeatureError;
use super::validation::ValidationConfig;

/// Geometry of one BEV grid (Waymo's occupancy-flow convention: the SDC faces row 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GridConfig {
    /// Rows (image height), cells. opgp 128, challenge 256.
    pub height: usize,
    /// Columns (image width), cells. opgp 128, challenge 256.
    pub width: usize,
    /// Row of the SDC (Waymo `sdc_y_in_grid`). opgp 96 (60 m ahead, 20 m behind), challenge 192.
    pub sdc_row: i32,
    /// Column of the SDC (Waymo `sdc_x_in_grid`). opgp 64, challenge 128.
    pub sdc_col: i32,
    /// Cells per metre. opgp 1.6, challenge 3.2.
    pub pixels_per_meter: f32,
    /// Box sample points along the length (Waymo `agent_points_per_side_length`): 48.
    pub points_per_side_length: usize,
    /// Box sample points along the width (Waymo `agent_points_per_side_width`): 16.
    pub points_per_side_width: usize,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self {
            height: 128,
            width: 128,
            sdc_row: 96,
            sdc_col: 64,
            pixels_per_meter: 1.6,
            points_per_side_length: 48,
            points_per_side_width: 16,
        }
    }
}

/// Vector (polyline) inputs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VectorConfig {
    /// Agents: the ego plus up to `max_agents - 1` neighbours, sorted by distance: 32 (paper;
    /// the code stores ego + 32, we keep the paper's 32 in total).
    pub max_agents: usize,
    /// Route lanes kept: 3 (paper + code).
    pub route_lanes: usize,
    /// Points per route lane: 100 (paper + code).
    pub lane_points: usize,
    /// Spacing of the route-lane points along the lane, m. The code takes every 2nd vertex of
    /// ~0.5 m polylines (≈ 1 m); we resample by arc length so the spacing is exact.
    pub lane_point_spacing_m: f32,
    /// Lane-search radius around the SDC, m; grows by itself up to `lane_search_max_m`
    /// (code: 3.5 growing to 50).
    pub lane_search_m: f32,
    /// Largest lane-search radius, m.
    pub lane_search_max_m: f32,
    /// Candidate route-lane sequences explored before keeping `route_lanes` (code: 6).
    pub lane_candidates: usize,
    /// Crosswalks kept: 3 (code).
    pub crosswalks: usize,
    /// Points per crosswalk perimeter: 50 (code).
    pub crosswalk_points: usize,
    /// Crosswalk search cone in the ego frame (x ahead, half-width at 0 and at `cone_length`), m:
    /// the code's trapezoid [(0, ±5), (50, ±20)]. We orient it by the heading (the code used vx).
    pub cone_length_m: f32,
    /// Half-width of the cone at the ego, m.
    pub cone_near_half_m: f32,
    /// Half-width of the cone at `cone_length_m`, m.
    pub cone_far_half_m: f32,
    /// A lane point is a "stop point" if a signal stop point lies within this distance, m (code: 3).
    pub stop_point_radius_m: f32,
}

impl Default for VectorConfig {
    fn default() -> Self {
        Self {
            max_agents: 32,
            route_lanes: 3,
            lane_points: 100,
            lane_point_spacing_m: 1.0,
            lane_search_m: 3.5,
            lane_search_max_m: 50.0,
            lane_candidates: 6,
            crosswalks: 3,
            crosswalk_points: 50,
            cone_length_m: 50.0,
            cone_near_half_m: 5.0,
            cone_far_half_m: 20.0,
            stop_point_radius_m: 3.0,
        }
    }
}

/// The reference route (stage 2's Frenet frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RouteConfig {
    /// Station spacing, m: 0.1 (paper + code).
    pub spacing_m: f32,
    /// Stations ahead of the ego, including its own: S = 1000 (paper: 100 m).
    pub stations_ahead: usize,
    /// Stations behind the ego: 200 (code: 20 m behind).
    pub stations_behind: usize,
    /// Largest heading difference between a pose and the lane point it snaps to, degrees (code: 10).
    pub heading_tolerance_deg: f32,
    /// Every n-th logged SDC state becomes a route waypoint (code: 10).
    pub waypoint_stride: usize,
    /// Lane vertices kept when extending the route before / after the log: every n-th (code: 5).
    pub extension_stride: usize,
    /// A red signal's stop point within this distance of the route marks the stop station, m.
    /// The code tests 0.2 m against 0.1 m samples, which misses stop points a little off the
    /// lane centre; 1.5 m (less than half a lane) is robust and still lane-specific.
    pub red_light_radius_m: f32,
    /// Largest distance from a pose to the lane point it snaps to, m (the code has no limit;
    /// without one a parked SDC off the map would snap to any far lane).
    pub snap_radius_m: f32,
    /// When the first snapped vertex index is below this, the first lane's entry lane is
    /// prepended behind the route (code: 40).
    pub entry_extension_below: usize,
    /// Route control points closer than this to the previous one, or behind it, are dropped
    /// so the spline's chord parameter increases (a stationary log snaps repeatedly), m.
    pub min_point_gap_m: f32,
    /// Extra length built ahead beyond the last station before straight extrapolation, m.
    pub lookahead_margin_m: f32,
    /// Longest route spline, m: 5,000 (a route follows a 9 s log plus about 120 m of lanes
    /// ahead, a few hundred metres). A longer one is a `no_route` skip: it bounds the station
    /// search, which walks the whole spline every `spacing_m`.
    pub max_length_m: f32,
}

impl Default for RouteConfig {
    fn default() -> Self {
        Self {
            spacing_m: 0.1,
            stations_ahead: 1000,
            stations_behind: 200,
            heading_tolerance_deg: 10.0,
            waypoint_stride: 10,
            extension_stride: 5,
            red_light_radius_m: 1.5,
            snap_radius_m: 5.0,
            entry_extension_below: 40,
            min_point_gap_m: 0.5,
            lookahead_margin_m: 20.0,
            max_length_m: 5000.0,
        }
    }
}

/// Every number of the feature pipeline. Defaults = the `opgp` preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureConfig {
    /// The BEV grid of the history inputs, the targets, the ego masks and the road graph. The
    /// paper uses one 128 grid; the code renders inputs on a 256 grid at the same 1.6 px/m
    /// whose centre crop is the 128 grid. We use one grid (paper) so inputs and targets align.
    pub grid: GridConfig,
    /// History steps including the current one: 11 (1 s at 10 Hz).
    pub history_steps: usize,
    /// Future occupancy frames (waypoints): opgp 5 (t = 1..5 s), challenge 8.
    pub num_waypoints: usize,
    /// Steps between waypoints (Waymo waypoint size, also the flow Δ): 10 (1 s). The released
    /// OPGP preprocessing uses 5 (10 waypoints), which its model cannot consume (its bug #4).
    pub waypoint_steps: usize,
    /// Waymo `cumulative_waypoints`: a waypoint is the max over its steps instead of one step.
    /// false (challenge tutorial and OPGP).
    pub cumulative_waypoints: bool,
    /// Ego future target steps: 50 (5 s).
    pub future_steps: usize,
    /// Extra anchor steps for long scenes: besides the current step, samples are also taken
    /// every `anchor_stride` steps after it while the future still fits (0 = current only;
    /// OPGP's 20 s training split uses 10).
    pub anchor_stride: usize,
    /// Vector inputs.
    pub vectors: VectorConfig,
    /// Reference route.
    pub route: RouteConfig,
    /// The bounds every scenario is validated against before features
    /// ([`super::validation`]).
    pub validation: ValidationConfig,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self::opgp()
    }
}

impl FeatureConfig {
    /// OPGP: 128 × 128 at 1.6 px/m, SDC at (col 64, row 96), 5 waypoints at 1 s.
    pub fn opgp() -> Self {
        Self {
            grid: GridConfig::default(),
            history_steps: 11,
            num_waypoints: 5,
            waypoint_steps: 10,
            cumulative_waypoints: false,
            future_steps: 50,
            anchor_stride: 0,
            vectors: VectorConfig::default(),
            route: RouteConfig::default(),
            validation: ValidationConfig::default(),
        }
    }

    /// Waymo's occupancy-flow challenge: 256 × 256 at 3.2 px/m, SDC at (col 128, row 192),
    /// 8 waypoints at 1 s, non-cumulative.
    pub fn challenge() -> Self {
        let mut c = Self::opgp();
        c.grid.height = 256;
        c.grid.width = 256;
        c.grid.sdc_row = 192;
        c.grid.sdc_col = 128;
        c.grid.pixels_per_meter = 3.2;
        c.num_waypoints = 8;
        c
    }

    /// A preset by name: `opgp` or `challenge`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "opgp" => Some(Self::opgp()),
            "challenge" => Some(Self::challenge()),
            _ => None,
        }
    }

    /// Steps needed after the anchor: the last waypoint and the ego future.
    pub fn steps_after(&self) -> usize {
        (self.num_waypoints * self.waypoint_steps).max(self.future_steps)
    }

    /// Checks the numbers that would make the rasteriser or the cache meaningless.
    pub fn validate(&self) -> Result<(), FeatureError> {
        let g = &self.grid;
        let bad = |m: &str| Err(FeatureError::BadConfig(m.to_string()));
        if g.height == 0 || g.width == 0 || g.height > 4096 || g.width > 4096 {
            return bad("grid height and width must be 1..=4096");
        }
        if g.pixels_per_meter.is_nan()
            || g.pixels_per_meter <= 0.0
            || g.points_per_side_length == 0
            || g.points_per_side_width == 0
        {
            return bad("pixels_per_meter and points per side must be positive");
        }
        if self.history_steps == 0 || self.waypoint_steps == 0 || self.num_waypoints == 0 {
            return bad("history_steps, num_waypoints and waypoint_steps must be positive");
        }
        if self.vectors.max_agents == 0
            || self.vectors.lane_points < 2
            || self.vectors.crosswalk_points < 2
        {
            return bad("max_agents must be positive and polylines need 2+ points");
        }
        // Loop bounds: every loop over geometry steps by one of these.
        let r = &self.route;
        if !(r.spacing_m.is_finite() && r.spacing_m >= 1e-3)
            || r.stations_ahead < 2
            || r.stations_ahead + r.stations_behind > 1_000_000
            || r.waypoint_stride == 0
            || !(r.max_length_m.is_finite() && r.max_length_m > 0.0)
        {
            return bad(
                "route spacing (>= 1 mm), stations (2..1e6), waypoint stride and max length must be positive",
            );
        }
        let v = &self.vectors;
        let positive = |x: f32| x.is_finite() && x > 0.0;
        if !positive(v.lane_search_m) || !positive(v.lane_point_spacing_m) {
            return bad("lane search radius and lane point spacing must be positive");
        }
        self.validation.check()
    }

    /// A stable 64-bit FNV-1a hash of the canonical JSON of this config (field order is the
    /// declaration order, so it only changes when a number or a field changes).
    pub fn hash(&self) -> u64 {
        let json = serde_json::to_string(self).unwrap_or_default();
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in json.as_bytes() {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }
}
