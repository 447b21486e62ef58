//! Stage 2 inputs: samples + [`Stage1Output`] → [`RefineBatch`].
//!
//! Per sample the refiner gets the chosen plan (`EvalConfig::plan_selection`), the reference
//! route (the sample's 0.1 m stations, behind and ahead of the ego), the current speed and
//! acceleration, the speed limit, the red-light stop station, the SDC's length, the predicted
//! occupancy `[4][5][128]²` and the current observed occupancy `[3][128]²`. A sample whose
//! route is unusable is left out with a reason (counted as a skip by the caller), never an
//! error.

use rayon::prelude::*;

use crate::features::Sample;
use crate::metrics::occupancy::flow_warp_at;
use crate::refine::{RefineBatch, RefineProblem};
use crate::shapes::{GRID_PIXELS, N_CLASSES, N_CURRENT_CLASSES, N_FRAMES, N_PRED_FRAMES};

use super::config::OccupancySource;
use super::stage1::{Stage1Output, current_occupancy, ego_motion};
use super::{EvalConfig, EvalError};

/// Skip reason: the route has fewer than two distinct finite stations.
pub const NO_ROUTE: &str = "no_route";

/// A sample that went into the refine batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage2Scene {
    /// Index of the sample in the evaluated batch.
    pub sample: usize,
    /// Its problem (also in the batch, same order).
    pub problem: RefineProblem,
}

/// The route as a polyline, or why it cannot serve as a reference line.
pub fn route_polyline(sample: &Sample) -> Result<Vec<[f32; 2]>, &'static str> {
    let r = &sample.route;
    let pts: Vec<[f32; 2]> = r.x.iter().zip(&r.y).map(|(&x, &y)| [x, y]).collect();
    if pts.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(NO_ROUTE);
    }
    let distinct = pts.windows(2).any(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) > 1e-6);
    if pts.len() < 2 || !distinct {
        return Err(NO_ROUTE);
    }
    Ok(pts)
}

/// Speed limit for the progress cost: the limit at the ego's station, else the first positive
/// one ahead, else `fallback_speed_limit_factor` × the current speed.
pub fn speed_limit(sample: &Sample, speed: f32, cfg: &EvalConfig) -> f32 {
    let r = &sample.route;
    let ego = (r.ego_index as usize).min(r.speed_limit.len());
    r.speed_limit[ego..]
        .iter()
        .copied()
        .find(|v| v.is_finite() && *v > 0.0)
        .unwrap_or(cfg.fallback_speed_limit_factor * speed.max(0.0))
}

/// The SDC's logged length and width at the anchor step (agent 0), metres (0 where missing).
pub fn ego_size(sample: &Sample) -> [f32; 2] {
    let s = &sample.agents.size;
    [s.first().copied().unwrap_or(0.0), s.get(1).copied().unwrap_or(0.0)]
}

/// The SDC's size for stage 2 and the collision rules: its logged size, or
/// [`EvalConfig::default_sdc_size_m`] where that is missing, zero, negative or not finite;
/// the flag says which.
pub fn sdc_size(sample: &Sample, cfg: &EvalConfig) -> ([f32; 2], bool) {
    let logged = ego_size(sample);
    if logged.iter().all(|v| v.is_finite() && *v > 0.0) {
        (logged, false)
    } else {
        (cfg.default_sdc_size_m, true)
    }
}

/// Stage 2's batch and what went into it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stage2Batch {
    /// The refiner's input.
    pub batch: RefineBatch,
    /// The samples in it, in batch order.
    pub scenes: Vec<Stage2Scene>,
    /// Samples left out: (index in the evaluated batch, reason).
    pub skips: Vec<(usize, &'static str)>,
}

/// The refine problem of sample `b`, or why it has none.
pub fn refine_problem(
    sample: &Sample,
    out: &Stage1Output,
    b: usize,
    cfg: &EvalConfig,
) -> Result<RefineProblem, &'static str> {
    let route = route_polyline(sample)?;
    let ([vx, _], accel) = ego_motion(sample);
    // The refiner's v0 is the speed along the ego heading (0 in this frame).
    Ok(RefineProblem {
        route,
        plan: *out.chosen_plan(b, cfg.plan_selection),
        speed_mps: vx,
        accel_mps2: accel,
        speed_limit_mps: speed_limit(sample, vx, cfg),
        red_light_station_m: sample.route.red_light_s(),
        ego_length_m: sdc_size(sample, cfg).0[0],
        ego_width_m: sdc_size(sample, cfg).0[1],
    })
}

/// The published test-time post-processing (OPGP-REFERENCE §6.1, `flow_warp`) of one
/// sample's occupancy `[4][5][H][W]` with its predicted backward flow `[2][5][H][W]`: each
/// observed class's probability at frame t is multiplied by the occupancy its flow traces
/// back to, the current observed occupancy for t = 1 s and the (unwarped) prediction of
/// frame t − 1 after. Mass the flow cannot explain (a moving car predicted where it stands
/// now) is removed; nothing is added. Differences from the released code, on purpose: the
/// origin is the 128 grid itself (its 256-grid 2:1 sampling is a bug), sampling is bilinear
/// ([`crate::metrics::occupancy::flow_warp`], the Waymo metric's; it halves the edge cells of a traced box, which the
/// 0.3 threshold then drops, so obstacles come out a cell thinner than with the released
/// nearest sampling), and the occluded channel, whose agents have no observed origin, is
/// kept as predicted instead of being merged into vehicles. Grids of another shape than
/// `[4][5][H][W]` / `[2][5][H][W]` on the sample's grid are returned unwarped (stage 2
/// refuses them anyway).
pub fn flow_warped(sample: &Sample, occupancy: &[f32], flow: &[f32]) -> Vec<f32> {
    let current = current_occupancy(sample);
    let (h, w) = (sample.history.height, sample.history.width);
    let n = h * w;
    let mut out = occupancy.to_vec();
    if occupancy.len() != N_CLASSES * N_PRED_FRAMES * n
        || flow.len() != 2 * N_PRED_FRAMES * n
        || current.len() != 3 * n
    {
        return out;
    }
    for t in 0..N_PRED_FRAMES {
        for c in 0..3 {
            let plane = c * N_PRED_FRAMES + t;
            let origin = if t == 0 {
                &current[c * n..(c + 1) * n]
            } else {
                &occupancy[(plane - 1) * n..plane * n]
            };
            for (i, p) in out[plane * n..(plane + 1) * n].iter_mut().enumerate() {
                if *p != 0.0 {
                    let d = [flow[t * n + i], flow[(N_PRED_FRAMES + t) * n + i]];
                    *p *= flow_warp_at(origin, h, w, i / w, i % w, d).clamp(0.0, 1.0);
                }
            }
        }
    }
    out
}

/// Whether each observed class (vehicle, pedestrian, cyclist) is present now: some cell of
/// the current observed occupancy (`current`, the SDC removed) is occupied. The published
/// code's `type_mask`, which gates the ×10 of pedestrians and cyclists.
pub fn classes_present(current: &[f32], n: usize) -> [bool; N_CURRENT_CLASSES] {
    std::array::from_fn(|c| {
        current.get(c * n..(c + 1) * n).is_some_and(|p| p.iter().any(|&v| v > 0.0))
    })
}

/// An occupancy in [0, 1] as the refiner's u8 (NaN, which no sane network produces, reads as
/// occupied: stage 2 stays conservative rather than driving through a broken prediction).
fn to_u8(o: f32) -> u8 {
    if o.is_nan() { 255 } else { (o.clamp(0.0, 1.0) * 255.0).round() as u8 }
}

/// Frame 0 of the stage-2 occupancy: 255 where any agent other than the SDC is now.
fn current_frame(current: &[f32], n: usize, out: &mut [u8]) {
    for (cell, o) in out[..n].iter_mut().enumerate() {
        let any =
            (0..N_CURRENT_CLASSES).any(|c| current.get(c * n + cell).is_some_and(|&v| v > 0.0));
        *o = if any { 255 } else { 0 };
    }
}

/// One sample's stage-1 grids as [`predicted_cell`] reads them (all on the sample's H x W
/// grid, `n = H·W`).
#[derive(Clone, Copy, Debug)]
pub struct CellInputs<'a> {
    /// Occupancy probabilities `[4][5][n]` (vehicle, pedestrian, cyclist, occluded).
    pub pred: &'a [f32],
    /// Backward flow `[2][5][n]` to warp with, or `None` for no warp.
    pub flow: Option<&'a [f32]>,
    /// The current observed occupancy `[3][n]` ([`current_occupancy`]).
    pub current: &'a [f32],
    /// [`classes_present`] of `current`.
    pub present: [bool; N_CURRENT_CLASSES],
    /// Grid rows H.
    pub height: usize,
    /// Grid columns W.
    pub width: usize,
}

/// Stage 2's u8 value of predicted frame `t` (0..5, i.e. t + 1 seconds) at `cell`, before the
/// SDC's own cells are zeroed: the per-cell arithmetic of [`stage2_occupancy`], and the CPU
/// twin of `predicted_cell` in `shaders/stage2_occupancy.wgsl` (same operations in the same
/// order, Rust's NaN semantics included). A class plane is warped only where its threshold
/// can keep it (warping only lowers a value, so the cells the thresholds drop need no warp;
/// the pedestrian and cyclist terms below their floor enter unwarped, as before the
/// refactoring into cells).
pub fn predicted_cell(inp: &CellInputs<'_>, cfg: &EvalConfig, t: usize, cell: usize) -> u8 {
    let (h, w) = (inp.height, inp.width);
    let n = h * w;
    let at = |c: usize| (c * N_PRED_FRAMES + t) * n + cell;
    let warped = |c: usize, p: f32| -> f32 {
        match inp.flow {
            Some(f) if p != 0.0 => {
                let origin = if t == 0 {
                    &inp.current[c * n..(c + 1) * n]
                } else {
                    &inp.pred[(c * N_PRED_FRAMES + t - 1) * n..(c * N_PRED_FRAMES + t) * n]
                };
                let d = [f[t * n + cell], f[(N_PRED_FRAMES + t) * n + cell]];
                p * flow_warp_at(origin, h, w, cell / w, cell % w, d).clamp(0.0, 1.0)
            }
            _ => p,
        }
    };
    let (p0_raw, p3) = (inp.pred[at(0)], inp.pred[at(3)]);
    let p0 =
        if (p0_raw + p3).min(1.0) >= cfg.occupancy_threshold { warped(0, p0_raw) } else { p0_raw };
    let v = (p0 + p3).clamp(0.0, 1.0);
    let mut x = if v >= cfg.occupancy_threshold { v } else { 0.0 };
    for c in 1..3 {
        if inp.present[c] {
            let raw = inp.pred[at(c)];
            let pc = if (cfg.vru_gain * raw).min(1.0) >= cfg.occupancy_floor {
                warped(c, raw)
            } else {
                raw
            };
            x += cfg.vru_gain * pc;
        }
    }
    let x = if x.is_nan() { x } else { x.clamp(0.0, 1.0) };
    if x < cfg.occupancy_floor { 0 } else { to_u8(x) }
}

/// The network's occupancy as stage 2 sees it, `[6][H][W]` u8 (frame 0 the current observed
/// occupancy, frames 1..5 the prediction), the published code's post-processing
/// (OPGP-REFERENCE §6.1-6.2), cell by cell ([`predicted_cell`]; the GPU path runs the same
/// arithmetic in `shaders/stage2_occupancy.wgsl`):
/// 1. flow-warped (as [`flow_warped`]) when [`EvalConfig::flow_warp`] is set and the model
///    predicts flow;
/// 2. per frame, vehicles and occluded merged, v = clamp(p_vehicle + p_occluded, 0, 1), kept
///    where v ≥ [`EvalConfig::occupancy_threshold`]; plus [`EvalConfig::vru_gain`]·p for
///    pedestrians and cyclists where the class is present now ([`classes_present`]); clamped
///    to 1; values below [`EvalConfig::occupancy_floor`] dropped;
/// 3. every cell under the SDC's own box at the current step zeroed. A network smears some
///    probability over the ego's own footprint; no plan can move out of an obstacle it is
///    standing on, so left in, such mass only makes the safety cost unsatisfiable.
pub fn stage2_occupancy(
    sample: &Sample,
    pred: &[f32],
    flow: Option<&[f32]>,
    current: &[f32],
    cfg: &EvalConfig,
) -> Vec<u8> {
    let n = sample.history_ego.plane_len();
    let mut out = vec![0u8; N_FRAMES * n];
    if pred.len() != N_CLASSES * N_PRED_FRAMES * n {
        return out;
    }
    let t_last = sample.history_ego.planes.saturating_sub(1);
    let ego = sample.history_ego.plane_u8(t_last);
    let free = |cell: usize| ego.get(cell).is_none_or(|&e| e == 0);
    let (h, w) = (sample.history.height, sample.history.width);
    // Grids of another shape are left unwarped (stage 2 refuses them anyway).
    let flow = flow.filter(|f| {
        cfg.flow_warp && h * w == n && f.len() == 2 * N_PRED_FRAMES * n && current.len() == 3 * n
    });
    let inp = CellInputs {
        pred,
        flow,
        current,
        present: classes_present(current, n),
        height: h,
        width: w,
    };
    current_frame(current, n, &mut out);
    for t in 0..N_PRED_FRAMES {
        let dst = &mut out[(t + 1) * n..(t + 2) * n];
        for (cell, o) in dst.iter_mut().enumerate() {
            if free(cell) {
                *o = predicted_cell(&inp, cfg, t, cell);
            }
        }
    }
    out
}

/// The logged future as stage 2's occupancy (`opgp eval --occupancy oracle`), `[6][H][W]` u8:
/// frame 0 the current observed occupancy, frames 1..5 the ground truth the collision rule
/// is scored against ([`super::accumulate::collision_grid`]: every class, observed and
/// occluded, the SDC removed), 255 where occupied. It separates stage 2's quality from the
/// network's: no warp, no threshold, nothing to predict.
pub fn oracle_occupancy(sample: &Sample, current: &[f32]) -> Vec<u8> {
    let n = sample.history_ego.plane_len();
    let mut out = vec![0u8; N_FRAMES * n];
    current_frame(current, n, &mut out);
    let truth = super::accumulate::collision_grid(sample);
    for (o, &v) in out[n..].iter_mut().zip(&truth) {
        *o = if v > 0.0 { 255 } else { 0 };
    }
    out
}

/// Builds the refine batch of `samples` (stage-1 output `out`, already validated).
pub fn build_refine_batch(
    samples: &[Sample],
    out: &Stage1Output,
    cfg: &EvalConfig,
) -> Result<Stage2Batch, EvalError> {
    if out.height * out.width != GRID_PIXELS {
        return Err(EvalError::Config(format!(
            "the refiner needs the network's 128x128 grid, the samples have {}x{}",
            out.height, out.width
        )));
    }
    // The flow, read back where the network left it on the device (network occupancy only).
    let flow = match cfg.occupancy_source {
        OccupancySource::Network => out.host_flow()?,
        OccupancySource::Oracle => std::borrow::Cow::Borrowed(&[][..]),
    };
    let fl = out.flow_len();
    // Per-sample grids (the flow warp is most of the work) in parallel, then in batch order.
    let prepared: Vec<_> = samples
        .par_iter()
        .enumerate()
        .map(|(b, s)| {
            refine_problem(s, out, b, cfg).map(|p| {
                let current = current_occupancy(s);
                let occupancy = match cfg.occupancy_source {
                    OccupancySource::Network => {
                        let f = flow.get(b * fl..(b + 1) * fl);
                        stage2_occupancy(s, out.occupancy_of(b), f, &current, cfg)
                    }
                    OccupancySource::Oracle => oracle_occupancy(s, &current),
                };
                (p, occupancy)
            })
        })
        .collect();
    let mut batch = RefineBatch::default();
    let mut scenes = Vec::new();
    let mut skips = Vec::new();
    for (b, r) in prepared.into_iter().enumerate() {
        match r {
            Ok((problem, occupancy)) => {
                batch.problems.push(problem.clone());
                batch.occupancy.extend(occupancy);
                scenes.push(Stage2Scene { sample: b, problem });
            }
            Err(reason) => skips.push((b, reason)),
        }
    }
    Ok(Stage2Batch { batch, scenes, skips })
}

/// Stage 2 of one evaluated batch: what was refined and what was skipped.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage2Run {
    /// The samples refined, in batch order (`refined.plans[i]` belongs to `scenes[i]`).
    pub scenes: Vec<Stage2Scene>,
    /// Samples left out: (index in the evaluated batch, reason).
    pub skips: Vec<(usize, &'static str)>,
    /// The refined plans; `None` when no sample had a problem.
    pub refined: Option<crate::refine::RefinedBatch>,
    /// Whether the occupancy was made on the device from the network's buffers
    /// ([`super::stage2_device`]) rather than on the host.
    pub on_device: bool,
}

/// Builds and refines stage 2 of `samples`: on the device from the network's buffers where
/// [`super::stage2_device::DeviceStage2::build`] says that path applies, else on the host
/// ([`build_refine_batch`], then [`crate::refine::Refiner::refine`]).
pub fn run_stage2(
    samples: &[Sample],
    out: &Stage1Output,
    cfg: &EvalConfig,
    refiner: &crate::refine::Refiner<'_>,
) -> Result<Stage2Run, EvalError> {
    if let Some(d) = super::stage2_device::DeviceStage2::build(samples, out, cfg, refiner)? {
        let refined = d.refine(refiner)?;
        return Ok(Stage2Run { scenes: d.scenes, skips: d.skips, refined, on_device: true });
    }
    let Stage2Batch { batch, scenes, skips } = build_refine_batch(samples, out, cfg)?;
    let refined = if batch.is_empty() { None } else { Some(refiner.refine(&batch)?) };
    Ok(Stage2Run { scenes, skips, refined, on_device: false })
}
