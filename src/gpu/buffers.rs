//! Buffer and pipeline helpers shared by every WGSL kernel of the crate: storage and uniform
//! buffers, compute pipelines with explicit layouts, bind groups, validation scopes, and the
//! one readback of a submission. Nothing here knows what the kernels compute.
//!
//! Every storage binding is `read_write`: burn packs tensors into shared buffers, and wgpu
//! refuses a buffer bound read-only and read-write in one dispatch.
//!
//! Every byte written from the host ([`upload`], [`uniform`], [`Reusable::write`]) and read
//! back ([`submit_and_read`]) is counted on the context's [`super::TransferCounter`].

use wgpu::util::DeviceExt;

use super::{GpuContext, GpuRunError};

/// Most workgroups per dispatch dimension (WebGPU default, lavapipe's limit).
pub const MAX_WORKGROUPS_PER_DIM: u32 = 65_535;

/// A read-write storage binding visible to compute.
pub fn storage_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only: false },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// A uniform binding visible to compute.
pub fn uniform_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// A compute pipeline (entry point `main`) with its explicit bind-group layout: a uniform at
/// binding 0 and `n_storage` storage buffers at 1..=n_storage.
pub fn make_pipeline(
    device: &wgpu::Device,
    label: &str,
    source: &str,
    n_storage: u32,
) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
    let mut entries = vec![uniform_entry(0)];
    entries.extend((1..=n_storage).map(storage_entry));
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(label),
        entries: &entries,
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: Some(&pl),
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    (pipeline, layout)
}

/// Usage of every storage buffer here: bound by kernels, written by the queue, copied out.
const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// A storage buffer initialised with `data` (at least 16 bytes, so empty inputs still bind).
pub fn upload<T: bytemuck::Pod>(ctx: &GpuContext, label: &str, data: &[T]) -> wgpu::Buffer {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    let mut padded;
    let contents = if bytes.len() < 16 || !bytes.len().is_multiple_of(4) {
        padded = bytes.to_vec();
        padded.resize(bytes.len().max(16).next_multiple_of(4), 0);
        &padded[..]
    } else {
        bytes
    };
    ctx.transfers.to_device(contents.len() as u64);
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents,
        usage: STORAGE,
    })
}

/// A uniform buffer holding `value`.
pub fn uniform<T: bytemuck::Pod>(ctx: &GpuContext, label: &str, value: &T) -> wgpu::Buffer {
    ctx.transfers.to_device(std::mem::size_of::<T>() as u64);
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(value),
        usage: wgpu::BufferUsages::UNIFORM,
    })
}

/// An uninitialised storage buffer of `bytes` (at least 16) that can be copied from and to.
pub fn output(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(4),
        usage: STORAGE,
        mapped_at_creation: false,
    })
}

/// A bind group whose binding `i` is `resources[i]`: every kernel binds its uniform at 0 and
/// its storage buffers in order after it (the convention of `shaders/`).
pub fn bind_group(
    device: &wgpu::Device,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    resources: &[wgpu::BindingResource<'_>],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = resources
        .iter()
        .enumerate()
        .map(|(i, r)| wgpu::BindGroupEntry { binding: i as u32, resource: r.clone() })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

/// A storage buffer reused across calls: grown (reallocated) only when a call needs more.
#[derive(Debug, Default)]
pub struct Reusable {
    buffer: Option<wgpu::Buffer>,
}

impl Reusable {
    /// The buffer, at least `bytes` long (its contents are unspecified).
    pub fn get(&mut self, device: &wgpu::Device, label: &str, bytes: u64) -> &wgpu::Buffer {
        let need = bytes.max(16).next_multiple_of(4);
        if self.buffer.as_ref().is_none_or(|b| b.size() < need) {
            self.buffer = Some(output(device, label, need));
        }
        self.buffer.get_or_insert_with(|| output(device, label, need))
    }

    /// The buffer holding `data` at offset 0 (grown if needed, then written by the queue).
    pub fn write<T: bytemuck::Pod>(
        &mut self,
        ctx: &GpuContext,
        label: &str,
        data: &[T],
    ) -> &wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.get(&ctx.device, label, bytes.len() as u64);
        ctx.transfers.to_device(bytes.len().next_multiple_of(4) as u64);
        if bytes.len().is_multiple_of(4) {
            ctx.queue.write_buffer(buf, 0, bytes);
        } else {
            let mut padded = bytes.to_vec();
            padded.resize(bytes.len().next_multiple_of(4), 0);
            ctx.queue.write_buffer(buf, 0, &padded);
        }
        buf
    }
}

/// Records copies of `sources` (buffer, bytes) into one staging buffer, submits `encoder`,
/// waits, and returns each source's bytes: the one readback of a run.
pub fn submit_and_read(
    ctx: &GpuContext,
    mut encoder: wgpu::CommandEncoder,
    sources: &[(&wgpu::Buffer, u64)],
) -> Result<Vec<Vec<u8>>, GpuRunError> {
    let total: u64 = sources.iter().map(|(_, n)| n.next_multiple_of(4)).sum::<u64>().max(4);
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("opgp.readback"),
        size: total,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut offset = 0;
    for (buf, n) in sources {
        if *n > 0 {
            encoder.copy_buffer_to_buffer(buf, 0, &staging, offset, *n);
        }
        offset += n.next_multiple_of(4);
    }
    ctx.queue.submit([encoder.finish()]);
    ctx.transfers.from_device(total);
    let slice = staging.slice(..);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map_err(GpuRunError::Poll)?;
    rx.recv().map_err(GpuRunError::MapDropped)?.map_err(GpuRunError::Map)?;
    let view = slice.get_mapped_range().map_err(GpuRunError::MappedRange)?;
    let mut out = Vec::with_capacity(sources.len());
    let mut offset = 0usize;
    for (_, n) in sources {
        out.push(view[offset..offset + *n as usize].to_vec());
        offset += n.next_multiple_of(4) as usize;
    }
    drop(view);
    staging.unmap();
    Ok(out)
}

/// Runs `f` inside a validation error scope; a validation error becomes
/// [`GpuRunError::Validation`], converted by `E::from`.
pub fn validated<T, E: From<GpuRunError>>(
    ctx: &GpuContext,
    what: &str,
    f: impl FnOnce() -> Result<T, E>,
) -> Result<T, E> {
    let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(E::from(GpuRunError::Validation { what: what.to_string(), source: e }));
    }
    out
}

/// Largest storage binding of the device, bytes.
pub fn max_binding(ctx: &GpuContext) -> u64 {
    ctx.device.limits().max_storage_buffer_binding_size
}

/// Workgroups for `n` invocations of `wg_size` each along one dimension, or `None` past the
/// per-dimension limit.
pub fn workgroups(n: u64, wg_size: u32) -> Option<u32> {
    let g = n.div_ceil(u64::from(wg_size));
    u32::try_from(g).ok().filter(|&g| g <= MAX_WORKGROUPS_PER_DIM)
}
