//! One batch of closed-loop scenes, in lockstep ([`simulate_batch`]), and its metrics into
//! the accumulator ([`evaluate_scenarios`]).
//!
//! Every scene of the batch starts at its current step and all advance together: at each
//! replanning step the features of every network rollout (Vanilla-IL and OPGP of every
//! scene) are built from the simulated scenes in parallel, stage 1 runs once on all of them,
//! stage 2 once on the OPGP ones, and then every rollout (the four methods of every scene)
//! steps `replan_s` in parallel. Scenes with a shorter log finish earlier.
//!
//! Counted, never errors: a scene that cannot be simulated (no usable SDC, too short a log,
//! no route or features at the start) is a skip with its reason; a replan whose features fail
//! later (the ego left every lane: `no_route`) keeps the previous plan and is counted in
//! `replan_failures`; an OPGP replan without a stage-2 problem uses the network plan
//! (`stage2_fallbacks`); agents with unusable logged paths replay the log
//! (`agent_fallbacks`).

use std::collections::BTreeMap;
use std::ops::Range;
use std::time::Instant;

use rayon::prelude::*;

use crate::eval::stage1::{Plan, Stage1Output, predict_checked};
use crate::eval::stage2::{build_refine_batch, route_polyline};
use crate::eval::{EvalConfig, EvalError, Stage1};
use crate::features::{FeatureConfig, Sample, build_sample};
use crate::refine::Refiner;
use crate::shapes::N_STEPS;
use crate::sim::geometry::{add, scale};
use crate::sim::{Driver, Rollout, SIM_DT_S, Scene, SceneGeometry, score};
use crate::womd::Scenario;

use super::{ClosedLoopConfig, ClosedLoopPart, METHODS, Method};

/// A simulated scene: its four rollouts ([`METHODS`] order) and what was counted on the way.
pub struct SceneRollouts<'a> {
    /// The scene.
    pub scene: Scene<'a>,
    /// One rollout per method.
    pub rollouts: Vec<Rollout>,
    /// Replans that kept the previous plan, by reason.
    pub replan_failures: BTreeMap<&'static str, u64>,
    /// Replans of the network methods.
    pub replans: u64,
    /// OPGP replans that used the network plan (no stage-2 problem).
    pub stage2_fallbacks: u64,
}

/// The part of `out` for samples `range` (the flow read back if it stayed on the device).
fn slice_output(out: &Stage1Output, range: Range<usize>) -> Result<Stage1Output, EvalError> {
    let (k, occ, fl) = (out.modes, out.occupancy_len(), out.flow_len());
    let flow = out.host_flow()?;
    Ok(Stage1Output {
        modes: k,
        height: out.height,
        width: out.width,
        occupancy: out.occupancy[range.start * occ..range.end * occ].to_vec(),
        plans: out.plans[range.start * k..range.end * k].to_vec(),
        scores: out.scores[range.start * k..range.end * k].to_vec(),
        flow: if flow.is_empty() {
            Vec::new()
        } else {
            flow[range.start * fl..range.end * fl].to_vec()
        },
        device: None,
    })
}

/// An ego-frame plan of `r`'s current step as scene-local points, vertex 0 the ego.
fn plan_points(scene: &Scene<'_>, r: &Rollout, plan: &Plan) -> Vec<[f64; 2]> {
    let frame = r.ego_frame(scene);
    let mut pts = Vec::with_capacity(N_STEPS + 1);
    pts.push(r.ego.pos);
    for p in plan {
        let (wx, wy) = frame.to_world(f64::from(p[0]), f64::from(p[1]));
        pts.push(scene.local(wx, wy));
    }
    pts
}

/// The sample's reference route (ego frame of `r` now) as scene-local points, every metre.
fn route_points(scene: &Scene<'_>, r: &Rollout, sample: &Sample) -> Vec<[f64; 2]> {
    let frame = r.ego_frame(scene);
    let rt = &sample.route;
    (0..rt.len())
        .step_by(10)
        .map(|i| {
            let (wx, wy) = frame.to_world(f64::from(rt.x[i]), f64::from(rt.y[i]));
            scene.local(wx, wy)
        })
        .collect()
}

/// The constant-velocity plan of `r` now: current speed and heading for 5 s.
fn constant_velocity(r: &Rollout) -> Vec<[f64; 2]> {
    let d = [r.ego.heading.cos(), r.ego.heading.sin()];
    (0..=N_STEPS).map(|i| add(r.ego.pos, scale(d, r.ego.speed * i as f64 * SIM_DT_S))).collect()
}

/// A scene ready to roll, or why not.
fn setup<'a>(
    sc: &'a Scenario,
    features: &FeatureConfig,
    cfg: &ClosedLoopConfig,
) -> Result<(SceneRollouts<'a>, Sample), &'static str> {
    let scene = Scene::new(sc, cfg.horizon_steps(), cfg.replan_steps(), cfg.agents, &cfg.agent)?;
    let after = features.steps_after();
    let rollouts: Vec<Rollout> = METHODS
        .iter()
        .map(|m| {
            let driver = if *m == Method::Log { Driver::Log } else { Driver::Tracker };
            Rollout::new(&scene, driver, m.uses_network().then_some(after))
        })
        .collect();
    let first = rollouts[Method::VanillaIl.index()].sim_scenario().ok_or("no_scenario")?;
    let sample = build_sample(first, features, scene.start).map_err(|e| e.reason())?;
    route_polyline(&sample)?;
    let s = SceneRollouts {
        scene,
        rollouts,
        replan_failures: BTreeMap::new(),
        replans: 0,
        stage2_fallbacks: 0,
    };
    Ok((s, sample))
}

/// Simulates `scenarios` in lockstep (see the module docs). Per scenario: its rollouts, or
/// the reason it was skipped.
pub fn simulate_batch<'a>(
    scenarios: &'a [Scenario],
    features: &FeatureConfig,
    stage1: &dyn Stage1,
    refiner: &Refiner<'_>,
    eval_cfg: &EvalConfig,
    cfg: &ClosedLoopConfig,
    part: &mut ClosedLoopPart,
) -> Result<Vec<Result<SceneRollouts<'a>, &'static str>>, EvalError> {
    cfg.validate()?;
    let tm = &mut part.timings;
    let t_all = Instant::now();
    let t0 = Instant::now();
    let mut slots: Vec<Result<(SceneRollouts<'a>, Option<Sample>), &'static str>> = scenarios
        .par_iter()
        .map(|sc| setup(sc, features, cfg).map(|(s, sample)| (s, Some(sample))))
        .collect();
    tm.features_s += t0.elapsed().as_secs_f64();
    let replan = cfg.replan_steps();
    let net = [Method::Opgp, Method::VanillaIl];
    let mut k = 0;
    loop {
        let active: Vec<usize> = (0..slots.len())
            .filter(|&i| slots[i].as_ref().is_ok_and(|(s, _)| k < s.scene.steps()))
            .collect();
        if active.is_empty() {
            break;
        }
        // Features of the simulated scenes: OPGP's of every active scene, then IL's.
        let t0 = Instant::now();
        let requests: Vec<(usize, Method)> =
            net.iter().flat_map(|&m| active.iter().map(move |&i| (i, m))).collect();
        let built: Vec<Result<Sample, &'static str>> = {
            let slots = &slots;
            requests
                .par_iter()
                .map(|&(i, m)| {
                    let Ok((s, initial)) = &slots[i] else { return Err("skipped") };
                    if k == 0
                        && let Some(sample) = initial
                    {
                        return Ok(sample.clone());
                    }
                    let r = &s.rollouts[m.index()];
                    let sc = r.sim_scenario().ok_or("no_scenario")?;
                    build_sample(sc, features, s.scene.start + k).map_err(|e| e.reason())
                })
                .collect()
        };
        tm.features_s += t0.elapsed().as_secs_f64();
        let mut samples = Vec::new();
        let mut owner: Vec<(usize, Method)> = Vec::new();
        for (&(i, m), b) in requests.iter().zip(built) {
            let Ok((s, _)) = &mut slots[i] else { continue };
            s.replans += 1;
            match b {
                Ok(sample) => {
                    samples.push(sample);
                    owner.push((i, m));
                }
                Err(reason) => *s.replan_failures.entry(reason).or_default() += 1,
            }
        }
        // Stage 1 once, stage 2 once.
        if !samples.is_empty() {
            let t1 = Instant::now();
            let out = predict_checked(stage1, &samples)?;
            tm.stage1_s += t1.elapsed().as_secs_f64();
            tm.stage1_samples += samples.len() as u64;
            let n_opgp = owner.iter().filter(|(_, m)| *m == Method::Opgp).count();
            let t2 = Instant::now();
            let mut refined: Vec<Option<Plan>> = vec![None; n_opgp];
            if n_opgp > 0 {
                let sub = slice_output(&out, 0..n_opgp)?;
                let stage2 = build_refine_batch(&samples[..n_opgp], &sub, eval_cfg)?;
                if !stage2.batch.is_empty() {
                    let r = refiner.refine(&stage2.batch)?;
                    for (scene, plan) in stage2.scenes.iter().zip(&r.plans) {
                        refined[scene.sample] = Some(plan.plan);
                    }
                }
            }
            tm.stage2_s += t2.elapsed().as_secs_f64();
            for (b, &(i, m)) in owner.iter().enumerate() {
                let Ok((s, _)) = &mut slots[i] else { continue };
                let plan = match m {
                    Method::Opgp => refined[b].unwrap_or_else(|| {
                        s.stage2_fallbacks += 1;
                        *out.chosen_plan(b, eval_cfg.plan_selection)
                    }),
                    _ => *out.chosen_plan(b, eval_cfg.plan_selection),
                };
                let r = &mut s.rollouts[m.index()];
                let pts = plan_points(&s.scene, r, &plan);
                let route = route_points(&s.scene, r, &samples[b]);
                r.routes.push((r.k, route));
                r.set_plan(Some(pts));
            }
        }
        // Constant velocity, then everyone steps one replanning period.
        let t3 = Instant::now();
        slots.par_iter_mut().enumerate().for_each(|(i, slot)| {
            let Ok((s, initial)) = slot else { return };
            if !active.contains(&i) {
                return;
            }
            *initial = None;
            let cv = &mut s.rollouts[Method::ConstantVelocity.index()];
            let pts = constant_velocity(cv);
            cv.set_plan(Some(pts));
            for r in &mut s.rollouts {
                for _ in 0..replan {
                    r.step(&s.scene, &cfg.agent, &cfg.tracker);
                }
            }
        });
        tm.sim_s += t3.elapsed().as_secs_f64();
        k += replan;
    }
    tm.total_s += t_all.elapsed().as_secs_f64();
    Ok(slots.into_iter().map(|s| s.map(|(s, _)| s)).collect())
}

/// Simulates `scenarios` and adds their metrics to `part`.
pub fn evaluate_scenarios(
    scenarios: &[Scenario],
    features: &FeatureConfig,
    stage1: &dyn Stage1,
    refiner: &Refiner<'_>,
    eval_cfg: &EvalConfig,
    part: &mut ClosedLoopPart,
) -> Result<(), EvalError> {
    let cfg = part.config.clone();
    let sims = simulate_batch(scenarios, features, stage1, refiner, eval_cfg, &cfg, part)?;
    let t0 = Instant::now();
    let scored: Vec<Result<(&SceneRollouts<'_>, [crate::sim::RolloutMetrics; 4]), &'static str>> =
        sims.par_iter()
            .map(|s| {
                let s = s.as_ref().map_err(|r| *r)?;
                let g = SceneGeometry::new(&s.scene);
                let m: [crate::sim::RolloutMetrics; 4] =
                    std::array::from_fn(|i| score(&s.scene, &g, &s.rollouts[i], &cfg.metrics));
                Ok((s, m))
            })
            .collect();
    let acc = &mut part.accumulator;
    for r in scored {
        match r {
            Err(reason) => acc.skip(reason, 1),
            Ok((s, m)) => {
                acc.add_scene(s.scene.log.scenario_id(), &m);
                for (k, v) in &s.scene.fallbacks {
                    *acc.agent_fallbacks.entry((*k).to_string()).or_default() += v;
                }
                for (k, v) in &s.replan_failures {
                    *acc.replan_failures.entry((*k).to_string()).or_default() += v;
                }
                let unusable: u64 = s.rollouts.iter().map(|r| r.unusable_plans).sum();
                if unusable > 0 {
                    *acc.replan_failures.entry("unusable_plan".to_string()).or_default() +=
                        unusable;
                }
                acc.replans += s.replans;
                acc.stage2_fallbacks += s.stage2_fallbacks;
                part.timings.scene_steps += s.scene.steps() as u64;
            }
        }
    }
    part.timings.metrics_s += t0.elapsed().as_secs_f64();
    part.timings.total_s += t0.elapsed().as_secs_f64();
    Ok(())
}
