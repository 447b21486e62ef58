//! The refiner's kernels on the GPU: one file per kernel with its host side
//! ([`frenet_gather`], [`occupancy_cost`], [`gauss_newton`]), the WGSL sources ([`shaders`]),
//! and [`RefineKernels`], which refines a whole batch in one submission with one readback.
//!
//! [`RefineKernels::run`] records the gather and cost kernels per chunk of problems and the
//! Gauss-Newton kernel over all of them in one command buffer, submits it once and reads the
//! refined positions and summaries back once. The occupancy is uploaded as u8 (98 KB per
//! problem) and chunked by problems so that no binding exceeds
//! `max_storage_buffer_binding_size` (128 MiB on lavapipe); a batch whose per-problem tables
//! would exceed it too is split into several submissions. Buffers are kept between calls and
//! grown only when a call needs more. Every storage binding is `read_write` (burn packs
//! tensors into shared buffers, and wgpu refuses mixed read-only/read-write use).

pub mod frenet_gather;
pub mod gauss_newton;
pub mod occupancy_cost;
pub mod shaders;

use std::sync::Mutex;

pub use frenet_gather::FrenetGatherKernel;
pub use gauss_newton::{GN_SLOTS, GaussNewtonKernel};
pub use occupancy_cost::OccupancyCostKernel;

use crate::gpu::GpuContext;
use crate::gpu::buffers::{
    MAX_WORKGROUPS_PER_DIM, Reusable, max_binding, submit_and_read, validated,
};
use crate::refine::cpu::gauss_newton::ConstBand;
use crate::refine::layout::{GnProblem, GnSummary, WG_SIZE};
use crate::refine::{N_VARS, RefineError, RefinerConfig};
use crate::shapes::{N_FRAMES, N_STEPS, REFINE_OCCUPANCY_LEN};

/// Host inputs of one batch (see `refine::batch::prepare`).
#[derive(Clone, Copy, Debug)]
pub struct GpuInputs<'a> {
    /// `[B][S]` (x, y, t_x, t_y).
    pub geometry: &'a [[f32; 4]],
    /// `[B][6][128][128]` u8.
    pub occupancy: &'a [u8],
    /// `[B]`.
    pub problems: &'a [GnProblem],
    /// `[B][50]` (ŝ, d̂).
    pub targets: &'a [[f32; 2]],
    /// `[B][100]` initial positions (p, q).
    pub x_init: &'a [f32],
}

/// The intermediate tables of a run: column masses `[B][6][S]`, (P, Q) and N `[B][6][S+1]`.
pub type Tables = (Vec<f32>, Vec<[f32; 2]>, Vec<u32>);

/// Results of one batch.
#[derive(Clone, Debug, Default)]
pub struct GpuOutputs {
    /// `[B][100]` solved positions (p, q).
    pub x: Vec<f32>,
    /// `[B]` per-problem summary.
    pub summary: Vec<GnSummary>,
    /// GPU time of (frenet_gather, occupancy_cost, gauss_newton) in seconds, summed over chunks,
    /// when the device has `TIMESTAMP_QUERY`.
    pub kernel_s: Option<[f64; 3]>,
    /// The intermediate tables, when asked for (tests compare them with the CPU twins):
    /// column masses `[B][6][S]`, (P, Q) and N `[B][6][S+1]`.
    pub tables: Option<Tables>,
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

/// The device buffers of the refiner, kept between calls.
#[derive(Debug, Default)]
struct Buffers {
    problems: Reusable,
    geometry: Reusable,
    /// One per chunk: each chunk's occupancy is written by the queue before the submission,
    /// so chunks cannot share a buffer.
    occupancy: Vec<Reusable>,
    mass: Reusable,
    pq: Reusable,
    next: Reusable,
    targets: Reusable,
    x_init: Reusable,
    x_out: Reusable,
    summary: Reusable,
    hconst: Reusable,
    scratch: Reusable,
}

/// The three refiner pipelines, compiled once per device, and their buffers.
pub struct RefineKernels {
    /// `frenet_gather`.
    pub gather: FrenetGatherKernel,
    /// `occupancy_cost`.
    pub cost: OccupancyCostKernel,
    /// `gauss_newton`.
    pub gn: GaussNewtonKernel,
    buffers: Mutex<Buffers>,
    chunk_limit: Option<usize>,
}

/// Bytes of the per-problem tables of one submission (the largest is (P, Q)).
fn table_bytes(cfg: &RefinerConfig) -> u64 {
    (N_FRAMES * (cfg.n_stations as usize + 1) * 8) as u64
}

impl RefineKernels {
    /// Compiles the three kernels on `ctx`'s device.
    pub fn new(ctx: &GpuContext) -> Result<Self, RefineError> {
        validated(ctx, "creating refiner pipelines", || {
            Ok(Self {
                gather: FrenetGatherKernel::new(ctx),
                cost: OccupancyCostKernel::new(ctx),
                gn: GaussNewtonKernel::new(ctx),
                buffers: Mutex::new(Buffers::default()),
                chunk_limit: None,
            })
        })
    }

    /// Caps the problems per occupancy chunk (tests use it to cross chunk boundaries with
    /// small batches); `None` restores the binding-size limit.
    pub fn set_chunk_limit(&mut self, limit: Option<usize>) {
        self.chunk_limit = limit.map(|n| n.max(1));
    }

    /// Problems per occupancy chunk: the most whose occupancy fits one binding.
    pub fn chunk(&self, ctx: &GpuContext) -> usize {
        let fit = (max_binding(ctx) / REFINE_OCCUPANCY_LEN as u64)
            .clamp(1, u64::from(MAX_WORKGROUPS_PER_DIM)) as usize;
        self.chunk_limit.map_or(fit, |l| l.min(fit))
    }

    /// Refines a batch: per submission (normally one) the gather and cost kernels per chunk
    /// of problems, the Gauss-Newton kernel over all of them, and one readback.
    pub fn run(
        &self,
        ctx: &GpuContext,
        cfg: &RefinerConfig,
        inputs: &GpuInputs<'_>,
    ) -> Result<GpuOutputs, RefineError> {
        self.run_with(ctx, cfg, inputs, false)
    }

    /// [`Self::run`], optionally reading back the intermediate tables too.
    pub fn run_with(
        &self,
        ctx: &GpuContext,
        cfg: &RefinerConfig,
        inputs: &GpuInputs<'_>,
        tables: bool,
    ) -> Result<GpuOutputs, RefineError> {
        let b = inputs.problems.len();
        let s_n = cfg.n_stations as usize;
        let per_problem = table_bytes(cfg).max(GaussNewtonKernel::scratch_bytes(1));
        let per_submit = ((max_binding(ctx) / per_problem) as usize)
            .clamp(1, (MAX_WORKGROUPS_PER_DIM * WG_SIZE) as usize);
        let mut out = GpuOutputs {
            x: Vec::with_capacity(b * N_VARS),
            summary: Vec::with_capacity(b),
            kernel_s: None,
            tables: tables.then(|| (Vec::new(), Vec::new(), Vec::new())),
        };
        let mut buffers = self.buffers.lock().unwrap_or_else(|e| e.into_inner());
        let mut start = 0;
        while start < b {
            let end = (start + per_submit).min(b);
            let part = GpuInputs {
                geometry: &inputs.geometry[start * s_n..end * s_n],
                occupancy: &inputs.occupancy
                    [start * REFINE_OCCUPANCY_LEN..end * REFINE_OCCUPANCY_LEN],
                problems: &inputs.problems[start..end],
                targets: &inputs.targets[start * N_STEPS..end * N_STEPS],
                x_init: &inputs.x_init[start * N_VARS..end * N_VARS],
            };
            let r = validated(ctx, "refine submission", || {
                self.run_one(ctx, cfg, &part, &mut buffers, tables)
            })?;
            out.x.extend_from_slice(&r.x);
            out.summary.extend_from_slice(&r.summary);
            if let Some(k) = r.kernel_s {
                let acc = out.kernel_s.get_or_insert([0.0; 3]);
                for i in 0..3 {
                    acc[i] += k[i];
                }
            }
            if let (Some(all), Some(t)) = (out.tables.as_mut(), r.tables) {
                all.0.extend(t.0);
                all.1.extend(t.1);
                all.2.extend(t.2);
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
        bufs: &mut Buffers,
        tables: bool,
    ) -> Result<GpuOutputs, RefineError> {
        let dev = &ctx.device;
        let b = inp.problems.len();
        let s_n = cfg.n_stations as usize;
        let chunk = self.chunk(ctx);
        let n_chunks = b.div_ceil(chunk);
        let gp = cfg.gn_params(b as u32);
        let cb = ConstBand::new(&gp);
        let problems = bufs.problems.write(ctx, "opgp.problems", inp.problems).clone();
        let geometry = bufs.geometry.write(ctx, "opgp.geometry", inp.geometry).clone();
        let targets = bufs.targets.write(ctx, "opgp.targets", inp.targets).clone();
        let x_init = bufs.x_init.write(ctx, "opgp.x_init", inp.x_init).clone();
        let hconst = bufs.hconst.write(ctx, "opgp.hconst", &gauss_newton::hconst_rows(&cb)).clone();
        let mass_bytes = (b * N_FRAMES * s_n * 4) as u64;
        let table_len = (b * N_FRAMES * (s_n + 1)) as u64;
        let mass = bufs.mass.get(dev, "opgp.mass", mass_bytes).clone();
        let pq = bufs.pq.get(dev, "opgp.pq", table_len * 8).clone();
        let next = bufs.next.get(dev, "opgp.next", table_len * 4).clone();
        let x_out = bufs.x_out.get(dev, "opgp.x_out", (b * N_VARS * 4) as u64).clone();
        let summary_bytes = (b * std::mem::size_of::<GnSummary>()) as u64;
        let summary = bufs.summary.get(dev, "opgp.summary", summary_bytes).clone();
        let scratch =
            bufs.scratch.get(dev, "opgp.gn_scratch", GaussNewtonKernel::scratch_bytes(b)).clone();
        if bufs.occupancy.len() < n_chunks {
            bufs.occupancy.resize_with(n_chunks, Reusable::default);
        }
        let mut ts = Timestamps::new(ctx, 2 * n_chunks + 1);
        let mut enc = dev
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("opgp.refine") });
        for c in 0..n_chunks {
            let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(b));
            let bytes = &inp.occupancy[lo * REFINE_OCCUPANCY_LEN..hi * REFINE_OCCUPANCY_LEN];
            let occupancy = bufs.occupancy[c].write(ctx, "opgp.occupancy", bytes).clone();
            let fp = cfg.frenet_params((hi - lo) as u32, lo as u32);
            let occ_binding = wgpu::BufferBinding {
                buffer: &occupancy,
                offset: 0,
                size: std::num::NonZeroU64::new(bytes.len() as u64),
            };
            self.gather.encode(
                ctx,
                &mut enc,
                &fp,
                &problems,
                &geometry,
                occ_binding,
                &mass,
                ts.as_mut().map(|t| t.next(0)),
            )?;
            self.cost.encode(
                ctx,
                &mut enc,
                &fp,
                &mass,
                &pq,
                &next,
                ts.as_mut().map(|t| t.next(1)),
            )?;
        }
        self.gn.encode(
            ctx,
            &mut enc,
            &gp,
            [&problems, &targets, &pq, &next, &x_init, &x_out, &summary, &hconst, &scratch],
            ts.as_mut().map(|t| t.next(2)),
        )?;
        let mut sources = vec![(&x_out, (b * N_VARS * 4) as u64), (&summary, summary_bytes)];
        if let Some(t) = &ts {
            enc.resolve_query_set(&t.set, 0..(2 * t.kinds.len()) as u32, &t.resolve, 0);
            sources.push((&t.resolve, (16 * t.kinds.len()) as u64));
        }
        if tables {
            sources.extend([(&mass, mass_bytes), (&pq, table_len * 8), (&next, table_len * 4)]);
        }
        let bytes = submit_and_read(ctx, enc, &sources)?;
        let t0 = if ts.is_some() { 3 } else { 2 };
        Ok(GpuOutputs {
            x: bytemuck::pod_collect_to_vec(&bytes[0]),
            summary: bytemuck::pod_collect_to_vec(&bytes[1]),
            kernel_s: ts.as_ref().map(|t| t.seconds(ctx, &bytes[2])),
            tables: tables.then(|| {
                (
                    bytemuck::pod_collect_to_vec(&bytes[t0]),
                    bytemuck::pod_collect_to_vec(&bytes[t0 + 1]),
                    bytemuck::pod_collect_to_vec(&bytes[t0 + 2]),
                )
            }),
        })
    }
}
