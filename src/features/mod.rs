//! Scenario → network inputs and targets.
//!
//! Everything is expressed in one frame: the SDC's pose at the scenario's current step
//! (`current_time_index`, 10 in WOMD), see [`frame`]. From there:
//!
//! - [`validation`]: the one check every scenario passes first (10 Hz timestamps, finite and
//!   bounded values, positive sizes, a valid SDC): a counted skip or a counted repair;
//! - [`raster`]: Waymo-exact box-sampling rasteriser (occupancy, backward flow, ego masks) and
//!   the road-graph raster;
//! - [`vectors`]: agent histories, the SDC's route lanes and nearby crosswalks as vectors;
//! - [`boxes`]: the other agents' logged future boxes (the box collision rule);
//! - [`route`]: the SDC's reference route (cubic spline through the lane graph, 0.1 m stations);
//! - [`sample`]: [`Sample`], the struct the network, the refiner and the cache share.
//!
//! Every number lives in [`FeatureConfig`] ([`config`]), with presets [`FeatureConfig::opgp`]
//! and [`FeatureConfig::challenge`].

pub mod boxes;
pub mod config;
pub mod error;
pub mod frame;
pub mod lanes;
pub mod raster;
pub mod roadgraph;
pub mod route;
pub mod sample;
pub mod spline;
pub mod validation;
pub mod vectors;

pub use boxes::FutureBoxes;
pub use config::{FeatureConfig, GridConfig, RouteConfig, VectorConfig};
pub use error::FeatureError;
pub use frame::EgoFrame;
pub use raster::{AgentRaster, BitPlanes, FlowPlanes};
pub use route::RefRoute;
pub use sample::{
    Sample, ScenarioSamples, anchor_steps, build_sample, sample_at, scenario_samples,
};
pub use validation::{Repair, Repairs, ValidScenario, ValidationConfig, validate};
