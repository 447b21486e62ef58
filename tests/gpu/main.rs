//! Every WGSL and burn-wgpu test in one binary, on the software adapter (lavapipe) where no
//! GPU exists: burn on our device, kernels against their CPU twins. `OPGP_REQUIRE_GPU=1`
//! turns a missing adapter into a failure instead of a skip.

#[path = "../common/mod.rs"]
mod common;

mod gpu;
mod gpu_model;
mod gpu_refine;
mod gpu_stage2;
