//! Fixtures shared by the test binaries (`tests/cpu`, `tests/gpu`): the real WOMD data, burn's
//! process-wide random generator, refiner problems and hand-made scenarios. Each binary uses a
//! different subset, so unused items are expected.
#![allow(dead_code, reason = "each test binary uses a different subset")]

pub mod refine;
pub mod rng;
pub mod scenes;
pub mod womd;
