//! Every CPU test in one binary (each test binary links burn and wgpu, which costs minutes on
//! two cores): I/O, features, metrics, cache, synth, the refiner's CPU twins, the network,
//! training, evaluation and the CLI. Real-data tests skip where `../shared/womd` is absent.
#![allow(
    deprecated,
    reason = "burn 0.22 deprecates Device::ndarray for flex; the backend tests compare the two"
)]

#[path = "../common/mod.rs"]
mod common;

mod cache;
mod cli;
mod closed_loop;
mod compare;
mod cpu_backends;
mod edges;
mod eval;
mod features;
mod hostile;
mod kill;
mod model;
mod occupancy_metrics;
mod planning_metrics;
mod refine;
mod route_frame;
mod score_context;
mod selection;
mod stats;
mod synth;
mod train;
mod validation;
mod womd_io;
