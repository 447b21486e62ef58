//! GPU plumbing: the shared wgpu device ([`context`]) and its hand-off to burn
//! ([`burn_interop`]).

pub mod burn_interop;
pub mod context;

pub use context::{GpuContext, GpuError, GpuOptions};
