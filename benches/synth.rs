//! Generation speed of `opgp synth`, scenes per second, per family (one thread).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use opgp::synth::{Family, SynthConfig, generate};
use prost::Message;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("synth");
    g.sample_size(10);
    g.throughput(Throughput::Elements(1));
    for family in Family::ALL {
        let cfg = SynthConfig { families: vec![family], ..SynthConfig::default() };
        let mut i = 0u64;
        g.bench_function(format!("generate/{family}"), |b| {
            b.iter(|| {
                i += 1;
                generate(&cfg, 1, i)
            })
        });
    }
    let cfg = SynthConfig::default();
    let mut i = 0u64;
    g.bench_function("generate+encode/mixed", |b| {
        b.iter(|| {
            i += 1;
            generate(&cfg, 1, i).encode_to_vec().len()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
