//! Host side of the refiner kernels: pipelines, bind groups, dispatch, readback.
//!
//! [`RefineKernels::run`] records the whole refinement of a batch in one command buffer
//! (gather and cost per chunk of problems, then Gauss-Newton over all of them), submits it
//! once and reads the results back once. The occupancy and c_ogm buffers are chunked by
//! problems so that no binding exceeds `max_storage_buffer_binding_size` (128 MiB on
//! lavapipe, about 100 problems of occupancy); a batch whose per-problem outputs would exceed
//! it too is split into several submissions. Every storage binding is `read_write` (burn
//! packs tensors into shared buffers, and wgpu refuses mixed read-only/read-write use).

pub mod frenet_gather;
pub mod gauss_newton;
pub mod occupancy_cost;

pub use frenet_gather::FrenetGatherKernel;
pub use gauss_newton::GaussNewtonKernel;
pub use occupancy_cost::OccupancyCostKernel;

use wgpu::util::DeviceExt;

use crate::gpu::layout::{GnProblem, GnSummary, WG_SIZE};
use crate::gpu::shaders::ShaderId;
use crate::gpu::{GpuContext, GpuRunError};
use crate::refine::{N_VARS, RefineError, RefinerConfig};
use crate::shapes::{CURRENT_LEN, N_FRAMES, N_STEPS, OCCUPANCY_LEN};

/// Most workgroups per dispatch dimension (WebGPU default, lavapipe's limit).
pub const MAX_WORKGROUPS_PER_DIM: u32 = 65_535;

pub(crate) fn storage_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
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

pub(crate) fn uniform_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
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

/// A compute pipeline with its explicit bind-group layout (uniform at 0, `n_storage` storage
/// buffers at 1..).
pub(crate) fn make_pipeline(
    device: &wgpu::Device,
    id: ShaderId,
    n_storage: u32,
) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
    let mut entries = vec![uniform_entry(0)];
    entries.extend((1..=n_storage).map(storage_entry));
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(id.label()),
        entries: &entries,
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(id.label()),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let desc = wgpu::ShaderModuleDescriptor {
        label: Some(id.label()),
        source: wgpu::ShaderSource::Wgsl(id.source().into()),
    };
    let module = device.create_shader_module(desc);
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(id.label()),
        layout: Some(&pl),
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    (pipeline, layout)
}

/// A storage buffer initialised with `data` (at least 16 bytes, so empty inputs still bind).
pub(crate) fn upload<T: bytemuck::Pod>(
    device: &wgpu::Device,
    label: &str,
    data: &[T],
) -> wgpu::Buffer {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    let padded;
    let contents = if bytes.len() < 16 {
        padded = {
            let mut v = bytes.to_vec();
            v.resize(16, 0);
            v
        };
        &padded[..]
    } else {
        bytes
    };
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents,
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
    })
}

/// A uniform buffer holding `value`.
pub(crate) fn uniform<T: bytemuck::Pod>(
    device: &wgpu::Device,
    label: &str,
    value: &T,
) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(value),
        usage: wgpu::BufferUsages::UNIFORM,
    })
}

/// A bind group whose binding `i` is `resources[i]`: every kernel binds its uniform at 0 and
/// its storage buffers in order after it (the WGSL convention of `shaders/`).
pub(crate) fn bind_group(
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

/// An uninitialised storage buffer of `bytes` (≥ 16) that can be copied from.
pub(crate) fn output(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(4),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Records copies of `sources` (buffer, bytes) into one staging buffer, submits `encoder`,
/// waits, and returns each source's bytes. This is the one readback of a run.
pub(crate) fn submit_and_read(
    ctx: &GpuContext,
    mut encoder: wgpu::CommandEncoder,
    sources: &[(&wgpu::Buffer, u64)],
) -> Result<Vec<Vec<u8>>, RefineError> {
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
    let slice = staging.slice(..);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| RefineError::Gpu(GpuRunError::Poll(e)))?;
    rx.recv()
        .map_err(|e| RefineError::Gpu(GpuRunError::MapDropped(e)))?
        .map_err(|e| RefineError::Gpu(GpuRunError::Map(e)))?;
    let view =
        slice.get_mapped_range().map_err(|e| RefineError::Gpu(GpuRunError::MappedRange(e)))?;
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

/// Runs `f` inside a validation error scope; a validation error becomes [`RefineError::Gpu`].
pub(crate) fn validated<T>(
    ctx: &GpuContext,
    what: &str,
    f: impl FnOnce() -> Result<T, RefineError>,
) -> Result<T, RefineError> {
    let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(RefineError::Gpu(GpuRunError::Validation {
            what: what.to_string(),
            source: e,
        }));
    }
    out
}

/// Largest storage binding of the device, bytes.
pub fn max_binding(ctx: &GpuContext) -> u64 {
    ctx.device.limits().max_storage_buffer_binding_size
}

/// Problems per occupancy chunk: the most whose occupancy and c_ogm each fit one binding.
pub fn gather_chunk(ctx: &GpuContext, cfg: &RefinerConfig) -> usize {
    let per = (OCCUPANCY_LEN * 4)
        .max(N_FRAMES * cfg.n_stations as usize * cfg.n_lateral as usize * 4) as u64;
    (max_binding(ctx) / per).clamp(1, u64::from(MAX_WORKGROUPS_PER_DIM)) as usize
}

/// Host inputs of one batch (see `refine::batch::prepare`).
#[derive(Clone, Copy, Debug)]
pub struct GpuInputs<'a> {
    /// `[B][S]` (x, y, t_x, t_y).
    pub geometry: &'a [[f32; 4]],
    /// `[B][4][5][128][128]`.
    pub occupancy: &'a [f32],
    /// `[B][3][128][128]`.
    pub current: &'a [f32],
    /// `[B]`.
    pub problems: &'a [GnProblem],
    /// `[B][50]` (ŝ, d̂).
    pub targets: &'a [[f32; 2]],
    /// `[B][100]`.
    pub u_init: &'a [f32],
}

/// Results of one batch.
#[derive(Clone, Debug, Default)]
pub struct GpuOutputs {
    /// `[B][100]` solved (ṡ, ḋ).
    pub u: Vec<f32>,
    /// `[B]` per-problem summary.
    pub summary: Vec<GnSummary>,
    /// GPU time of (frenet_gather, occupancy_cost, gauss_newton) in seconds, summed over chunks,
    /// when the device has `TIMESTAMP_QUERY`.
    pub kernel_s: Option<[f64; 3]>,
}

/// Timestamp queries of one submission: two per pass, grouped by kernel.
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    kinds: Vec<usize>,
}

impl Timestamps {
    fn new(ctx: &GpuContext, passes: usize) -> Option<Self> {
        if !ctx.device.features().contains(wgpu::Features::TIMESTAMP_QUERY) || passes == 0 {
            return None;
        }
        let count = (2 * passes) as u32;
        let set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("opgp.timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("opgp.timestamps.resolve"),
            size: u64::from(count) * 8,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(Self { set, resolve, kinds: Vec::with_capacity(passes) })
    }

    /// The timestamp writes of the next pass, which runs kernel `kind`.
    fn next(&mut self, kind: usize) -> wgpu::ComputePassTimestampWrites<'_> {
        let i = self.kinds.len() as u32;
        self.kinds.push(kind);
        wgpu::ComputePassTimestampWrites {
            query_set: &self.set,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        }
    }

    fn seconds(&self, ctx: &GpuContext, raw: &[u8]) -> [f64; 3] {
        let ticks: &[u64] = bytemuck::cast_slice(raw);
        let period = f64::from(ctx.queue.get_timestamp_period()) * 1e-9;
        let mut out = [0.0; 3];
        for (i, &k) in self.kinds.iter().enumerate() {
            out[k] += ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * period;
        }
        out
    }
}

/// The three refiner pipelines, compiled once per device.
pub struct RefineKernels {
    /// `frenet_gather`.
    pub gather: FrenetGatherKernel,
    /// `occupancy_cost`.
    pub cost: OccupancyCostKernel,
    /// `gauss_newton`.
    pub gn: GaussNewtonKernel,
}

impl RefineKernels {
    /// Compiles the three kernels on `ctx`'s device.
    pub fn new(ctx: &GpuContext) -> Result<Self, RefineError> {
        validated(ctx, "creating refiner pipelines", || {
            Ok(Self {
                gather: FrenetGatherKernel::new(ctx),
                cost: OccupancyCostKernel::new(ctx),
                gn: GaussNewtonKernel::new(ctx),
            })
        })
    }

    /// Refines a batch: per submission (normally one) the gather and cost kernels per chunk of
    /// problems, the Gauss-Newton kernel over all of them, and one readback.
    pub fn run(
        &self,
        ctx: &GpuContext,
        cfg: &RefinerConfig,
        inputs: &GpuInputs<'_>,
    ) -> Result<GpuOutputs, RefineError> {
        let b = inputs.problems.len();
        let s_n = cfg.n_stations as usize;
        let per_problem_out = (N_FRAMES * (s_n + 1) * 8)
            .max(s_n * 16)
            .max(GaussNewtonKernel::scratch_bytes(1) as usize) as u64;
        let per_submit = ((max_binding(ctx) / per_problem_out) as usize)
            .clamp(1, (MAX_WORKGROUPS_PER_DIM * WG_SIZE) as usize);
        let mut out = GpuOutputs {
            u: Vec::with_capacity(b * N_VARS),
            summary: Vec::with_capacity(b),
            kernel_s: None,
        };
        let mut start = 0;
        while start < b {
            let end = (start + per_submit).min(b);
            let part = GpuInputs {
                geometry: &inputs.geometry[start * s_n..end * s_n],
                occupancy: &inputs.occupancy[start * OCCUPANCY_LEN..end * OCCUPANCY_LEN],
                current: &inputs.current[start * CURRENT_LEN..end * CURRENT_LEN],
                problems: &inputs.problems[start..end],
                targets: &inputs.targets[start * N_STEPS..end * N_STEPS],
                u_init: &inputs.u_init[start * N_VARS..end * N_VARS],
            };
            let r = validated(ctx, "refine submission", || self.run_one(ctx, cfg, &part))?;
            out.u.extend_from_slice(&r.u);
            out.summary.extend_from_slice(&r.summary);
            if let Some(k) = r.kernel_s {
                let acc = out.kernel_s.get_or_insert([0.0; 3]);
                for i in 0..3 {
                    acc[i] += k[i];
                }
            }
            start = end;
        }
        Ok(out)
    }

    fn run_one(
        &self,
        ctx: &GpuContext,
        cfg: &RefinerConfig,
        inp: &GpuInputs<'_>,
    ) -> Result<GpuOutputs, RefineError> {
        let dev = &ctx.device;
        let b = inp.problems.len();
        let s_n = cfg.n_stations as usize;
        let chunk = gather_chunk(ctx, cfg);
        let n_chunks = b.div_ceil(chunk);
        let geometry = upload(dev, "opgp.geometry", inp.geometry);
        let pq = output(dev, "opgp.pq", (b * N_FRAMES * (s_n + 1) * 8) as u64);
        let i_safe = output(dev, "opgp.i_safe", (b * N_FRAMES * 4) as u64);
        let flags = output(dev, "opgp.flags", (b * N_FRAMES * 4) as u64);
        let c_ogm = output(
            dev,
            "opgp.c_ogm",
            (chunk.min(b) * N_FRAMES * s_n * cfg.n_lateral as usize * 4) as u64,
        );
        let problems = upload(dev, "opgp.problems", inp.problems);
        let targets = upload(dev, "opgp.targets", inp.targets);
        let u_init = upload(dev, "opgp.u_init", inp.u_init);
        let u_out = output(dev, "opgp.u_out", (b * N_VARS * 4) as u64);
        let summary = output(dev, "opgp.summary", (b * std::mem::size_of::<GnSummary>()) as u64);
        let scratch = output(dev, "opgp.gn_scratch", GaussNewtonKernel::scratch_bytes(b));
        let mut ts = Timestamps::new(ctx, 2 * n_chunks + 1);
        let mut enc = dev
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("opgp.refine") });
        for c in 0..n_chunks {
            let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(b));
            let occ = upload(
                dev,
                "opgp.occupancy",
                &inp.occupancy[lo * OCCUPANCY_LEN..hi * OCCUPANCY_LEN],
            );
            let cur = upload(dev, "opgp.current", &inp.current[lo * CURRENT_LEN..hi * CURRENT_LEN]);
            let fp = cfg.frenet_params((hi - lo) as u32, lo as u32);
            self.gather.encode(
                ctx,
                &mut enc,
                &fp,
                &geometry,
                occ.as_entire_buffer_binding(),
                cur.as_entire_buffer_binding(),
                &c_ogm,
                ts.as_mut().map(|t| t.next(0)),
            );
            self.cost.encode(
                ctx,
                &mut enc,
                &fp,
                &c_ogm,
                &pq,
                &i_safe,
                &flags,
                ts.as_mut().map(|t| t.next(1)),
            );
        }
        let gp = cfg.gn_params(b as u32);
        self.gn.encode(
            ctx,
            &mut enc,
            &gp,
            [&problems, &targets, &u_init, &pq, &flags, &u_out, &summary, &scratch],
            ts.as_mut().map(|t| t.next(2)),
        );
        let mut sources = vec![
            (&u_out, (b * N_VARS * 4) as u64),
            (&summary, (b * std::mem::size_of::<GnSummary>()) as u64),
        ];
        if let Some(t) = &ts {
            enc.resolve_query_set(&t.set, 0..(2 * t.kinds.len()) as u32, &t.resolve, 0);
            sources.push((&t.resolve, (16 * t.kinds.len()) as u64));
        }
        let bytes = submit_and_read(ctx, enc, &sources)?;
        Ok(GpuOutputs {
            u: bytemuck::pod_collect_to_vec(&bytes[0]),
            summary: bytemuck::pod_collect_to_vec(&bytes[1]),
            kernel_s: ts.as_ref().map(|t| t.seconds(ctx, &bytes[2])),
        })
    }
}
