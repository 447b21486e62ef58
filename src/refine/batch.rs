//! The batched refiner API: [`Refiner::refine`] turns a [`RefineBatch`] (network plans,
//! routes, ego states, occupancy) into a [`RefinedBatch`], on the GPU when the refiner was given
//! a [`GpuContext`] and on the CPU twins otherwise.
//!
//! Host work common to both paths: [`prepare`] (reference line, Frenet projection of the plan,
//! initial variables, input checks) and [`finish`] (rollout and Frenet → Cartesian). On the GPU
//! path everything between is one submission and one readback.

use std::time::Instant;

use rayon::prelude::*;

use crate::compute::DeviceChoice;
use crate::gpu::GpuContext;
use crate::refine::cpu;
use crate::refine::cpu::frenet_gather::{GatherScratch, frenet_gather_with};
use crate::refine::cpu::gauss_newton::ConstBand;
use crate::refine::gpu::{DeviceOccupancy, GpuInputs, OccupancyInput, RefineKernels};
use crate::refine::layout::{GnProblem, GnSummary};
use crate::refine::problem::ProblemView;
use crate::refine::{N_BLOCKS, N_VARS, ReferenceLine, RefineError, RefinerConfig, Termination};
use crate::shapes::{N_FRAMES, N_STEPS, REFINE_OCCUPANCY_LEN};

/// Per-thread working memory of the CPU path (column masses, the P/Q and next tables, the
/// station geometry, the gather's scratch), kept between calls: allocating and zeroing it
/// per call was an eighth of a one-problem refinement. Every buffer is fully overwritten
/// before it is read, so nothing carries over from one problem to the next.
#[derive(Debug, Default)]
struct CpuScratch {
    mass: Vec<f32>,
    pq: Vec<[f32; 2]>,
    next: Vec<u32>,
    geometry: Vec<[f32; 4]>,
    gather: GatherScratch,
}

impl CpuScratch {
    /// The buffers at the sizes of `n_stations` stations.
    fn sized(&mut self, n_stations: usize) -> &mut Self {
        self.mass.resize(N_FRAMES * n_stations, 0.0);
        self.pq.resize(N_FRAMES * (n_stations + 1), [0.0; 2]);
        self.next.resize(N_FRAMES * (n_stations + 1), 0);
        self
    }
}

thread_local! {
    /// This thread's [`CpuScratch`] (taken for a problem and put back after it).
    static CPU_SCRATCH: std::cell::Cell<CpuScratch> = std::cell::Cell::default();
}

/// One planning problem, everything in the SDC frame at the current step (x forward, y left).
#[derive(Clone, Debug, PartialEq)]
pub struct RefineProblem {
    /// Reference route polyline (any spacing; resampled to the station grid). It should pass
    /// near the ego; it is extended straight beyond its ends.
    pub route: Vec<[f32; 2]>,
    /// The network plan to refine (`opgp eval`: the chosen one, top-scoring by default):
    /// (x, y, heading) at t = 0.1..5.0 s.
    pub plan: [[f32; 3]; N_STEPS],
    /// Current ego speed, m/s (along its heading, which is 0 in this frame).
    pub speed_mps: f32,
    /// Current ego acceleration, m/s².
    pub accel_mps2: f32,
    /// Speed limit for the progress cost, m/s.
    pub speed_limit_mps: f32,
    /// Arc length along the route, from the ego's projection, of a red light's stop line.
    pub red_light_station_m: Option<f32>,
    /// Ego length, metres; the front bumper is half of it ahead of the reference point, the
    /// rear bumper half of it behind.
    pub ego_length_m: f32,
    /// Ego width, metres; the corridor spans it plus [`RefinerConfig::corridor_margin_m`] on
    /// each side.
    pub ego_width_m: f32,
}

/// A batch of problems with their stage-2 occupancy.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RefineBatch {
    /// The problems, B of them.
    pub problems: Vec<RefineProblem>,
    /// Stage-2 occupancy `[B][6 frames][128][128]`, u8 (value / 255 is an occupancy in
    /// [0, 1]): frame 0 the current observed occupancy, frames 1..5 the prediction at
    /// t = 1..5 s, already combined over classes (the caller's choice; `opgp eval` uses the
    /// published code's thresholds, see `eval::stage2`).
    pub occupancy: Vec<u8>,
}

impl RefineBatch {
    /// Problems in the batch.
    pub fn len(&self) -> usize {
        self.problems.len()
    }

    /// True when there are no problems.
    pub fn is_empty(&self) -> bool {
        self.problems.is_empty()
    }

    /// Checks the occupancy length against B.
    pub fn check_shapes(&self) -> Result<(), RefineError> {
        let b = self.problems.len();
        if self.occupancy.len() != b * REFINE_OCCUPANCY_LEN {
            return Err(RefineError::Shape {
                what: "occupancy",
                expected: b * REFINE_OCCUPANCY_LEN,
                got: self.occupancy.len(),
            });
        }
        Ok(())
    }

    /// Problem `b`'s occupancy, `[6][128][128]`.
    pub fn occupancy_of(&self, b: usize) -> &[u8] {
        &self.occupancy[b * REFINE_OCCUPANCY_LEN..(b + 1) * REFINE_OCCUPANCY_LEN]
    }
}

/// The refined plan of one problem.
#[derive(Clone, Debug, PartialEq)]
pub struct RefinedPlan {
    /// (x, y, heading) at t = 0.1..5.0 s, ego frame. For a rejected problem: the network plan
    /// with any non-finite value replaced by 0.
    pub plan: [[f32; 3]; N_STEPS],
    /// (s, d, ṡ, ḋ) per step.
    pub frenet: [[f32; 4]; N_STEPS],
    /// ½‖r‖² per residual block ([`crate::refine::Block`] order) at the returned plan.
    pub costs: [f32; N_BLOCKS],
    /// Total cost of the initial iterate (the network plan).
    pub initial_cost: f32,
    /// Gauss-Newton iterations used.
    pub iterations: u32,
    /// Why it stopped.
    pub termination: Termination,
}

impl RefinedPlan {
    /// Sum of the block costs.
    pub fn total_cost(&self) -> f32 {
        self.costs.iter().sum()
    }
}

/// Wall-clock split of one `refine` call, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RefineTimings {
    /// Host preparation (reference lines, projections); on the CPU path it is inside `solve_s`.
    pub prepare_s: f64,
    /// Gather + cost + Gauss-Newton (GPU: upload, one submission, readback).
    pub solve_s: f64,
    /// Rollout and Frenet → Cartesian.
    pub finish_s: f64,
    /// Whole call.
    pub total_s: f64,
    /// GPU time of each kernel ([`crate::refine::gpu::KERNEL_NAMES`] order: frenet_gather,
    /// occupancy_cost, gauss_newton, reference_line, stage2_occupancy) from timestamp queries,
    /// when the device has `TIMESTAMP_QUERY`.
    pub gpu_kernel_s: Option<[f64; 5]>,
}

/// Result of [`Refiner::refine`].
#[derive(Clone, Debug, PartialEq)]
pub struct RefinedBatch {
    /// One per problem, in batch order.
    pub plans: Vec<RefinedPlan>,
    /// Which path ran: [`DeviceChoice::Cpu`] (the CPU twins) or [`DeviceChoice::Gpu`] (the
    /// WGSL kernels), never `Auto`.
    pub device: DeviceChoice,
    /// Timings.
    pub timings: RefineTimings,
}

/// A problem after host preparation: the inputs of the kernels.
#[derive(Clone, Debug)]
pub struct Prepared {
    /// Reference line; `None` when the problem was rejected.
    pub line: Option<ReferenceLine>,
    /// Solver scalars (`status` ≠ 0 when rejected).
    pub problem: GnProblem,
    /// (ŝ_k, d̂_k) of the network plan.
    pub targets: [[f32; 2]; N_STEPS],
    /// Initial positions (p, q) = (ŝ, d̂): the projected network plan.
    pub x_init: [f32; N_VARS],
}

/// Host preparation of one problem (shared by both paths). Non-finite values, a degenerate
/// route or a non-positive ego size reject the problem with [`Termination::NonFiniteInput`].
pub fn prepare(config: &RefinerConfig, p: &RefineProblem) -> Prepared {
    let rejected = Prepared {
        line: None,
        problem: GnProblem { status: Termination::NonFiniteInput.code(), ..GnProblem::default() },
        targets: [[0.0; 2]; N_STEPS],
        x_init: [0.0; N_VARS],
    };
    let scalars_ok = [p.speed_mps, p.accel_mps2, p.speed_limit_mps, p.ego_length_m, p.ego_width_m]
        .iter()
        .all(|x| x.is_finite())
        && p.red_light_station_m.is_none_or(f32::is_finite)
        && p.ego_length_m > 0.0
        && p.ego_width_m > 0.0
        && p.plan.iter().flatten().all(|x| x.is_finite());
    if !scalars_ok {
        return rejected;
    }
    let Ok(line) = ReferenceLine::from_polyline(
        &p.route,
        [0.0, 0.0],
        config.n_stations as usize,
        config.station_spacing_m,
    ) else {
        return rejected;
    };
    let (s0, d0, v0, dd0, a0) = line.ego_state(p.speed_mps, p.accel_mps2);
    let targets = line.project_plan(&p.plan);
    let mut x_init = [0.0; N_VARS];
    for k in 0..N_STEPS {
        x_init[k] = targets[k][0];
        x_init[N_STEPS + k] = targets[k][1];
    }
    let problem = GnProblem {
        s0,
        d0,
        v0,
        a0,
        dd0,
        v_limit: p.speed_limit_mps,
        s_red: p.red_light_station_m.unwrap_or(0.0),
        ego_front_m: 0.5 * p.ego_length_m,
        ego_rear_m: 0.5 * p.ego_length_m,
        lateral_spacing_m: config.lateral_spacing(p.ego_width_m),
        has_red: u32::from(p.red_light_station_m.is_some()),
        status: 0,
    };
    let all_finite =
        [s0, d0, v0, dd0, a0].iter().all(|x| x.is_finite()) && x_init.iter().all(|x| x.is_finite());
    if !all_finite {
        return rejected;
    }
    Prepared { line: Some(line), problem, targets, x_init }
}

/// Rollout of the solved positions and Frenet → Cartesian (shared by both paths).
pub fn finish(
    config: &RefinerConfig,
    prep: &Prepared,
    p: &RefineProblem,
    x: &[f32],
    summary: &GnSummary,
) -> RefinedPlan {
    let termination = Termination::from_code(summary.termination);
    let mut out = RefinedPlan {
        plan: p.plan.map(|r| r.map(|x| if x.is_finite() { x } else { 0.0 })),
        frenet: [[0.0; 4]; N_STEPS],
        costs: [0.0; N_BLOCKS],
        initial_cost: 0.0,
        iterations: summary.iterations,
        termination,
    };
    let Some(line) = prep.line.as_ref().filter(|_| termination != Termination::NonFiniteInput)
    else {
        out.termination = Termination::NonFiniteInput;
        return out;
    };
    out.costs = summary.costs;
    out.initial_cost = summary.initial_cost;
    let (mut ps, mut pd) = (prep.problem.s0, prep.problem.d0);
    for k in 0..N_STEPS {
        let (s, d) = (x[k], x[N_STEPS + k]);
        let (sd, dd) = ((s - ps) / config.dt_s, (d - pd) / config.dt_s);
        out.frenet[k] = [s, d, sd, dd];
        out.plan[k] = line.pose(s, d, sd, dd);
        (ps, pd) = (s, d);
    }
    out
}

/// The stage-2 refiner. Holds the compiled kernels when it has a GPU.
pub struct Refiner<'g> {
    config: RefinerConfig,
    gpu: Option<(&'g GpuContext, RefineKernels)>,
}

impl<'g> Refiner<'g> {
    /// Validates `config`; with `Some(gpu)` compiles the three kernels on its device.
    pub fn new(config: RefinerConfig, gpu: Option<&'g GpuContext>) -> Result<Self, RefineError> {
        config.validate()?;
        let gpu = match gpu {
            Some(ctx) => Some((ctx, RefineKernels::new(ctx)?)),
            None => None,
        };
        Ok(Self { config, gpu })
    }

    /// The configuration in use.
    pub fn config(&self) -> &RefinerConfig {
        &self.config
    }

    /// Which path [`Refiner::refine`] takes: [`DeviceChoice::Gpu`] or [`DeviceChoice::Cpu`].
    pub fn device(&self) -> DeviceChoice {
        if self.gpu.is_some() { DeviceChoice::Gpu } else { DeviceChoice::Cpu }
    }

    /// The GPU kernels, when the refiner has a GPU (tests set their chunk size).
    pub fn kernels_mut(&mut self) -> Option<&mut RefineKernels> {
        self.gpu.as_mut().map(|(_, k)| k)
    }

    /// The GPU context, when the refiner has one.
    pub fn gpu(&self) -> Option<&'g GpuContext> {
        self.gpu.as_ref().map(|(ctx, _)| *ctx)
    }

    /// Refines every problem of `batch`.
    pub fn refine(&self, batch: &RefineBatch) -> Result<RefinedBatch, RefineError> {
        batch.check_shapes()?;
        match &self.gpu {
            Some((ctx, kernels)) => self.refine_gpu(
                ctx,
                kernels,
                &batch.problems,
                OccupancyInput::Host(&batch.occupancy),
            ),
            None => Ok(self.refine_cpu(batch)),
        }
    }

    /// Refines `problems` against occupancy that `stage2_occupancy` makes on the device from
    /// the network's buffers (`occupancy.problems[b]` belongs to `problems[b]`): nothing of the
    /// occupancy crosses the bus. Needs a refiner with a GPU ([`RefineError::NoGpu`]).
    pub fn refine_on_device(
        &self,
        problems: &[RefineProblem],
        occupancy: &DeviceOccupancy<'_>,
    ) -> Result<RefinedBatch, RefineError> {
        if occupancy.problems.len() != problems.len() {
            return Err(RefineError::Shape {
                what: "stage-2 problems",
                expected: problems.len(),
                got: occupancy.problems.len(),
            });
        }
        let Some((ctx, kernels)) = &self.gpu else { return Err(RefineError::NoGpu) };
        self.refine_gpu(ctx, kernels, problems, OccupancyInput::Device(occupancy))
    }

    /// The u8 grids `[n][6][128][128]` that [`Self::refine_on_device`] refines against, read
    /// back (tests compare them with `eval::stage2::stage2_occupancy`). Needs a GPU.
    pub fn stage2_grids(&self, occupancy: &DeviceOccupancy<'_>) -> Result<Vec<u8>, RefineError> {
        let Some((ctx, kernels)) = &self.gpu else { return Err(RefineError::NoGpu) };
        kernels.stage2_grids(ctx, occupancy)
    }

    fn refine_cpu(&self, batch: &RefineBatch) -> RefinedBatch {
        let t0 = Instant::now();
        let cfg = &self.config;
        let s_n = cfg.n_stations as usize;
        let fp = cfg.frenet_params(1, 0);
        let gp = cfg.gn_params(1);
        let cb = ConstBand::new(&gp);
        let plans: Vec<RefinedPlan> = batch
            .problems
            .par_iter()
            .enumerate()
            .map(|(b, p)| {
                let prep = prepare(cfg, p);
                let mut summary = GnSummary::default();
                let mut x = [0.0f32; N_VARS];
                if let Some(line) = &prep.line {
                    let mut buffers = CPU_SCRATCH.with(|s| s.take());
                    let CpuScratch { mass, pq, next, geometry, gather: scratch } =
                        buffers.sized(s_n);
                    geometry.clear();
                    geometry.extend(line.geometry());
                    let problems = [prep.problem];
                    let occ = batch.occupancy_of(b);
                    frenet_gather_with(scratch, &fp, &problems, geometry, occ, mass);
                    cpu::occupancy_cost(&fp, mass, pq, next);
                    let view = ProblemView {
                        params: &gp,
                        problem: &prep.problem,
                        targets: &prep.targets,
                        pq,
                        next,
                    };
                    summary = cpu::gauss_newton::solve(&view, &cb, &prep.x_init, &mut x);
                    CPU_SCRATCH.with(|s| s.set(buffers));
                } else {
                    summary.termination = Termination::NonFiniteInput.code();
                }
                finish(cfg, &prep, p, &x, &summary)
            })
            .collect();
        let total = t0.elapsed().as_secs_f64();
        RefinedBatch {
            plans,
            device: DeviceChoice::Cpu,
            timings: RefineTimings {
                prepare_s: 0.0,
                solve_s: total,
                finish_s: 0.0,
                total_s: total,
                gpu_kernel_s: None,
            },
        }
    }

    fn refine_gpu(
        &self,
        ctx: &GpuContext,
        kernels: &RefineKernels,
        problems_in: &[RefineProblem],
        occupancy: OccupancyInput<'_>,
    ) -> Result<RefinedBatch, RefineError> {
        let t0 = Instant::now();
        let cfg = &self.config;
        let s_n = cfg.n_stations as usize;
        let prepared: Vec<Prepared> = problems_in.par_iter().map(|p| prepare(cfg, p)).collect();
        // A rejected problem's placeholder samples (all zero) give the geometry (0, 0, 1, 0).
        let mut points = vec![[0.0f32; 2]; prepared.len() * (s_n + 2)];
        for (g, prep) in points.chunks_mut(s_n + 2).zip(&prepared) {
            if let Some(line) = &prep.line {
                for (dst, src) in g.iter_mut().zip(line.samples()) {
                    *dst = src;
                }
            }
        }
        let problems: Vec<GnProblem> = prepared.iter().map(|p| p.problem).collect();
        let targets: Vec<[f32; 2]> = prepared.iter().flat_map(|p| p.targets).collect();
        let x_init: Vec<f32> = prepared.iter().flat_map(|p| p.x_init).collect();
        let t1 = Instant::now();
        let inputs = GpuInputs {
            points: &points,
            occupancy,
            problems: &problems,
            targets: &targets,
            x_init: &x_init,
        };
        let out = kernels.run(ctx, cfg, &inputs)?;
        let t2 = Instant::now();
        let plans: Vec<RefinedPlan> = prepared
            .par_iter()
            .zip(problems_in)
            .enumerate()
            .map(|(b, (prep, p))| {
                finish(cfg, prep, p, &out.x[b * N_VARS..(b + 1) * N_VARS], &out.summary[b])
            })
            .collect();
        let t3 = Instant::now();
        Ok(RefinedBatch {
            plans,
            device: DeviceChoice::Gpu,
            timings: RefineTimings {
                prepare_s: (t1 - t0).as_secs_f64(),
                solve_s: (t2 - t1).as_secs_f64(),
                finish_s: (t3 - t2).as_secs_f64(),
                total_s: (t3 - t0).as_secs_f64(),
                gpu_kernel_s: out.kernel_s,
            },
        })
    }
}
