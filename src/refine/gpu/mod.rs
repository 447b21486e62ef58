//! The refiner's kernels on the GPU: one file per kernel with its host side
//! ([`reference_line`], [`stage2_occupancy`], [`frenet_gather`], [`occupancy_cost`],
//! [`gauss_newton`]), the WGSL sources ([`shaders`]), and [`RefineKernels`], which refines a
//! whole batch in one submission with one readback.
//!
//! [`RefineKernels::run`] uploads each problem's reference-line samples (S + 2 points: the
//! tangents are computed on the device by `reference_line`), its scalars, targets and initial
//! iterate, records per chunk of problems the occupancy, gather and cost kernels and the
//! Gauss-Newton kernel over all of them in one command buffer, submits it once and reads the
//! refined positions and summaries back once. The u8 occupancy comes either from the host
//! ([`OccupancyInput::Host`], 98 KB per problem, written per chunk) or from the network's
//! output buffers on the device ([`OccupancyInput::Device`]: `stage2_occupancy` writes each
//! chunk's grid in place, and no occupancy byte crosses the bus). Chunks keep every binding
//! within `max_storage_buffer_binding_size` (128 MiB on lavapipe); a batch whose per-problem
//! tables would exceed it too is split into several submissions. Buffers are kept between
//! calls and grown only when a call needs more. Every storage binding is `read_write` (burn
//! packs tensors into shared buffers, and wgpu refuses mixed read-only/read-write use).

pub mod frenet_gather;
pub mod gauss_newton;
pub mod occupancy_cost;
pub mod reference_line;
pub mod shaders;
pub mod stage2_occupancy;

use std::sync::Mutex;

pub use frenet_gather::FrenetGatherKernel;
pub use gauss_newton::{GN_SLOTS, GaussNewtonKernel};
pub use occupancy_cost::OccupancyCostKernel;
pub use reference_line::ReferenceLineKernel;
pub use stage2_occupancy::{Stage2Bindings, Stage2OccupancyKernel};

use crate::gpu::GpuContext;
use crate::gpu::buffers::{
    MAX_WORKGROUPS_PER_DIM, Reusable, max_binding, output, submit_and_read, upload, validated,
};
use crate::refine::cpu::gauss_newton::ConstBand;
use crate::refine::layout::{GnProblem, GnSummary, Stage2Params, Stage2Problem, WG_SIZE};
use crate::refine::{N_VARS, RefineError, RefinerConfig};
use crate::shapes::{N_FRAMES, N_STEPS, REFINE_OCCUPANCY_LEN};

/// Kernel names in the order of [`GpuOutputs::kernel_s`].
pub const KERNEL_NAMES: [&str; 5] =
    ["frenet_gather", "occupancy_cost", "gauss_newton", "reference_line", "stage2_occupancy"];

/// The network's outputs on the device, from which `stage2_occupancy` writes each problem's
/// u8 grid (see [`stage2_occupancy`] for the layouts). The bindings are views of burn's
/// buffers (`gpu::burn_interop::tensor_buffer`); only `problems` and `ego_bits` are
/// uploaded.
#[derive(Clone, Debug)]
pub struct DeviceOccupancy<'a> {
    /// Thresholds and shapes; `n_problems`, `problem_offset` and `phase` are set per dispatch.
    pub params: Stage2Params,
    /// One per refine problem, in batch order.
    pub problems: &'a [Stage2Problem],
    /// The SDC boxes' bits ([`Stage2Problem::ego_bits`] indexes them).
    pub ego_bits: &'a [u32],
    /// `[B_net][4][5][H][W]` occupancy probabilities.
    pub occupancy: wgpu::BufferBinding<'a>,
    /// `[B_net][2][5][H][W]` flow; read only where `params.flow_warp` is 1.
    pub flow: Option<wgpu::BufferBinding<'a>>,
    /// `[B_net][C][H][W]` the current observed occupancy (the current step's class planes
    /// of the network's visual input).
    pub current: wgpu::BufferBinding<'a>,
}

/// Where the refiner's u8 occupancy `[B][6][128][128]` comes from.
#[derive(Clone, Copy, Debug)]
pub enum OccupancyInput<'a> {
    /// Bytes on the host, written to the device per chunk.
    Host(&'a [u8]),
    /// Made on the device by `stage2_occupancy` from the network's buffers.
    Device(&'a DeviceOccupancy<'a>),
}

/// Host inputs of one batch (see `refine::batch::prepare`).
#[derive(Clone, Copy, Debug)]
pub struct GpuInputs<'a> {
    /// `[B][S+2]` reference-line samples ([`crate::refine::ReferenceLine::samples`]; zeros for
    /// a rejected problem).
    pub points: &'a [[f32; 2]],
    /// The occupancy.
    pub occupancy: OccupancyInput<'a>,
    /// `[B]`.
    pub problems: &'a [GnProblem],
    /// `[B][50]` (ŝ, d̂).
    pub targets: &'a [[f32; 2]],
    /// `[B][100]` initial positions (p, q).
    pub x_init: &'a [f32],
}

/// The intermediate tables of a run, each kernel's output (tests compare them with the CPU
/// twins).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Tables {
    /// `[B][S]` station geometry (x, y, t_x, t_y) from `reference_line`.
    pub geometry: Vec<[f32; 4]>,
    /// `[B][6][S]` column masses from `frenet_gather`.
    pub mass: Vec<f32>,
    /// `[B][6][S+1]` (P, Q) from `occupancy_cost`.
    pub pq: Vec<[f32; 2]>,
    /// `[B][6][S+1]` N (next confident station) from `occupancy_cost`.
    pub next: Vec<u32>,
}

/// Results of one batch.
#[derive(Clone, Debug, Default)]
pub struct GpuOutputs {
    /// `[B][100]` solved positions (p, q).
    pub x: Vec<f32>,
    /// `[B]` per-problem summary.
    pub summary: Vec<GnSummary>,
    /// GPU time of each kernel ([`KERNEL_NAMES`] order) in seconds, summed over chunks, when
    /// the device has `TIMESTAMP_QUERY`.
    pub kernel_s: Option<[f64; 5]>,
    /// The intermediate tables, when asked for (tests compare them with the CPU twins).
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

    fn seconds(&self, ctx: &GpuContext, raw: &[u8]) -> [f64; 5] {
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(raw);
        let period = f64::from(ctx.queue.get_timestamp_period()) * 1e-9;
        let mut out = [0.0; 5];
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
    points: Reusable,
    geometry: Reusable,
    stage2_problems: Reusable,
    ego_bits: Reusable,
    /// Bound in place of a missing flow.
    dummy: Reusable,
    /// One per chunk: each chunk's host occupancy is written by the queue before the
    /// submission, so chunks cannot share a buffer.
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

/// The refiner pipelines, compiled once per device, and their buffers.
pub struct RefineKernels {
    /// `reference_line`.
    pub reference: ReferenceLineKernel,
    /// `stage2_occupancy`.
    pub stage2: Stage2OccupancyKernel,
    /// `frenet_gather`.
    pub gather: FrenetGatherKernel,
    /// `occupancy_cost`.
    pub cost: OccupancyCostKernel,
    /// `gauss_newton`.
    pub gn: GaussNewtonKernel,
    buffers: Mutex<Buffers>,
    chunk_limit: Option<usize>,
}

/// Where one submission's chunks get their occupancy: host bytes, or `stage2_occupancy` with
/// its uploaded problems and ego bits.
enum ChunkSource<'a> {
    Host(&'a [u8]),
    Device {
        d: &'a DeviceOccupancy<'a>,
        problems: wgpu::Buffer,
        ego_bits: wgpu::Buffer,
        no_flow: wgpu::Buffer,
    },
}

/// Checks every input length against B (the bindings would read past them otherwise).
fn check_inputs(inp: &GpuInputs<'_>, s_n: usize) -> Result<(), RefineError> {
    let b = inp.problems.len();
    let occ = match inp.occupancy {
        OccupancyInput::Host(bytes) => ("occupancy", bytes.len(), b * REFINE_OCCUPANCY_LEN),
        OccupancyInput::Device(d) => ("stage-2 problems", d.problems.len(), b),
    };
    for (what, got, expected) in [
        ("reference-line points", inp.points.len(), b * (s_n + 2)),
        ("targets", inp.targets.len(), b * N_STEPS),
        ("initial positions", inp.x_init.len(), b * N_VARS),
        occ,
    ] {
        if got != expected {
            return Err(RefineError::Shape { what, expected, got });
        }
    }
    Ok(())
}

/// Bytes a binding covers.
fn binding_bytes(b: &wgpu::BufferBinding<'_>) -> u64 {
    b.size.map_or_else(|| b.buffer.size().saturating_sub(b.offset), std::num::NonZeroU64::get)
}

/// Checks the network's buffers against the device's binding limit.
fn check_device_bindings(ctx: &GpuContext, d: &DeviceOccupancy<'_>) -> Result<(), RefineError> {
    let limit = max_binding(ctx);
    let mut all =
        vec![("occupancy probabilities", &d.occupancy), ("current occupancy", &d.current)];
    if let Some(f) = &d.flow {
        all.push(("flow", f));
    }
    for (what, b) in all {
        let bytes = binding_bytes(b);
        if bytes > limit {
            return Err(RefineError::BindingTooLarge { what, bytes, limit });
        }
    }
    Ok(())
}

/// Bytes of the per-problem tables of one submission (the largest is (P, Q)).
fn table_bytes(cfg: &RefinerConfig) -> u64 {
    (N_FRAMES * (cfg.n_stations as usize + 1) * 8) as u64
}

impl RefineKernels {
    /// Compiles the kernels on `ctx`'s device.
    pub fn new(ctx: &GpuContext) -> Result<Self, RefineError> {
        validated(ctx, "creating refiner pipelines", || {
            Ok(Self {
                reference: ReferenceLineKernel::new(ctx),
                stage2: Stage2OccupancyKernel::new(ctx),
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

    /// Refines a batch: per submission (normally one) the reference-line, occupancy, gather
    /// and cost kernels per chunk of problems, the Gauss-Newton kernel over all of them, and
    /// one readback.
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
            tables: tables.then(Tables::default),
        };
        check_inputs(inputs, s_n)?;
        if let OccupancyInput::Device(d) = inputs.occupancy {
            check_device_bindings(ctx, d)?;
        }
        let mut buffers = self.buffers.lock().unwrap_or_else(|e| e.into_inner());
        let mut start = 0;
        while start < b {
            let end = (start + per_submit).min(b);
            let device_part;
            let occupancy = match inputs.occupancy {
                OccupancyInput::Host(bytes) => OccupancyInput::Host(
                    &bytes[start * REFINE_OCCUPANCY_LEN..end * REFINE_OCCUPANCY_LEN],
                ),
                OccupancyInput::Device(d) => {
                    device_part =
                        DeviceOccupancy { problems: &d.problems[start..end], ..d.clone() };
                    OccupancyInput::Device(&device_part)
                }
            };
            let part = GpuInputs {
                points: &inputs.points[start * (s_n + 2)..end * (s_n + 2)],
                occupancy,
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
                let acc = out.kernel_s.get_or_insert([0.0; 5]);
                for i in 0..5 {
                    acc[i] += k[i];
                }
            }
            if let (Some(all), Some(t)) = (out.tables.as_mut(), r.tables) {
                all.geometry.extend(t.geometry);
                all.mass.extend(t.mass);
                all.pq.extend(t.pq);
                all.next.extend(t.next);
            }
            start = end;
        }
        Ok(out)
    }

    /// Records `stage2_occupancy` for problems `range` of `d` into `grid` (`[range][6][H][W]`
    /// u8); `uploaded` holds `d`'s problems, its ego bits and a stand-in for a missing flow.
    #[allow(clippy::too_many_arguments, reason = "one dispatch's buffers, named")]
    fn encode_stage2(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        d: &DeviceOccupancy<'_>,
        [problems, ego_bits, no_flow]: [&wgpu::Buffer; 3],
        range: std::ops::Range<usize>,
        grid: &wgpu::Buffer,
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<(), RefineError> {
        let params = Stage2Params {
            n_problems: range.len() as u32,
            problem_offset: range.start as u32,
            ..d.params
        };
        let bindings = Stage2Bindings {
            problems: problems.as_entire_buffer_binding(),
            ego_bits: ego_bits.as_entire_buffer_binding(),
            occupancy: d.occupancy.clone(),
            flow: d.flow.clone().unwrap_or_else(|| no_flow.as_entire_buffer_binding()),
            current: d.current.clone(),
            grid: wgpu::BufferBinding {
                buffer: grid,
                offset: 0,
                size: std::num::NonZeroU64::new((range.len() * REFINE_OCCUPANCY_LEN) as u64),
            },
        };
        self.stage2.encode(ctx, enc, &params, &bindings, timestamps)
    }

    /// `stage2_occupancy` alone on every problem of `d`, its u8 grids `[n][6][H][W]` read
    /// back (one submission and readback per chunk). What [`Self::run`] feeds the gather
    /// kernel with on the device path; tests compare it with the CPU twin
    /// (`eval::stage2::stage2_occupancy`).
    pub fn stage2_grids(
        &self,
        ctx: &GpuContext,
        d: &DeviceOccupancy<'_>,
    ) -> Result<Vec<u8>, RefineError> {
        check_device_bindings(ctx, d)?;
        let n = d.problems.len();
        let chunk = self.chunk(ctx);
        validated(ctx, "stage2_occupancy", || {
            let problems = upload(ctx, "opgp.stage2_problems", d.problems);
            let ego_bits = upload(ctx, "opgp.ego_bits", d.ego_bits);
            let no_flow = output(&ctx.device, "opgp.no_flow", 16);
            let mut out = Vec::with_capacity(n * REFINE_OCCUPANCY_LEN);
            let mut lo = 0;
            while lo < n {
                let hi = (lo + chunk).min(n);
                let bytes = ((hi - lo) * REFINE_OCCUPANCY_LEN) as u64;
                let grid = output(&ctx.device, "opgp.occupancy", bytes);
                let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("opgp.stage2_grids"),
                });
                let uploaded = [&problems, &ego_bits, &no_flow];
                self.encode_stage2(ctx, &mut enc, d, uploaded, lo..hi, &grid, None)?;
                let read = submit_and_read(ctx, enc, &[(&grid, bytes)])?;
                out.extend_from_slice(&read[0]);
                lo = hi;
            }
            Ok(out)
        })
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
        let points = bufs.points.write(ctx, "opgp.points", inp.points).clone();
        let targets = bufs.targets.write(ctx, "opgp.targets", inp.targets).clone();
        let x_init = bufs.x_init.write(ctx, "opgp.x_init", inp.x_init).clone();
        let hconst = bufs.hconst.write(ctx, "opgp.hconst", &gauss_newton::hconst_rows(&cb)).clone();
        let geometry = bufs.geometry.get(dev, "opgp.geometry", (b * s_n * 16) as u64).clone();
        let source = match inp.occupancy {
            OccupancyInput::Host(all) => ChunkSource::Host(all),
            OccupancyInput::Device(d) => ChunkSource::Device {
                d,
                problems: bufs
                    .stage2_problems
                    .write(ctx, "opgp.stage2_problems", d.problems)
                    .clone(),
                ego_bits: bufs.ego_bits.write(ctx, "opgp.ego_bits", d.ego_bits).clone(),
                no_flow: bufs.dummy.get(dev, "opgp.no_flow", 16).clone(),
            },
        };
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
        let passes_per_chunk = if matches!(source, ChunkSource::Device { .. }) { 4 } else { 3 };
        let mut ts = Timestamps::new(ctx, passes_per_chunk * n_chunks + 1);
        let mut enc = dev
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("opgp.refine") });
        for c in 0..n_chunks {
            let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(b));
            let n_bytes = ((hi - lo) * REFINE_OCCUPANCY_LEN) as u64;
            let occupancy = match &source {
                ChunkSource::Host(all) => {
                    let bytes = &all[lo * REFINE_OCCUPANCY_LEN..hi * REFINE_OCCUPANCY_LEN];
                    bufs.occupancy[c].write(ctx, "opgp.occupancy", bytes).clone()
                }
                ChunkSource::Device { d, problems: s2_problems, ego_bits, no_flow } => {
                    let grid = bufs.occupancy[c].get(dev, "opgp.occupancy", n_bytes).clone();
                    let uploaded = [s2_problems, ego_bits, no_flow];
                    let t = ts.as_mut().map(|t| t.next(4));
                    self.encode_stage2(ctx, &mut enc, d, uploaded, lo..hi, &grid, t)?;
                    grid
                }
            };
            let fp = cfg.frenet_params((hi - lo) as u32, lo as u32);
            self.reference.encode(
                ctx,
                &mut enc,
                &fp,
                &points,
                &geometry,
                ts.as_mut().map(|t| t.next(3)),
            )?;
            let occ_binding = wgpu::BufferBinding {
                buffer: &occupancy,
                offset: 0,
                size: std::num::NonZeroU64::new(n_bytes),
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
            sources.extend([
                (&geometry, (b * s_n * 16) as u64),
                (&mass, mass_bytes),
                (&pq, table_len * 8),
                (&next, table_len * 4),
            ]);
        }
        let bytes = submit_and_read(ctx, enc, &sources)?;
        let t0 = if ts.is_some() { 3 } else { 2 };
        Ok(GpuOutputs {
            x: bytemuck::pod_collect_to_vec(&bytes[0]),
            summary: bytemuck::pod_collect_to_vec(&bytes[1]),
            kernel_s: ts.as_ref().map(|t| t.seconds(ctx, &bytes[2])),
            tables: tables.then(|| Tables {
                geometry: bytemuck::pod_collect_to_vec(&bytes[t0]),
                mass: bytemuck::pod_collect_to_vec(&bytes[t0 + 1]),
                pq: bytemuck::pod_collect_to_vec(&bytes[t0 + 2]),
                next: bytemuck::pod_collect_to_vec(&bytes[t0 + 3]),
            }),
        })
    }
}
