//! GPU plumbing: the shared wgpu device ([`context`]), its hand-off to burn
//! ([`burn_interop`]), the WGSL sources ([`shaders`]), their `Pod` mirrors ([`layout`]) and the
//! host side of each refiner kernel ([`kernels`]).

pub mod burn_interop;
pub mod context;
pub mod kernels;
pub mod layout;
pub mod shaders;

pub use context::{GpuContext, GpuError, GpuOptions, GpuRunError};
