//! # opgp
//!
//! OPGP, the Occupancy Prediction-Guided Neural Planner (Liu, Huang, Lv, ITSC 2023), for the
//! Waymo Open Motion Dataset, in Rust.
//!
//! - [`womd`]: WOMD `Scenario` protobufs, CRC-checked streaming TFRecord I/O.
//! - [`gpu`]: the one wgpu device of the process, shared with burn.
//! - [`compute`]: which device runs the network and the refiner.
//! - [`eval`]: stage 1 → stage 2 over a dataset: Table I and Table II, sharded and mergeable.
//! - [`features`]: scenario validation (a counted skip or repair per violation), ego frame,
//!   Waymo-exact rasters, vectors, reference route, the [`features::Sample`].
//! - [`model`]: stage 1, the occupancy-prediction and planning network (burn).
//! - [`metrics`]: Waymo's occupancy metrics (mergeable across shards) and planning metrics.
//! - [`atomic_file`]: files that appear whole or not at all (temp file, sync, rename).
//! - [`cache`]: compact sample shards on disk (`opgp preprocess`), read back with mmap.
//! - [`refine`]: stage 2, the occupancy-guided Frenet refiner (batched Gauss-Newton; WGSL
//!   kernels with CPU twins).
//! - [`render`]: PNG pictures of scenes.
//! - [`shapes`]: the grid, plan and class constants every stage agrees on.
//! - [`sim`]: the closed-loop simulator (IDM sim agents, the ego's plan tracker, Waymax-style
//!   metrics) behind `opgp eval --closed-loop`.
//! - [`synth`]: the synthetic WOMD-format scenario generator (`opgp synth`).
//! - [`train`]: `opgp train` (AdamW, cosine warm restarts, checkpoints, resume).
//!
//! See `DESIGN.md` in the repository for the data flow and the stage-2 math.

pub mod atomic_file;
pub mod cache;
pub mod compute;
pub mod eval;
pub mod features;
pub mod gpu;
pub mod interrupt;
pub mod metrics;
pub mod model;
pub mod out_lock;
pub mod refine;
pub mod render;
pub mod rng;
pub mod shapes;
pub mod sim;
pub mod synth;
pub mod train;
pub mod womd;
