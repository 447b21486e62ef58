//! `opgp bench refine`: a deterministic synthetic batch and the throughput measurement behind
//! the CLI (`--batch N --iters K [--device cpu|gpu] [--json]`).
//!
//! The synthetic scenes are curved routes (|κ| ≤ 0.01 1/m) with a network plan that drives
//! through them at a constant acceleration, about half of them with a vehicle ahead in the
//! corridor (static or slower, in every occupancy frame), some with a pedestrian crossing and
//! some with a red light, so all cost blocks are exercised.

use std::time::Instant;

use crate::gpu::GpuContext;
use crate::refine::batch::{Prepared, RefineTimings, prepare};
use crate::refine::cpu;
use crate::refine::gpu::{GpuInputs, OccupancyInput};
use crate::refine::layout::GnProblem;
use crate::refine::{RefineBatch, RefineError, RefineProblem, Refiner, RefinerConfig, Termination};
use crate::rng::SplitMix64;
use crate::shapes::{
    GRID_PIXELS, GRID_SIZE, N_FRAMES, N_PRED_FRAMES, N_STEPS, PIXELS_PER_M, REFINE_OCCUPANCY_LEN,
    SDC_COL, SDC_ROW,
};

/// What to measure.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchOptions {
    /// Problems per batch, B.
    pub batch: usize,
    /// Gauss-Newton iterations at most.
    pub iters: u32,
    /// Seed of the synthetic batch.
    pub seed: u64,
    /// Timed repetitions after one warm-up; the median is reported.
    pub repeats: usize,
    /// Turn the convergence tests off so every problem runs the whole iteration budget: the
    /// worst case per plan (a fixed-iteration solver like the published one).
    pub no_early_stop: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self { batch: 1024, iters: 50, seed: 7, repeats: 3, no_early_stop: false }
    }
}

/// What `opgp bench refine --json` prints (one object).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BenchReport {
    /// `cpu` or `gpu`.
    pub device: String,
    /// Adapter name on the GPU path.
    pub adapter: Option<String>,
    /// B.
    pub batch: usize,
    /// Iteration limit.
    pub iters: u32,
    /// Refined plans per second: B / median seconds per batch.
    pub plans_per_s: f64,
    /// Median seconds per batch.
    pub seconds_per_batch: f64,
    /// Seconds of every timed repetition.
    pub runs_s: Vec<f64>,
    /// Timing split of the median repetition.
    pub timings: RefineTimings,
    /// Mean Gauss-Newton iterations used per problem.
    pub mean_iterations: f64,
    /// Problems that converged before the limit.
    pub converged: usize,
    /// Problems that hit the limit.
    pub max_iterations: usize,
    /// Problems whose damping ran out (no descent left).
    pub stalled: usize,
    /// Problems rejected for non-finite input (0 for the synthetic batch).
    pub rejected: usize,
    /// Mean total cost before and after refinement.
    pub mean_initial_cost: f64,
    /// Mean total cost after refinement.
    pub mean_final_cost: f64,
}

/// Point and heading at arc length `l` of a circular arc of curvature `k` from the origin.
fn arc(k: f32, l: f32) -> ([f32; 2], f32) {
    if k.abs() < 1e-6 {
        ([l, 0.0], 0.0)
    } else {
        ([(k * l).sin() / k, (1.0 - (k * l).cos()) / k], k * l)
    }
}

/// Ego-frame point at Frenet (s, d) of the arc.
fn arc_point(k: f32, s: f32, d: f32) -> [f32; 2] {
    let (p, h) = arc(k, s);
    [p[0] - d * h.sin(), p[1] + d * h.cos()]
}

/// Sets the pixels of a box (centre at Frenet (s, d) on the arc, `len` x `wid` metres) to `p`
/// in one 128 x 128 u8 plane.
fn paint_box(plane: &mut [u8], k: f32, s: f32, d: f32, len: f32, wid: f32, p: u8) {
    let steps_l = (len * 4.0) as i32;
    let steps_w = (wid * 4.0) as i32;
    let size = GRID_SIZE as f32;
    for a in 0..=steps_l {
        for b in 0..=steps_w {
            let q = arc_point(k, s - 0.5 * len + a as f32 * 0.25, d - 0.5 * wid + b as f32 * 0.25);
            let row = (SDC_ROW + 0.5 - PIXELS_PER_M * q[0]).floor();
            let col = (SDC_COL + 0.5 - PIXELS_PER_M * q[1]).floor();
            if (0.0..size).contains(&row) && (0.0..size).contains(&col) {
                plane[row as usize * GRID_SIZE as usize + col as usize] = p;
            }
        }
    }
}

/// A deterministic synthetic batch of `n` problems, with stage-2 occupancy as `opgp eval`
/// makes it (frame 0 now, frames 1..5 predicted; a pedestrian at probability 0.7 is 1 after
/// the ×10 of the published post-processing).
pub fn synthetic_batch(n: usize, seed: u64) -> RefineBatch {
    let mut rng = SplitMix64::new(seed ^ 0x5EED_0F0B_1E55_0001);
    let mut batch = RefineBatch {
        problems: Vec::with_capacity(n),
        occupancy: vec![0; n * REFINE_OCCUPANCY_LEN],
    };
    for b in 0..n {
        let k = rng.uniform(-0.01, 0.01);
        let d_ego = rng.uniform(-0.3, 0.3);
        // The route is the arc shifted so that the ego sits d_ego left of it.
        let route: Vec<[f32; 2]> = (-5..=115).map(|i| arc_point(k, i as f32, -d_ego)).collect();
        let v = rng.uniform(3.0, 15.0);
        let a = rng.uniform(-1.0, 1.0);
        let mut plan = [[0.0f32; 3]; N_STEPS];
        for (i, row) in plan.iter_mut().enumerate() {
            let t = (i + 1) as f32 * 0.1;
            let s = (v * t + 0.5 * a * t * t).max(0.0);
            let dd = d_ego * (-t).exp();
            let p = arc_point(k, s, dd - d_ego);
            *row = [p[0], p[1], k * s];
        }
        let occ = &mut batch.occupancy[b * REFINE_OCCUPANCY_LEN..(b + 1) * REFINE_OCCUPANCY_LEN];
        fn frame(occ: &mut [u8], f: usize) -> &mut [u8] {
            &mut occ[f * GRID_PIXELS..(f + 1) * GRID_PIXELS]
        }
        if rng.chance(0.5) {
            // A vehicle ahead in the corridor, static or slower than the ego.
            let s_obs = rng.uniform(15.0, 45.0);
            let v_obs = if rng.chance(0.5) { 0.0 } else { rng.uniform(0.0, 0.6 * v) };
            let prob = (rng.uniform(0.6, 1.0) * 255.0).round() as u8;
            paint_box(frame(occ, 0), k, s_obs, -d_ego, 4.5, 2.0, 255);
            for f in 0..N_PRED_FRAMES {
                let s_f = s_obs + v_obs * (f + 1) as f32;
                paint_box(frame(occ, f + 1), k, s_f, -d_ego, 4.5, 2.0, prob);
            }
        }
        if rng.chance(0.2) {
            // A pedestrian crossing the route from the right.
            let s_ped = rng.uniform(20.0, 50.0);
            for f in 0..N_PRED_FRAMES {
                let d = -4.0 + 1.2 * (f + 1) as f32 - d_ego;
                paint_box(frame(occ, f + 1), k, s_ped, d, 0.8, 0.8, 255);
            }
        }
        let red_light_station_m =
            if rng.chance(0.3) { Some(rng.uniform(20.0, 60.0)) } else { None };
        batch.problems.push(RefineProblem {
            route,
            plan,
            speed_mps: v,
            accel_mps2: a,
            speed_limit_mps: rng.uniform(10.0, 20.0),
            red_light_station_m,
            ego_length_m: 4.8,
            ego_width_m: 2.0,
        });
    }
    batch
}

/// Every kernel's inputs for a batch: the host preparation ([`prepare`]) and the tables the
/// CPU twins compute from it (column masses, (P, Q), next confident station). Benches and
/// tests feed each kernel (CPU twin or WGSL) from here.
#[derive(Clone, Debug)]
pub struct KernelInputs {
    /// The batch.
    pub batch: RefineBatch,
    /// `[B][S]` station geometry (x, y, t_x, t_y); rejected problems get a placeholder.
    pub geometry: Vec<[f32; 4]>,
    /// `[B][S+2]` reference-line samples, what the GPU path uploads (zeros for a rejected
    /// problem, whose geometry follows as the placeholder).
    pub points: Vec<[f32; 2]>,
    /// `[B]`.
    pub problems: Vec<GnProblem>,
    /// `[B][50]` (ŝ, d̂).
    pub targets: Vec<[f32; 2]>,
    /// `[B][100]` initial positions.
    pub x_init: Vec<f32>,
    /// `[B][6][S]` column masses (CPU twin).
    pub mass: Vec<f32>,
    /// `[B][6][S+1]` (P, Q) (CPU twin).
    pub pq: Vec<[f32; 2]>,
    /// `[B][6][S+1]` next confident station (CPU twin).
    pub next: Vec<u32>,
}

impl KernelInputs {
    /// Prepares `batch` under `cfg` and runs the two table kernels' CPU twins.
    pub fn new(cfg: &RefinerConfig, batch: RefineBatch) -> Self {
        let n = batch.len();
        let s_n = cfg.n_stations as usize;
        let prepared: Vec<Prepared> = batch.problems.iter().map(|p| prepare(cfg, p)).collect();
        let mut geometry = vec![[0.0f32, 0.0, 1.0, 0.0]; n * s_n];
        let mut points = vec![[0.0f32; 2]; n * (s_n + 2)];
        for ((g, pts), p) in geometry.chunks_mut(s_n).zip(points.chunks_mut(s_n + 2)).zip(&prepared)
        {
            if let Some(line) = &p.line {
                for (dst, src) in g.iter_mut().zip(line.geometry()) {
                    *dst = src;
                }
                for (dst, src) in pts.iter_mut().zip(line.samples()) {
                    *dst = src;
                }
            }
        }
        let problems: Vec<GnProblem> = prepared.iter().map(|p| p.problem).collect();
        let fp = cfg.frenet_params(n as u32, 0);
        let mut mass = vec![0.0f32; n * N_FRAMES * s_n];
        cpu::frenet_gather(&fp, &problems, &geometry, &batch.occupancy, &mut mass);
        let mut pq = vec![[0.0f32; 2]; n * N_FRAMES * (s_n + 1)];
        let mut next = vec![0u32; n * N_FRAMES * (s_n + 1)];
        cpu::occupancy_cost(&fp, &mass, &mut pq, &mut next);
        Self {
            targets: prepared.iter().flat_map(|p| p.targets).collect(),
            x_init: prepared.iter().flat_map(|p| p.x_init).collect(),
            problems,
            batch,
            geometry,
            points,
            mass,
            pq,
            next,
        }
    }

    /// The inputs of the GPU pipeline.
    pub fn gpu(&self) -> GpuInputs<'_> {
        GpuInputs {
            points: &self.points,
            occupancy: OccupancyInput::Host(&self.batch.occupancy),
            problems: &self.problems,
            targets: &self.targets,
            x_init: &self.x_init,
        }
    }
}

/// Builds the synthetic batch, refines it once to warm up and `repeats` more times, and
/// reports the median throughput. Runs on `gpu` when given, else on the CPU twins.
pub fn bench_refine(
    opts: &BenchOptions,
    gpu: Option<&GpuContext>,
) -> Result<BenchReport, RefineError> {
    let mut config = RefinerConfig { max_iterations: opts.iters, ..RefinerConfig::default() };
    if opts.no_early_stop {
        config.cost_tol_rel = 0.0;
        config.cost_tol_abs = 0.0;
        config.grad_tol = 0.0;
        config.lambda_max = 1e30;
    }
    let refiner = Refiner::new(config, gpu)?;
    let batch = synthetic_batch(opts.batch, opts.seed);
    let mut last = refiner.refine(&batch)?;
    let mut runs = Vec::with_capacity(opts.repeats.max(1));
    let mut splits = Vec::with_capacity(opts.repeats.max(1));
    for _ in 0..opts.repeats.max(1) {
        let t = Instant::now();
        last = refiner.refine(&batch)?;
        runs.push(t.elapsed().as_secs_f64());
        splits.push(last.timings);
    }
    let mut order: Vec<usize> = (0..runs.len()).collect();
    order.sort_by(|&a, &b| runs[a].total_cmp(&runs[b]));
    let median = order[order.len() / 2];
    let secs = runs[median];
    let count = |t: Termination| last.plans.iter().filter(|p| p.termination == t).count();
    let converged = count(Termination::Converged);
    let n = last.plans.len().max(1) as f64;
    Ok(BenchReport {
        device: if gpu.is_some() { "gpu" } else { "cpu" }.to_string(),
        adapter: gpu.map(|g| g.info.name.clone()),
        batch: opts.batch,
        iters: opts.iters,
        plans_per_s: opts.batch as f64 / secs.max(1e-12),
        seconds_per_batch: secs,
        runs_s: runs,
        timings: splits[median],
        mean_iterations: last.plans.iter().map(|p| f64::from(p.iterations)).sum::<f64>() / n,
        converged,
        stalled: count(Termination::Stalled),
        max_iterations: count(Termination::MaxIterations),
        rejected: count(Termination::NonFiniteInput),
        mean_initial_cost: last.plans.iter().map(|p| f64::from(p.initial_cost)).sum::<f64>() / n,
        mean_final_cost: last.plans.iter().map(|p| f64::from(p.total_cost())).sum::<f64>() / n,
    })
}
