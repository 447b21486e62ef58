//! Closed-loop throughput in simulated scene-steps per second (one scene-step = one 0.1 s
//! step of a scene's four rollouts: log, constant velocity, Vanilla-IL, OPGP), on the bundled
//! shard: the simulator alone (agents, IDM, tracker; the plans fixed), a whole batch with the
//! constant-velocity stage 1 (features of every replan, stage 2, simulation, metrics, no
//! network), and a whole batch with the bundled tiny network. Scene-steps/s = elements/s.

use std::path::PathBuf;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use opgp::eval::closed_loop::{ClosedLoopConfig, ClosedLoopPart, evaluate_scenarios};
use opgp::eval::{BUNDLED_MODEL, ConstantVelocity, EvalConfig, NetworkStage1};
use opgp::features::FeatureConfig;
use opgp::refine::{Refiner, RefinerConfig};
use opgp::sim::{AgentConfig, AgentMode, Driver, Rollout, Scene, TrackerConfig};
use opgp::womd::Scenario;
use opgp::womd::tfrecord::{ReaderOptions, read_scenarios};

fn asset(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn bench(c: &mut Criterion) {
    let scenes: Vec<Scenario> = read_scenarios(
        asset("assets/data/val/synth-00000-of-00001.tfrecord"),
        ReaderOptions::default(),
    )
    .expect("bundled shard reads");
    let cfg = ClosedLoopConfig::default();
    let steps: u64 = scenes
        .iter()
        .filter_map(|s| Scene::new(s, 80, 10, AgentMode::Idm, &cfg.agent).ok())
        .map(|s| s.steps() as u64)
        .sum();
    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let (features, eval_cfg) = (FeatureConfig::opgp(), EvalConfig::default());
    let mut g = c.benchmark_group("closed_loop");
    g.sample_size(10);
    g.throughput(Throughput::Elements(steps));
    g.bench_function("simulator_only_24_scenes", |b| {
        b.iter(|| {
            for sc in &scenes {
                let Ok(scene) = Scene::new(sc, 80, 10, AgentMode::Idm, &AgentConfig::default())
                else {
                    continue;
                };
                for driver in [Driver::Log, Driver::Tracker, Driver::Tracker, Driver::Tracker] {
                    let mut r = Rollout::new(&scene, driver, None);
                    let p = r.ego;
                    let plan = (0..=50)
                        .map(|i| {
                            [
                                p.pos[0] + p.heading.cos() * p.speed * 0.1 * i as f64,
                                p.pos[1] + p.heading.sin() * p.speed * 0.1 * i as f64,
                            ]
                        })
                        .collect();
                    r.set_plan(Some(plan));
                    while !r.done(&scene) {
                        r.step(&scene, &cfg.agent, &TrackerConfig::default());
                    }
                }
            }
        })
    });
    g.bench_function("batch_cv_stage1_24_scenes", |b| {
        b.iter(|| {
            let mut part = ClosedLoopPart::new(&cfg);
            for chunk in scenes.chunks(8) {
                evaluate_scenarios(
                    chunk,
                    &features,
                    &ConstantVelocity,
                    &refiner,
                    &eval_cfg,
                    &mut part,
                )
                .expect("closed loop");
            }
            part
        })
    });
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let net = NetworkStage1::load(&asset(BUNDLED_MODEL), burn::tensor::Device::ndarray())
        .expect("the bundled model loads");
    let few = &scenes[..8];
    let few_steps: u64 = few
        .iter()
        .filter_map(|s| Scene::new(s, 80, 10, AgentMode::Idm, &cfg.agent).ok())
        .map(|s| s.steps() as u64)
        .sum();
    g.throughput(Throughput::Elements(few_steps));
    g.bench_function("batch_tiny_network_8_scenes", |b| {
        b.iter(|| {
            let mut part = ClosedLoopPart::new(&cfg);
            evaluate_scenarios(few, &features, &net, &refiner, &eval_cfg, &mut part)
                .expect("closed loop");
            part
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
