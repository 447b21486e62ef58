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
            Self::BadConfig(_) => "bad_config",
        }
    }
}
