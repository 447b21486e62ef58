//! One validation step per scenario, before any feature is computed.
//!
//! [`validate`] is the gate every scenario passes on its way to a [`super::Sample`]
//! (`preprocess`, `eval`, `plan`, `render`, `features`; `train` reads what `preprocess`
//! validated). Each violation is either a **skip** of the whole scenario, a [`FeatureError`]
//! with a stable [`FeatureError::reason`], or a **repair**, counted per reason in [`Repairs`]
//! and never silent. On a clean scenario nothing is copied or changed.
//!
//! | check | outcome | reason |
//! |---|---|---|
//! | SDC index, ragged tracks, history and future length around the current step | skip | `no_sdc`, `ragged_tracks`, `short_scenario` |
//! | one timestamp per step, each step `step_s` ± `step_tolerance_s` (10 Hz) | skip | `bad_timestamps` |
//! | the SDC valid at the current step | skip | `sdc_invalid` |
//! | the SDC's current state finite, speed at most `max_speed_mps` | skip | `sdc_bad_state` |
//! | the SDC's current length and width within the plausible ranges | skip | `sdc_bad_size` |
//! | the SDC's current position within `max_abs_coordinate_m` of the origin | skip | `coordinates_out_of_range` |
//! | another valid SDC state bad in any of those ways | that state made invalid | `sdc_state_dropped` |
//! | a track repeating an earlier track's id (the SDC's id is always kept) | track dropped | `duplicate_track` |
//! | an agent with a non-finite value in a valid state | track dropped | `agent_non_finite` |
//! | an agent with a length or width ≤ 0 or above `max_agent_size_m` | track dropped | `agent_bad_size` |
//! | an agent farther than `max_distance_m` from the SDC, or faster than `max_speed_mps` | track dropped | `agent_out_of_range` |
//! | a map point (lanes, road lines and edges, crosswalks, speed bumps, driveways, signal stop points) not finite | point removed | `map_point_non_finite` |
//! | a map point farther than `max_distance_m` from the SDC | point removed | `map_point_out_of_range` |
//! | a lane speed limit not finite, negative or above `max_speed_mps` | limit cleared (0 = none) | `speed_limit_cleared` |
//!
//! "Used" values are those the features read from a valid state: centre x and y, heading,
//! velocity, length and width (z and height feed nothing). A dropped track keeps its slot with
//! every state invalid, so `sdc_track_index` and the agents' track indices stay meaningful.
//! Repairs count items: agents dropped, points removed, states invalidated, limits cleared.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashSet};

use serde::{Deserialize, Serialize};

use super::lanes::MPH;
use super::{FeatureConfig, FeatureError};
use crate::womd::proto::{MapPoint, ObjectState, Scenario, map_feature::FeatureData};

/// The bounds of [`validate`]. Defaults are chosen well outside what real WOMD holds (the
/// numbers measured on the bundled real scenario are quoted per field) and well inside what
/// breaks the pipeline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValidationConfig {
    /// Nominal time between steps, s: 0.1 (WOMD is 10 Hz; every number of the pipeline, from
    /// the 11 history steps to the 1 s waypoints, assumes it).
    pub step_s: f64,
    /// Largest deviation of one step from `step_s`, s: 0.001. Real WOMD steps are
    /// 0.09995–0.10003 s, 50× inside; a dropped frame (0.2 s) or 5 Hz data is far outside.
    pub step_tolerance_s: f64,
    /// Largest |x| or |y| of the SDC's current position, m: 1e6. The rasteriser works in f32
    /// like Waymo's renderer; at 1e6 m an f32 step is 0.06 m (a tenth of a cell), at 1e7 m
    /// it is 1 m. Real WOMD positions are within some 10 km of their origin.
    pub max_abs_coordinate_m: f64,
    /// Largest distance of an agent state or a map point from the SDC's current position, m:
    /// 10,000. WOMD maps and tracks reach a few hundred metres (real scenario: agents within
    /// 80 m); farther points are corrupt values, and a lane vertex there would make the route
    /// kilometres long.
    pub max_distance_m: f64,
    /// Largest speed of an agent or the SDC, and largest lane speed limit, m/s: 100 (360 km/h).
    pub max_speed_mps: f32,
    /// Largest agent length or width, m: 50 (an articulated bus is 18 m).
    pub max_agent_size_m: f32,
    /// Plausible SDC length range, m: 2–25 (the real scenario's SDC: 5.29 m). A zero-size SDC
    /// would shrink the collision box and the ego masks to nothing.
    pub sdc_length_m: [f32; 2],
    /// Plausible SDC width range, m: 1–5 (the real scenario's SDC: 2.33 m).
    pub sdc_width_m: [f32; 2],
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self {
            step_s: 0.1,
            step_tolerance_s: 0.001,
            max_abs_coordinate_m: 1e6,
            max_distance_m: 10_000.0,
            max_speed_mps: 100.0,
            max_agent_size_m: 50.0,
            sdc_length_m: [2.0, 25.0],
            sdc_width_m: [1.0, 5.0],
        }
    }
}

impl ValidationConfig {
    /// Checks that the bounds are usable (finite, positive, ordered ranges).
    pub fn check(&self) -> Result<(), FeatureError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let range =
            |r: [f32; 2]| r[0].is_finite() && r[1].is_finite() && 0.0 < r[0] && r[0] <= r[1];
        if !(pos(self.step_s)
            && self.step_tolerance_s.is_finite()
            && self.step_tolerance_s >= 0.0
            && pos(self.max_abs_coordinate_m)
            && pos(self.max_distance_m)
            && pos(f64::from(self.max_speed_mps))
            && pos(f64::from(self.max_agent_size_m))
            && range(self.sdc_length_m)
            && range(self.sdc_width_m))
        {
            return Err(FeatureError::BadConfig(
                "validation bounds must be finite and positive, with ordered SDC size ranges"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// What a repair did; [`Repair::reason`] is the label it is counted under.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Repair {
    /// A track repeating an earlier track's id was dropped.
    DuplicateTrack,
    /// An agent with a non-finite value in a valid state was dropped.
    AgentNonFinite,
    /// An agent with a non-positive or implausibly large box was dropped.
    AgentBadSize,
    /// An agent too far from the SDC or too fast was dropped.
    AgentOutOfRange,
    /// A bad SDC state other than the current one was made invalid.
    SdcStateDropped,
    /// A non-finite map point was removed.
    MapPointNonFinite,
    /// A map point too far from the SDC was removed.
    MapPointOutOfRange,
    /// A non-finite, negative or implausible lane speed limit was cleared.
    SpeedLimitCleared,
}

impl Repair {
    /// Every repair, in label order of the module table.
    pub const ALL: [Repair; 8] = [
        Self::DuplicateTrack,
        Self::AgentNonFinite,
        Self::AgentBadSize,
        Self::AgentOutOfRange,
        Self::SdcStateDropped,
        Self::MapPointNonFinite,
        Self::MapPointOutOfRange,
        Self::SpeedLimitCleared,
    ];

    /// The stable label it is counted under (`eval --json`'s `repaired.<reason>`).
    pub fn reason(self) -> &'static str {
        match self {
            Self::DuplicateTrack => "duplicate_track",
            Self::AgentNonFinite => "agent_non_finite",
            Self::AgentBadSize => "agent_bad_size",
            Self::AgentOutOfRange => "agent_out_of_range",
            Self::SdcStateDropped => "sdc_state_dropped",
            Self::MapPointNonFinite => "map_point_non_finite",
            Self::MapPointOutOfRange => "map_point_out_of_range",
            Self::SpeedLimitCleared => "speed_limit_cleared",
        }
    }
}

/// Repairs made to one scenario, counted per [`Repair::reason`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Repairs(BTreeMap<&'static str, u64>);

impl Repairs {
    /// Counts `n` repairs of kind `r`.
    pub fn add(&mut self, r: Repair, n: u64) {
        if n > 0 {
            *self.0.entry(r.reason()).or_default() += n;
        }
    }

    /// How many repairs of kind `r`.
    pub fn get(&self, r: Repair) -> u64 {
        self.0.get(r.reason()).copied().unwrap_or(0)
    }

    /// (reason, count), in reason order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
        self.0.iter().map(|(k, v)| (*k, *v))
    }

    /// True when nothing was repaired.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// All repairs together.
    pub fn total(&self) -> u64 {
        self.0.values().sum()
    }
}

/// A scenario that passed [`validate`]: the original when nothing needed repair, else a
/// repaired copy, with what was repaired. The only input [`super::sample_at`] accepts.
#[derive(Clone, Debug)]
pub struct ValidScenario<'a> {
    scenario: Cow<'a, Scenario>,
    repairs: Repairs,
}

impl ValidScenario<'_> {
    /// The (possibly repaired) scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// What validation repaired.
    pub fn repairs(&self) -> &Repairs {
        &self.repairs
    }
}

/// The state values the features read, all finite.
fn state_finite(s: &ObjectState) -> bool {
    s.center_x().is_finite()
        && s.center_y().is_finite()
        && s.heading().is_finite()
        && s.velocity_x().is_finite()
        && s.velocity_y().is_finite()
        && s.length().is_finite()
        && s.width().is_finite()
}

fn speed(s: &ObjectState) -> f32 {
    s.velocity_x().hypot(s.velocity_y())
}

fn in_range(v: f32, r: [f32; 2]) -> bool {
    r[0] <= v && v <= r[1]
}

/// The checks that need the SDC's current position.
struct Bounds<'a> {
    cfg: &'a ValidationConfig,
    origin: (f64, f64),
}

impl Bounds<'_> {
    fn far(&self, x: f64, y: f64) -> bool {
        // NaN distances compare false: callers test finiteness first.
        (x - self.origin.0).hypot(y - self.origin.1) > self.cfg.max_distance_m
    }

    /// Why a valid agent state is unusable, if it is.
    fn agent_state(&self, s: &ObjectState) -> Option<Repair> {
        let c = self.cfg;
        if !state_finite(s) {
            Some(Repair::AgentNonFinite)
        } else if !(s.length() > 0.0
            && s.width() > 0.0
            && s.length() <= c.max_agent_size_m
            && s.width() <= c.max_agent_size_m)
        {
            Some(Repair::AgentBadSize)
        } else if self.far(s.center_x(), s.center_y()) || speed(s) > c.max_speed_mps {
            Some(Repair::AgentOutOfRange)
        } else {
            None
        }
    }

    /// True when an SDC state other than the current one must be made invalid.
    fn bad_sdc_state(&self, s: &ObjectState) -> bool {
        let c = self.cfg;
        !state_finite(s)
            || !in_range(s.length(), c.sdc_length_m)
            || !in_range(s.width(), c.sdc_width_m)
            || self.far(s.center_x(), s.center_y())
            || speed(s) > c.max_speed_mps
    }

    fn point(&self, p: &MapPoint) -> Option<Repair> {
        let (x, y) = (p.x(), p.y());
        if !x.is_finite() || !y.is_finite() {
            Some(Repair::MapPointNonFinite)
        } else if self.far(x, y) {
            Some(Repair::MapPointOutOfRange)
        } else {
            None
        }
    }

    fn speed_limit_bad(&self, mph: f64) -> bool {
        !(mph.is_finite()
            && mph >= 0.0
            && mph * f64::from(MPH) <= f64::from(self.cfg.max_speed_mps))
    }
}

/// The skips: a scenario that fails one of these is not sampled at all.
fn check_skips(scenario: &Scenario, cfg: &FeatureConfig) -> Result<(usize, usize), FeatureError> {
    let v = &cfg.validation;
    let cur = scenario.current_time_index().max(0) as usize;
    // Config (validation bounds included), SDC index, ragged tracks, enough steps around the
    // current one.
    let sdc = super::raster::check_scenario(scenario, cfg, cur)?;
    let steps = scenario.tracks[sdc].states.len();
    let ts = &scenario.timestamps_seconds;
    if ts.len() != steps {
        return Err(FeatureError::BadTimestamps(format!(
            "{} timestamps for {steps} steps",
            ts.len()
        )));
    }
    for (i, w) in ts.windows(2).enumerate() {
        let d = w[1] - w[0];
        if !(d.is_finite() && (d - v.step_s).abs() <= v.step_tolerance_s) {
            return Err(FeatureError::BadTimestamps(format!(
                "step {i} → {} takes {d} s, expected {} ± {} s",
                i + 1,
                v.step_s,
                v.step_tolerance_s
            )));
        }
    }
    let st = &scenario.tracks[sdc].states[cur];
    if !st.valid() {
        return Err(FeatureError::SdcInvalid(cur));
    }
    if !state_finite(st) {
        return Err(FeatureError::SdcBadState(format!("a non-finite value at step {cur}")));
    }
    if speed(st) > v.max_speed_mps {
        return Err(FeatureError::SdcBadState(format!(
            "speed {} m/s at step {cur}, above {} m/s",
            speed(st),
            v.max_speed_mps
        )));
    }
    if !in_range(st.length(), v.sdc_length_m) || !in_range(st.width(), v.sdc_width_m) {
        return Err(FeatureError::SdcBadSize { length: st.length(), width: st.width() });
    }
    if st.center_x().abs() > v.max_abs_coordinate_m || st.center_y().abs() > v.max_abs_coordinate_m
    {
        return Err(FeatureError::OutOfRange {
            x: st.center_x(),
            y: st.center_y(),
            limit: v.max_abs_coordinate_m,
        });
    }
    Ok((sdc, cur))
}

/// Validates `scenario` (see the module docs): a skip as a [`FeatureError`], or the scenario
/// with its repairs. Linear in the size of the scenario; copies it only when it repairs.
pub fn validate<'a>(
    scenario: &'a Scenario,
    cfg: &FeatureConfig,
) -> Result<ValidScenario<'a>, FeatureError> {
    let (sdc, cur) = check_skips(scenario, cfg)?;
    let st = &scenario.tracks[sdc].states[cur];
    let b = Bounds { cfg: &cfg.validation, origin: (st.center_x(), st.center_y()) };

    // Decide every repair on the borrowed scenario first, so a clean one is never copied.
    let mut drop_tracks: Vec<(usize, Repair)> = Vec::new();
    let mut seen: HashSet<i32> = scenario.tracks[sdc].id.into_iter().collect();
    for (i, t) in scenario.tracks.iter().enumerate() {
        if i == sdc {
            continue;
        }
        if let Some(id) = t.id
            && !seen.insert(id)
        {
            drop_tracks.push((i, Repair::DuplicateTrack));
            continue;
        }
        if let Some(r) = t.states.iter().filter(|s| s.valid()).find_map(|s| b.agent_state(s)) {
            drop_tracks.push((i, r));
        }
    }
    let sdc_states: Vec<usize> = scenario.tracks[sdc]
        .states
        .iter()
        .enumerate()
        .filter(|&(i, s)| i != cur && s.valid() && b.bad_sdc_state(s))
        .map(|(i, _)| i)
        .collect();
    let map_bad = scenario.map_features.iter().any(|f| match &f.feature_data {
        Some(FeatureData::Lane(l))
            if l.speed_limit_mph.is_some_and(|mph| b.speed_limit_bad(mph)) =>
        {
            true
        }
        Some(d) => d.points().is_some_and(|pts| pts.iter().any(|p| b.point(p).is_some())),
        None => false,
    });
    let signals_bad = scenario.dynamic_map_states.iter().any(|d| {
        d.lane_states.iter().any(|ls| ls.stop_point.is_some_and(|p| b.point(&p).is_some()))
    });
    if drop_tracks.is_empty() && sdc_states.is_empty() && !map_bad && !signals_bad {
        return Ok(ValidScenario {
            scenario: Cow::Borrowed(scenario),
            repairs: Repairs::default(),
        });
    }

    let mut out = scenario.clone();
    let mut repairs = Repairs::default();
    for &(i, r) in &drop_tracks {
        for s in &mut out.tracks[i].states {
            s.valid = Some(false);
        }
        repairs.add(r, 1);
    }
    for &i in &sdc_states {
        out.tracks[sdc].states[i].valid = Some(false);
    }
    repairs.add(Repair::SdcStateDropped, sdc_states.len() as u64);
    for f in &mut out.map_features {
        let Some(data) = &mut f.feature_data else { continue };
        if let FeatureData::Lane(l) = data
            && l.speed_limit_mph.is_some_and(|mph| b.speed_limit_bad(mph))
        {
            l.speed_limit_mph = None;
            repairs.add(Repair::SpeedLimitCleared, 1);
        }
        if let Some(pts) = data.points_mut() {
            pts.retain(|p| match b.point(p) {
                Some(r) => {
                    repairs.add(r, 1);
                    false
                }
                None => true,
            });
        }
    }
    for d in &mut out.dynamic_map_states {
        for ls in &mut d.lane_states {
            if let Some(r) = ls.stop_point.and_then(|p| b.point(&p)) {
                ls.stop_point = None;
                repairs.add(r, 1);
            }
        }
    }
    Ok(ValidScenario { scenario: Cow::Owned(out), repairs })
}
