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
use crate::gpu::kernels::{GpuInputs, RefineKernels};
use crate::gpu::layout::{GnProblem, GnSummary};
use crate::refine::cpu;
use crate::refine::{N_BLOCKS, N_VARS, ReferenceLine, RefineError, RefinerConfig, Termination};
use crate::shapes::{CURRENT_LEN, N_FRAMES, N_STEPS, OCCUPANCY_LEN};

/// One planning problem, everything in the SDC frame at the current step (x forward, y left).
#[derive(Clone, Debug, PartialEq)]
pub struct RefineProblem {
    /// Reference route polyline (any spacing; resampled to the station grid). It should pass
    /// near the ego; it is extended straight beyond its ends.
    pub route: Vec<[f32; 2]>,
    /// The network's top-scoring plan: (x, y, heading) at t = 0.1..5.0 s.
    pub plan: [[f32; 3]; N_STEPS],
    /// Current ego speed, m/s (along its heading, which is 0 in this frame).
    pub speed_mps: f32,
    /// Current ego acceleration, m/s².
    pub accel_mps2: f32,
    /// Speed limit for the progress cost, m/s.
    pub speed_limit_mps: f32,
    /// Arc length along the route, from the ego's projection, of a red light's stop line.
    pub red_light_station_m: Option<f32>,
    /// Ego length, metres; the front bumper is half of it ahead of the reference point.
    pub ego_length_m: f32,
}

/// A batch of problems with their occupancy in the network's layout.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RefineBatch {
    /// The problems, B of them.
    pub problems: Vec<RefineProblem>,
    /// Predicted occupancy probabilities `[B][4 classes][5 frames][128][128]`
    /// (vehicle, pedestrian, cyclist, occluded; t = 1..5 s).
    pub occupancy: Vec<f32>,
    /// Current observed occupancy `[B][3 classes][128][128]` (vehicle, pedestrian, cyclist).
    pub current_occupancy: Vec<f32>,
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

    /// Checks the occupancy lengths against B.
    pub fn check_shapes(&self) -> Result<(), RefineError> {
        let b = self.problems.len();
        if self.occupancy.len() != b * OCCUPANCY_LEN {
            return Err(RefineError::Shape {
                what: "occupancy",
                expected: b * OCCUPANCY_LEN,
                got: self.occupancy.len(),
            });
        }
        if self.current_occupancy.len() != b * CURRENT_LEN {
            return Err(RefineError::Shape {
                what: "current_occupancy",
                expected: b * CURRENT_LEN,
                got: self.current_occupancy.len(),
            });
        }
        Ok(())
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
    /// GPU time of (frenet_gather, occupancy_cost, gauss_newton) from timestamp queries, when
    /// the device has `TIMESTAMP_QUERY`.
    pub gpu_kernel_s: Option<[f64; 3]>,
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
    /// Initial (ṡ, ḋ) from finite differences of the projected plan.
    pub u_init: [f32; N_VARS],
}

/// Host preparation of one problem (shared by both paths). Non-finite values, a degenerate
/// route or a non-positive ego length reject the problem with [`Termination::NonFiniteInput`].
pub fn prepare(config: &RefinerConfig, p: &RefineProblem) -> Prepared {
    let rejected = Prepared {
        line: None,
        problem: GnProblem { status: Termination::NonFiniteInput.code(), ..GnProblem::default() },
        targets: [[0.0; 2]; N_STEPS],
        u_init: [0.0; N_VARS],
    };
    let scalars_ok = [p.speed_mps, p.accel_mps2, p.speed_limit_mps, p.ego_length_m]
        .iter()
        .all(|x| x.is_finite())
        && p.red_light_station_m.is_none_or(f32::is_finite)
        && p.ego_length_m > 0.0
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
    let mut u_init = [0.0; N_VARS];
    let (mut ps, mut pd) = (s0, d0);
    for k in 0..N_STEPS {
        u_init[k] = (targets[k][0] - ps) / config.dt_s;
        u_init[N_STEPS + k] = (targets[k][1] - pd) / config.dt_s;
        ps = targets[k][0];
        pd = targets[k][1];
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
        has_red: u32::from(p.red_light_station_m.is_some()),
        status: 0,
        _pad: [0; 2],
    };
    let all_finite = [s0, d0, v0, dd0, a0].iter().all(|x| x.is_finite())
        && u_init.iter().all(|x| x.is_finite())
        && targets.iter().flatten().all(|x| x.is_finite());
    if !all_finite {
        return rejected;
    }
    Prepared { line: Some(line), problem, targets, u_init }
}

/// Rollout of the solved variables and Frenet → Cartesian (shared by both paths).
pub fn finish(
    config: &RefinerConfig,
    prep: &Prepared,
    p: &RefineProblem,
    u: &[f32],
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
    let (mut s, mut d) = (prep.problem.s0, prep.problem.d0);
    for k in 0..N_STEPS {
        let (sd, dd) = (u[k], u[N_STEPS + k]);
        s += config.dt_s * sd;
        d += config.dt_s * dd;
        out.frenet[k] = [s, d, sd, dd];
        out.plan[k] = line.pose(s, d, sd, dd);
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

    /// Which path [`Refiner::refine`] takes.
    pub fn device(&self) -> DeviceChoice {
        if self.gpu.is_some() { DeviceChoice::Gpu } else { DeviceChoice::Cpu }
    }

    /// Refines every problem of `batch`.
    pub fn refine(&self, batch: &RefineBatch) -> Result<RefinedBatch, RefineError> {
        batch.check_shapes()?;
        match &self.gpu {
            Some((ctx, kernels)) => self.refine_gpu(ctx, kernels, batch),
            None => Ok(self.refine_cpu(batch)),
        }
    }

    fn refine_cpu(&self, batch: &RefineBatch) -> RefinedBatch {
        let t0 = Instant::now();
        let cfg = &self.config;
        let (s_n, d_n) = (cfg.n_stations as usize, cfg.n_lateral as usize);
        let fp = cfg.frenet_params(1, 0);
        let gp = cfg.gn_params(1);
        let plans: Vec<RefinedPlan> = batch
            .problems
            .par_iter()
            .enumerate()
            .map_init(
                || {
                    (
                        vec![0.0f32; N_FRAMES * s_n * d_n],
                        vec![[0.0f32; 2]; N_FRAMES * (s_n + 1)],
                        Vec::with_capacity(s_n),
                    )
                },
                |(c_ogm, pq, geometry), (b, p)| {
                    let prep = prepare(cfg, p);
                    let mut summary = [GnSummary::default()];
                    let mut u = [0.0f32; N_VARS];
                    if let Some(line) = &prep.line {
                        geometry.clear();
                        geometry.extend(line.geometry());
                        let occ = &batch.occupancy[b * OCCUPANCY_LEN..(b + 1) * OCCUPANCY_LEN];
                        let cur = &batch.current_occupancy[b * CURRENT_LEN..(b + 1) * CURRENT_LEN];
                        cpu::frenet_gather(&fp, geometry, occ, cur, c_ogm);
                        let (mut i_safe, mut flags) = ([0u32; N_FRAMES], [0u32; N_FRAMES]);
                        cpu::occupancy_cost(&fp, c_ogm, pq, &mut i_safe, &mut flags);
                        cpu::gauss_newton(
                            &gp,
                            &[prep.problem],
                            &prep.targets,
                            &prep.u_init,
                            pq,
                            &flags,
                            &mut u,
                            &mut summary,
                        );
                    } else {
                        summary[0].termination = Termination::NonFiniteInput.code();
                    }
                    finish(cfg, &prep, p, &u, &summary[0])
                },
            )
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
        batch: &RefineBatch,
    ) -> Result<RefinedBatch, RefineError> {
        let t0 = Instant::now();
        let cfg = &self.config;
        let s_n = cfg.n_stations as usize;
        let prepared: Vec<Prepared> = batch.problems.par_iter().map(|p| prepare(cfg, p)).collect();
        let mut geometry = vec![[0.0f32, 0.0, 1.0, 0.0]; prepared.len() * s_n];
        for (g, prep) in geometry.chunks_mut(s_n).zip(&prepared) {
            if let Some(line) = &prep.line {
                for (dst, src) in g.iter_mut().zip(line.geometry()) {
                    *dst = src;
                }
            }
        }
        let problems: Vec<GnProblem> = prepared.iter().map(|p| p.problem).collect();
        let targets: Vec<[f32; 2]> = prepared.iter().flat_map(|p| p.targets).collect();
        let u_init: Vec<f32> = prepared.iter().flat_map(|p| p.u_init).collect();
        let t1 = Instant::now();
        let inputs = GpuInputs {
            geometry: &geometry,
            occupancy: &batch.occupancy,
            current: &batch.current_occupancy,
            problems: &problems,
            targets: &targets,
            u_init: &u_init,
        };
        let out = kernels.run(ctx, cfg, &inputs)?;
        let t2 = Instant::now();
        let plans: Vec<RefinedPlan> = prepared
            .par_iter()
            .zip(&batch.problems)
            .enumerate()
            .map(|(b, (prep, p))| {
                finish(cfg, prep, p, &out.u[b * N_VARS..(b + 1) * N_VARS], &out.summary[b])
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
