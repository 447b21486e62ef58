//! Criterion benches of the stage-2 refiner: each kernel's CPU twin and the whole
//! `Refiner::refine` (CPU twins and GPU), for B in {1, 64, 1024}. `OPGP_BENCH_SMOKE=1` runs B = 8
//! only (CI). GPU rows run on `GpuContext::new(GpuOptions::from_env())` when an adapter
//! exists; on a software adapter (lavapipe) they stop at B = 64 unless `OPGP_BENCH_FULL=1`.
//! The GPU rows are wall clock (upload, dispatch, readback); where the device has
//! TIMESTAMP_QUERY the end-to-end group also prints each kernel's GPU time.
//!
//! The CPU-twin rows of the single kernels are one thread (the twin over all B problems); the
//! end-to-end CPU row is the refiner's real path (rayon over problems).

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use opgp::gpu::{GpuContext, GpuOptions};
use opgp::refine::bench::{KernelInputs, synthetic_batch};
use opgp::refine::layout::GnSummary;
use opgp::refine::{N_VARS, Refiner, RefinerConfig, cpu};

fn sizes() -> Vec<usize> {
    if std::env::var_os("OPGP_BENCH_SMOKE").is_some() { vec![8] } else { vec![1, 64, 1024] }
}

fn gpu_sizes(gpu: &GpuContext) -> Vec<usize> {
    let full = std::env::var_os("OPGP_BENCH_FULL").is_some();
    sizes().into_iter().filter(|&n| full || !gpu.is_software() || n <= 64).collect()
}

fn kernels(c: &mut Criterion) {
    let cfg = RefinerConfig::default();
    let g = GpuContext::new(&GpuOptions::from_env()).ok();
    if let Some(ctx) = &g {
        eprintln!("refine benches: GPU rows on {}", ctx.summary());
    }
    for &n in &sizes() {
        let fx = KernelInputs::new(&cfg, synthetic_batch(n, 3));
        let fp = cfg.frenet_params(n as u32, 0);
        let gp = cfg.gn_params(n as u32);

        let mut grp = c.benchmark_group("frenet_gather");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let mut mass = fx.mass.clone();
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| {
                cpu::frenet_gather(&fp, &fx.problems, &fx.geometry, &fx.batch.occupancy, &mut mass)
            })
        });
        grp.finish();

        let mut grp = c.benchmark_group("occupancy_cost");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let (mut pq, mut next) = (fx.pq.clone(), fx.next.clone());
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| cpu::occupancy_cost(&fp, &fx.mass, &mut pq, &mut next))
        });
        grp.finish();

        let mut grp = c.benchmark_group("gauss_newton");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let mut x = vec![0.0; n * N_VARS];
        let mut s = vec![GnSummary::default(); n];
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| {
                cpu::gauss_newton(
                    &gp,
                    &fx.problems,
                    &fx.targets,
                    &fx.pq,
                    &fx.next,
                    &fx.x_init,
                    &mut x,
                    &mut s,
                )
            })
        });
        grp.finish();

        let mut grp = c.benchmark_group("refine");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let cpu_refiner = Refiner::new(cfg.clone(), None).expect("cpu refiner");
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| cpu_refiner.refine(&fx.batch).expect("refine"))
        });
        if let Some(ctx) = g.as_ref().filter(|ctx| gpu_sizes(ctx).contains(&n)) {
            let r = Refiner::new(cfg.clone(), Some(ctx)).expect("gpu refiner");
            if let Ok(out) = r.refine(&fx.batch)
                && let Some(k) = out.timings.gpu_kernel_s
            {
                eprintln!(
                    "refine gpu B={n}: GPU time gather {:.4} s, cost {:.4} s, gauss_newton {:.4} s",
                    k[0], k[1], k[2]
                );
            }
            grp.bench_function(BenchmarkId::new("gpu", n), |b| {
                b.iter(|| r.refine(&fx.batch).expect("gpu refine"))
            });
        }
        grp.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    targets = kernels
}
criterion_main!(benches);
