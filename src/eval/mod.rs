//! `opgp eval`: stage 1 and stage 2 over a dataset, the paper's Table I and Table II, sharded
//! and mergeable.
//!
//! - [`stage1`]: the [`Stage1`] trait the network implements (occupancy, k plans, scores per
//!   sample), and [`ConstantVelocity`], a network-free baseline used as reference and in tests.
//! - [`stage2`]: samples + stage-1 output → [`crate::refine::RefineBatch`] (the chosen plan,
//!   reference route, ego state, predicted and current occupancy) → the refiner;
//!   [`stage2_device`]: the same on the GPU from the network's buffers in place.
//! - [`accumulate`]: [`EvalAccumulator`], exact under merge (integer counts, fixed-point
//!   moments from [`exact`], bucketed PR-AUC), so N merged shards give bit-identical numbers
//!   to one run, intervals included.
//! - [`report`]: the JSON object (`planning.vanilla_il`, `planning.opgp`, `occupancy`, …) and
//!   Markdown tables next to the paper's numbers.
//! - [`picture`]: a scene with its network plans, refined plan and logged future (PNG).
//! - [`compare`]: `--compare`: the paper's baselines (DIM, occupancy only, constant
//!   velocity) and OPGP's ablations (no flow warp, no safety term, oracle occupancy) on the
//!   same scenes in one run, paired against Vanilla-IL.
//! - [`closed_loop`]: `--closed-loop`: the scene simulated at 10 Hz with reactive agents
//!   ([`crate::sim`]), the ego replanning from the simulated scene; Waymax-style metrics.
//! - [`run`]: [`evaluate`] streams TFRecord files or a sample cache in batches, selects a
//!   [`shard`], writes [`partial`] results atomically after every batch and resumes from them;
//!   [`merge_partials`] adds shards up.
//!
//! - [`selection`]: which of the k network plans is "the plan" ([`PlanSelection`]).
//!
//! "Vanilla-IL" is the chosen network plan without refinement and "OPGP" the refined
//! plan, both scored on the same scenes (OPGP-REFERENCE.md §8).

pub mod accumulate;
pub mod closed_loop;
pub mod compare;
pub mod config;
pub mod exact;
pub mod network;
pub mod partial;
pub mod picture;
pub mod report;
pub mod run;
pub mod selection;
pub mod shard;
pub mod stage1;
pub mod stage2;
pub mod stage2_device;

pub use accumulate::{EvalAccumulator, ExactPlanning, OccupancyTable};
pub use compare::{CompareModels, CompareOptions, CompareReport, compare};
pub use config::EvalConfig;
pub use network::{BUNDLED_DIM_MODEL, BUNDLED_MODEL, BUNDLED_OCCUPANCY_ONLY_MODEL, NetworkStage1};
pub use partial::{Partial, merge_partials};
pub use report::{EvalReport, PlanningRow, TimingsReport};
pub use run::{EvalInput, EvalOptions, EvalOutcome, evaluate};
pub use selection::PlanSelection;
pub use shard::ShardSpec;
pub use stage1::{ConstantVelocity, Stage1, Stage1Output, predict_checked};
pub use stage2::{Stage2Batch, Stage2Scene, build_refine_batch};

use thiserror::Error;

/// Why an evaluation could not run or go on. Per-scene problems (a corrupt record, a scene
/// without a route) are not errors: they are counted in [`EvalAccumulator::skipped`].
#[derive(Debug, Error)]
pub enum EvalError {
    /// Ctrl-C or SIGTERM after a batch: its partial result was saved; a rerun resumes.
    #[error(transparent)]
    Interrupted(#[from] crate::interrupt::Interrupted),
    /// Stage 1 (the network) failed on a batch.
    #[error("stage 1 ({model}) failed: {source}")]
    Stage1 {
        /// [`Stage1::name`].
        model: String,
        /// The cause.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Stage 1 returned arrays of the wrong size.
    #[error("stage 1 output: {0}")]
    Shape(String),
    /// The refiner failed (GPU error, bad shapes).
    #[error(transparent)]
    Refine(#[from] crate::refine::RefineError),
    /// The network's buffers could not be handed to stage 2 on the device.
    #[error("stage 2 on the device")]
    Device(#[from] crate::gpu::burn_interop::BurnInteropError),
    /// Reading TFRecord input failed beyond a skippable record.
    #[error(transparent)]
    Input(#[from] crate::womd::tfrecord::TfRecordError),
    /// Opening a sample cache failed.
    #[error(transparent)]
    Cache(#[from] crate::cache::CacheError),
    /// The feature config is unusable.
    #[error("feature config")]
    Features(#[source] crate::features::FeatureError),
    /// A configuration or option is unusable (grid not the network's, bad shard, …).
    #[error("eval config: {0}")]
    Config(String),
    /// Partial results that cannot be used (another format, other settings).
    #[error("{path}: {reason}")]
    Partial {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or writing a partial result (or its folder) failed.
    #[error("{path}")]
    PartialIo {
        /// The file or folder.
        path: std::path::PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A partial result is not valid JSON of this format.
    #[error("{path}: not an opgp partial result")]
    PartialJson {
        /// The file.
        path: std::path::PathBuf,
        /// serde's error.
        #[source]
        source: serde_json::Error,
    },
    /// Partial results that cannot be merged (different settings, the same shard twice).
    #[error("cannot merge: {0}")]
    Merge(String),
}

impl EvalError {
    /// Wraps any error of a stage-1 implementation.
    pub fn stage1(
        model: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        Self::Stage1 { model: model.into(), source: source.into() }
    }
}
