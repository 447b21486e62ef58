//! # opgp
//!
//! OPGP, the Occupancy Prediction-Guided Neural Planner (Liu, Huang, Lv, ITSC 2023), for the
//! Waymo Open Motion Dataset, in Rust.
//!
//! - [`womd`]: WOMD `Scenario` protobufs, CRC-checked streaming TFRecord I/O.
//! - [`gpu`]: the one wgpu device of the process, shared with burn.
//! - [`compute`]: which device runs the network and the refiner.
//!
//! See `DESIGN.md` in the repository for the data flow and the stage-2 math.

pub mod compute;
pub mod gpu;
pub mod womd;
