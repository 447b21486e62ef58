//! Why a scenario could not be turned into a sample.

use thiserror::Error;

/// A scenario that cannot be featurised. Each variant names what is missing, so that
/// `opgp preprocess` can count failures by reason.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FeatureError {
    /// `sdc_track_index` is missing or out of range.
    #[error("sdc_track_index {0:?} does not name a track")]
    NoSdc(Option<i32>),
    /// The anchor (current) step is outside the tracks, or leaves too few steps around it.
    #[error(
        "anchor step {step} needs {need_before} steps before and {need_after} after; tracks have {len} states"
    )]
    ShortScenario {
        /// Anchor step.
        step: usize,
        /// Steps needed before it (history).
        need_before: usize,
        /// Steps needed after it (future).
        need_after: usize,
        /// States per track.
        len: usize,
    },
    /// The SDC has no valid state at the anchor step, so there is no frame.
    #[error("the SDC is not valid at step {0}")]
    SdcInvalid(usize),
    /// Tracks disagree on the number of states.
    #[error("track {track} has {got} states, expected {expected}")]
    RaggedTracks {
        /// Track index.
        track: usize,
        /// Its state count.
        got: usize,
        /// The SDC's state count.
        expected: usize,
    },
    /// No lane of the map is near the SDC with a consistent heading.
    #[error("no route: {0}")]
    NoRoute(String),
    /// The timestamps are missing, one per step is not what they are, or a step is not
    /// 10 Hz within the tolerance ([`super::validation::ValidationConfig`]).
    #[error("timestamps: {0}")]
    BadTimestamps(String),
    /// The SDC's current state has a non-finite value or an implausible speed.
    #[error("the SDC's current state: {0}")]
    SdcBadState(String),
    /// The SDC's current box is outside the plausible size ranges.
    #[error("the SDC's current box is {length} x {width} m, outside the plausible sizes")]
    SdcBadSize {
        /// Length, m.
        length: f32,
        /// Width, m.
        width: f32,
    },
    /// The SDC's current position is too far from the origin for f32 grid arithmetic.
    #[error("the SDC is at ({x}, {y}) m, beyond ±{limit} m")]
    OutOfRange {
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// The bound, m.
        limit: f64,
    },
    /// A configuration value makes no sense (e.g. zero grid size).
    #[error("bad feature config: {0}")]
    BadConfig(String),
}

impl FeatureError {
    /// A short stable label for counting failures by reason.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::NoSdc(_) => "no_sdc",
            Self::ShortScenario { .. } => "short_scenario",
            Self::SdcInvalid(_) => "sdc_invalid",
            Self::RaggedTracks { .. } => "ragged_tracks",
            Self::NoRoute(_) => "no_route",
            Self::BadTimestamps(_) => "bad_timestamps",
            Self::SdcBadState(_) => "sdc_bad_state",
            Self::SdcBadSize { .. } => "sdc_bad_size",
            Self::OutOfRange { .. } => "coordinates_out_of_range",
            Self::BadConfig(_) => "bad_config",
        }
    }
}
