//! Hands our [`GpuContext`]'s device to burn, and exposes a burn tensor's storage as a wgpu
//! buffer binding, so network outputs feed our WGSL kernels with no copy through the CPU.
//!
//! Rules learned the hard way (see `shared/reference/BURN-WGPU-NOTES.md` §5):
//! - Register a setup once per process: each registration is a new burn runtime.
//! - cubecl pools allocations, so two tensors can live in one `wgpu::Buffer`. Declare every
//!   storage binding that may alias a burn buffer `read_write`, or wgpu rejects the bind group
//!   for conflicting usages.
//! - Call [`burn::tensor::Device::sync`] before submitting our own work on the shared queue, so
//!   burn's pending writes land first.

use std::num::NonZeroU64;

use burn::backend::wgpu::{WgpuResource, WgpuSetup};
use burn::tensor::{Device, Tensor};

use super::context::GpuContext;

/// The cubecl server type behind burn's wgpu backend (WGSL compiler chosen at run time).
type Server = cubecl::wgpu::WgpuServer<cubecl::wgpu::AutoCompiler>;

/// Why burn could not take our device or hand out a buffer.
#[derive(Debug, thiserror::Error)]
pub enum BurnInteropError {
    /// burn refused the setup (already registered, missing features, ...).
    #[error("burn could not use the shared wgpu device: {0}")]
    Init(String),
    /// The tensor does not live on burn's wgpu backend (e.g. it is an ndarray tensor).
    #[error("tensor is not a burn-wgpu tensor: {0}")]
    NotWgpu(String),
    /// cubecl could not resolve the tensor's storage.
    #[error("cannot resolve the tensor's wgpu buffer: {0}")]
    Resource(String),
}

/// A burn device running on the same `wgpu::Device` and queue as `ctx`. Call once per
/// process and clone the result.
pub fn burn_device(ctx: &GpuContext) -> Result<Device, BurnInteropError> {
    let setup = WgpuSetup {
        instance: ctx.instance.clone(),
        adapter: ctx.adapter.clone(),
        device: ctx.device.clone(),
        queue: ctx.queue.clone(),
        backend: ctx.info.backend,
    };
    Device::wgpu_options().setup(setup).init().map_err(|e| BurnInteropError::Init(format!("{e:?}")))
}

/// A burn tensor's storage, viewed as a wgpu buffer range. Keep it alive while a kernel that
/// binds it is in flight: it holds cubecl's handle, so the pool cannot reuse the memory.
pub struct TensorBuffer {
    resource: cubecl_runtime::storage::ManagedResource<WgpuResource>,
    /// Bytes of the tensor's elements (the resource may be larger).
    bytes: u64,
}

impl TensorBuffer {
    /// The underlying buffer.
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.resource.resource().buffer
    }

    /// Offset of the first element in [`Self::buffer`], bytes.
    pub fn offset(&self) -> u64 {
        self.resource.resource().offset
    }

    /// A binding of exactly the tensor's elements.
    pub fn binding(&self) -> wgpu::BufferBinding<'_> {
        wgpu::BufferBinding {
            buffer: self.buffer(),
            offset: self.offset(),
            size: NonZeroU64::new(self.bytes),
        }
    }
}

/// The wgpu buffer behind a contiguous f32 tensor on burn's wgpu backend.
///
/// The tensor must be contiguous (freshly computed tensors are; call `.contiguous()`-like ops
/// such as `+ 0.0` after transposes) so that its elements are one dense range.
pub fn tensor_buffer<const D: usize>(tensor: &Tensor<D>) -> Result<TensorBuffer, BurnInteropError> {
    let elements = tensor.shape().num_elements() as u64;
    let prim = tensor
        .clone()
        .try_into_primitive::<burn::backend::Wgpu>()
        .map_err(|e| BurnInteropError::NotWgpu(format!("{e:?}")))?;
    let resource = prim
        .client
        .get_resource::<Server>(prim.handle.clone())
        .map_err(|e| BurnInteropError::Resource(format!("{e:?}")))?;
    Ok(TensorBuffer { resource, bytes: elements * 4 })
}
