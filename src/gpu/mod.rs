//! GPU plumbing shared by every kernel of the crate: the one wgpu device of the process
//! ([`context`]), its hand-off to burn ([`burn_interop`]), buffer and pipeline helpers
//! ([`buffers`]), and the count of bytes moved between host and device ([`transfers`]). The refiner's kernels live with the refiner ([`crate::refine::gpu`]); this
//! module knows nothing about them.

pub mod buffers;
pub mod burn_interop;
pub mod context;
pub mod transfers;

pub use context::{GpuContext, GpuError, GpuOptions, GpuRunError};
pub use transfers::{TransferBytes, TransferCounter};
