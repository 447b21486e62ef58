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

use burn::backend::wgpu::{CubeTensor, WgpuResource, WgpuSetup};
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
    /// Waiting for burn's pending work failed.
    #[error("burn's device did not finish its work: {0}")]
    Sync(String),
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
    /// The (dense) tensor whose storage `resource` is: a copy where the original was strided.
    _tensor: CubeTensor,
    /// Bytes of the tensor's elements (the resource may be larger).
    bytes: u64,
}

/// The cubecl tensor behind a burn-wgpu tensor (with `gpu-fast`, fusion's pending work is
/// flushed to get it).
fn cube_tensor<const D: usize>(tensor: &Tensor<D>) -> Result<CubeTensor, BurnInteropError> {
    let prim = tensor
        .clone()
        .try_into_primitive::<burn::backend::Wgpu>()
        .map_err(|e| BurnInteropError::NotWgpu(format!("{e:?}")))?;
    #[cfg(feature = "gpu-fast")]
    let prim = prim.client.clone().resolve_tensor_float::<burn::backend::wgpu::CubeBackend>(prim);
    Ok(prim)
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

/// The wgpu buffer behind an f32 tensor on burn's wgpu backend, its elements as one dense
/// row-major range. A strided tensor (a `narrow`, a permutation) is first copied into a dense
/// one on the device (`into_contiguous`, no host transfer), which the returned buffer keeps
/// alive.
pub fn tensor_buffer<const D: usize>(tensor: &Tensor<D>) -> Result<TensorBuffer, BurnInteropError> {
    let elements = tensor.shape().num_elements() as u64;
    let mut prim = cube_tensor(tensor)?;
    if prim.dtype != burn::tensor::DType::F32 {
        return Err(BurnInteropError::NotWgpu(format!("{:?} tensor, expected f32", prim.dtype)));
    }
    if !(prim.is_contiguous() && prim.is_contiguous_buffer()) {
        prim = burn_cubecl::kernel::into_contiguous(prim);
    }
    let resource = prim
        .client
        .get_resource::<Server>(prim.handle.clone())
        .map_err(|e| BurnInteropError::Resource(format!("{e:?}")))?;
    Ok(TensorBuffer { resource, _tensor: prim, bytes: elements * 4 })
}

/// Whether burn's kernel fusion and autotuning are compiled in (the `gpu-fast` feature).
pub const FUSION_AND_AUTOTUNE: bool = cfg!(feature = "gpu-fast");
