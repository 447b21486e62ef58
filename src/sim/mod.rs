//! Closed-loop simulation for `opgp eval --closed-loop` (Waymax-style): from a scenario's
//! current step the scene is stepped at 10 Hz, the ego driven by the log or by a tracker that
//! follows a planner's plans, the other agents replaying the log or following their logged
//! paths with reactive IDM speed control.
//!
//! - [`config`]: every number (IDM per class, tracker limits, metric thresholds) with its
//!   source.
//! - [`geometry`]: arc-length polylines, projection, segment intersection.
//! - [`idm`]: the intelligent driver model.
//! - [`agents`]: how each agent moves (log replay, or logged path + IDM), and what is ahead.
//! - [`tracker`]: the ego's kinematic unicycle tracker with acceleration and curvature limits.
//! - [`world`]: [`Scene`] (a log, its horizon, every agent's model) and [`Rollout`] (one ego
//!   driver's simulation of it).
//! - [`metrics`]: overlap, off-road, off-route, red light, progress, kinematic
//!   infeasibility, log divergence and comfort of a rollout.
//!
//! The evaluation loop (replanning with stage 1 and stage 2, batches in lockstep, exact
//! accumulators, the report) lives in [`crate::eval::closed_loop`].

pub mod agents;
pub mod config;
pub mod geometry;
pub mod idm;
pub mod metrics;
pub mod tracker;
pub mod world;

pub use config::{AgentConfig, AgentMode, IdmParams, MetricConfig, SIM_DT_S, TrackerConfig};
pub use metrics::{RolloutMetrics, SceneGeometry, score};
pub use world::{Driver, Rollout, Scene};
