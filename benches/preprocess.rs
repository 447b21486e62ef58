//! Preprocessing speed on one core: Scenario → Sample (rasters, vectors, route), the cache
//! encoding, and bytes per sample. Uses the real WOMD scenario in `../shared/womd` when present,
//! otherwise a hand-made one (numbers then are not comparable with the README's).
//!
//! `cargo bench --bench preprocess`; criterion reports samples/s as "elem/s".

#[path = "../tests/common/mod.rs"]
mod common;

use common::scenes as support;

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use opgp::cache::{decode_sample, encode_sample};
use opgp::features::{FeatureConfig, build_sample};
use opgp::womd::proto::Scenario;

fn scenario() -> (Scenario, &'static str) {
    match support::real_scenario() {
        Some(s) => (s, "real"),
        None => {
            let mk = |id: i32, x: f64, y: f64| {
                support::track(
                    id,
                    1,
                    (0..91)
                        .map(|s| support::state(x + 0.5 * s as f64, y, 0.0, 4.5, 2.0, 5.0, 0.0))
                        .collect(),
                )
            };
            (
                support::straight_scene(
                    8.0,
                    (1..40)
                        .map(|i| {
                            mk(i, -30.0 + 3.0 * f64::from(i), if i % 2 == 0 { 3.5 } else { -3.5 })
                        })
                        .collect(),
                ),
                "hand-made",
            )
        }
    }
}

fn bench(c: &mut Criterion) {
    let (sc, kind) = scenario();
    let mut g = c.benchmark_group(format!("preprocess_{kind}"));
    g.throughput(Throughput::Elements(1));
    for (name, cfg) in [("opgp", FeatureConfig::opgp()), ("challenge", FeatureConfig::challenge())]
    {
        let sample = build_sample(&sc, &cfg, 10).expect("sample");
        let bytes = encode_sample(&sample);
        eprintln!("{kind} scenario, {name} config: {} bytes per cached sample", bytes.len());
        g.bench_function(format!("build_sample_{name}"), |b| {
            b.iter(|| build_sample(black_box(&sc), &cfg, 10).expect("sample"))
        });
        g.bench_function(format!("encode_{name}"), |b| {
            b.iter(|| encode_sample(black_box(&sample)))
        });
        g.bench_function(format!("decode_{name}"), |b| {
            b.iter(|| decode_sample(black_box(&bytes)).expect("decode"))
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
