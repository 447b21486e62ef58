//! `opgp eval` throughput on the bundled 24-scene shard, by stage, as the default main job runs
//! it on a CPU: stage 1 (the bundled small network on burn-ndarray, and the constant-velocity
//! baseline for scale), stage 2 (flow warp, refine batch and the refiner's CPU twins on the
//! network's output), metrics, and the whole pipeline (reading and featurising included).
//! Scenes per second = elements/s.

use std::path::PathBuf;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use opgp::eval::accumulate::EvalAccumulator;
use opgp::eval::{
    BUNDLED_MODEL, ConstantVelocity, EvalConfig, EvalInput, EvalOptions, NetworkStage1, Stage1,
    build_refine_batch, evaluate,
};
use opgp::features::{FeatureConfig, Sample, build_sample};
use opgp::refine::{Refiner, RefinerConfig};
use opgp::womd::tfrecord::{ReaderOptions, read_scenarios};

fn asset(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn bundled() -> PathBuf {
    asset("assets/data/val/synth-00000-of-00001.tfrecord")
}

fn samples() -> Vec<Sample> {
    let cfg = FeatureConfig::opgp();
    let scs = read_scenarios(bundled(), ReaderOptions::default()).expect("bundled shard reads");
    scs.iter().filter_map(|s| build_sample(s, &cfg, s.current_time_index() as usize).ok()).collect()
}

fn bench(c: &mut Criterion) {
    let samples = samples();
    let n = samples.len() as u64;
    let cfg = EvalConfig::default();
    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let net = NetworkStage1::load(&asset(BUNDLED_MODEL), burn::tensor::Device::ndarray())
        .expect("the bundled model loads");
    let out = net.predict(&samples).expect("predict");
    let mut g = c.benchmark_group("eval");
    g.sample_size(10);
    g.throughput(Throughput::Elements(n));
    g.bench_function("stage1_bundled_network_24_scenes", |b| {
        b.iter(|| net.predict(&samples).expect("predict"))
    });
    g.bench_function("stage1_cv_24_scenes", |b| {
        b.iter(|| ConstantVelocity.predict(&samples).expect("predict"))
    });
    g.bench_function("stage2_cpu_24_scenes", |b| {
        b.iter(|| {
            let b = build_refine_batch(&samples, &out, &cfg).expect("batch");
            refiner.refine(&b.batch).expect("refine")
        })
    });
    let b = build_refine_batch(&samples, &out, &cfg).expect("batch");
    let (scenes, refined) = (&b.scenes, refiner.refine(&b.batch).expect("refine"));
    g.bench_function("metrics_24_scenes", |b| {
        b.iter(|| {
            let mut acc = EvalAccumulator::new(&cfg);
            for (s, p) in scenes.iter().zip(&refined.plans) {
                acc.add_scene(&samples[s.sample], &out, s.sample, p, &cfg).expect("metrics");
            }
            acc
        })
    });
    let input = EvalInput::TfRecord { files: vec![bundled()], features: FeatureConfig::opgp() };
    g.bench_function("end_to_end_24_scenes", |b| {
        b.iter(|| evaluate(&input, &net, &refiner, &EvalOptions::default()).expect("evaluate"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
