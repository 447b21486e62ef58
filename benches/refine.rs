//! Criterion benches of the stage-2 refiner: each kernel (CPU twin vs GPU) and the whole
//! `Refiner::refine`, for B in {1, 64, 1024}. `OPGP_BENCH_SMOKE=1` runs B = 8 only (CI). GPU
//! rows run on `GpuContext::new(GpuOptions::from_env())` when an adapter exists; on a
//! software adapter (lavapipe) they stop at B = 64 unless `OPGP_BENCH_FULL=1`, because one
//! B = 1024 batch takes ~25 s there. The GPU rows are wall clock (upload, dispatch, readback);
//! where the device has TIMESTAMP_QUERY the end-to-end group also prints the kernels' GPU time.
//!
//! The CPU-twin rows of the single kernels are one thread (the twin over all B problems); the
//! end-to-end CPU row is the refiner's real path (rayon over problems).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use opgp::gpu::kernels::RefineKernels;
use opgp::gpu::layout::{GnProblem, GnSummary};
use opgp::gpu::{GpuContext, GpuOptions};
use opgp::refine::batch::prepare;
use opgp::refine::bench::synthetic_batch;
use opgp::refine::{N_VARS, RefineBatch, Refiner, RefinerConfig, cpu};
use opgp::shapes::N_FRAMES;

fn sizes() -> Vec<usize> {
    if std::env::var_os("OPGP_BENCH_SMOKE").is_some() { vec![8] } else { vec![1, 64, 1024] }
}

fn gpu_sizes(gpu: &GpuContext) -> Vec<usize> {
    let full = std::env::var_os("OPGP_BENCH_FULL").is_some();
    sizes().into_iter().filter(|&n| full || !gpu.is_software() || n <= 64).collect()
}

/// A batch with every kernel's inputs precomputed by the CPU twins.
struct Fixture {
    batch: RefineBatch,
    geometry: Vec<[f32; 4]>,
    c_ogm: Vec<f32>,
    pq: Vec<[f32; 2]>,
    flags: Vec<u32>,
    problems: Vec<GnProblem>,
    targets: Vec<[f32; 2]>,
    u_init: Vec<f32>,
}

fn fixture(cfg: &RefinerConfig, n: usize) -> Fixture {
    let batch = synthetic_batch(n, 3);
    let prepared: Vec<_> = batch.problems.iter().map(|p| prepare(cfg, p)).collect();
    let geometry: Vec<[f32; 4]> =
        prepared.iter().flat_map(|p| p.line.as_ref().expect("valid").geometry()).collect();
    let fp = cfg.frenet_params(n as u32, 0);
    let mut c_ogm = vec![0.0; n * N_FRAMES * (cfg.n_stations * cfg.n_lateral) as usize];
    cpu::frenet_gather(&fp, &geometry, &batch.occupancy, &batch.current_occupancy, &mut c_ogm);
    let mut pq = vec![[0.0; 2]; n * N_FRAMES * (cfg.n_stations as usize + 1)];
    let (mut i_safe, mut flags) = (vec![0; n * N_FRAMES], vec![0; n * N_FRAMES]);
    cpu::occupancy_cost(&fp, &c_ogm, &mut pq, &mut i_safe, &mut flags);
    Fixture {
        problems: prepared.iter().map(|p| p.problem).collect(),
        targets: prepared.iter().flat_map(|p| p.targets).collect(),
        u_init: prepared.iter().flat_map(|p| p.u_init).collect(),
        batch,
        geometry,
        c_ogm,
        pq,
        flags,
    }
}

fn gpu() -> Option<(GpuContext, RefineKernels)> {
    let ctx = GpuContext::new(&GpuOptions::from_env()).ok()?;
    let kernels = RefineKernels::new(&ctx).ok()?;
    eprintln!("refine benches: GPU rows on {}", ctx.summary());
    Some((ctx, kernels))
}

fn time_gpu<T>(iters: u64, mut f: impl FnMut() -> T) -> Duration {
    let t = Instant::now();
    for _ in 0..iters {
        black_box(f());
    }
    t.elapsed()
}

fn kernels(c: &mut Criterion) {
    let cfg = RefinerConfig::default();
    let g = gpu();
    for &n in &sizes() {
        let fx = fixture(&cfg, n);
        let fp = cfg.frenet_params(n as u32, 0);
        let gp = cfg.gn_params(n as u32);
        let on_gpu = g.as_ref().filter(|(ctx, _)| gpu_sizes(ctx).contains(&n));

        let mut grp = c.benchmark_group("frenet_gather");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let mut out = vec![0.0; fx.c_ogm.len()];
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| {
                cpu::frenet_gather(
                    &fp,
                    &fx.geometry,
                    &fx.batch.occupancy,
                    &fx.batch.current_occupancy,
                    &mut out,
                )
            })
        });
        if let Some((ctx, k)) = on_gpu {
            grp.bench_function(BenchmarkId::new("gpu", n), |b| {
                b.iter_custom(|it| {
                    time_gpu(it, || {
                        k.gather.run(
                            ctx,
                            &fp,
                            &fx.geometry,
                            &fx.batch.occupancy,
                            &fx.batch.current_occupancy,
                        )
                    })
                })
            });
        }
        grp.finish();

        let mut grp = c.benchmark_group("occupancy_cost");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let mut pq = fx.pq.clone();
        let (mut is, mut fl) = (vec![0; n * N_FRAMES], vec![0; n * N_FRAMES]);
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| cpu::occupancy_cost(&fp, &fx.c_ogm, &mut pq, &mut is, &mut fl))
        });
        if let Some((ctx, k)) = on_gpu {
            grp.bench_function(BenchmarkId::new("gpu", n), |b| {
                b.iter_custom(|it| time_gpu(it, || k.cost.run(ctx, &fp, &fx.c_ogm)))
            });
        }
        grp.finish();

        let mut grp = c.benchmark_group("gauss_newton");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let mut u = vec![0.0; n * N_VARS];
        let mut s = vec![GnSummary::default(); n];
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| {
                cpu::gauss_newton(
                    &gp,
                    &fx.problems,
                    &fx.targets,
                    &fx.u_init,
                    &fx.pq,
                    &fx.flags,
                    &mut u,
                    &mut s,
                )
            })
        });
        if let Some((ctx, k)) = on_gpu {
            grp.bench_function(BenchmarkId::new("gpu", n), |b| {
                b.iter_custom(|it| {
                    time_gpu(it, || {
                        k.gn.run(ctx, &gp, &fx.problems, &fx.targets, &fx.u_init, &fx.pq, &fx.flags)
                    })
                })
            });
        }
        grp.finish();

        let mut grp = c.benchmark_group("refine");
        grp.throughput(Throughput::Elements(n as u64)).sample_size(10);
        let cpu_refiner = Refiner::new(cfg.clone(), None).expect("cpu refiner");
        grp.bench_function(BenchmarkId::new("cpu", n), |b| {
            b.iter(|| cpu_refiner.refine(&fx.batch).expect("refine"))
        });
        if let Some((ctx, _)) = on_gpu {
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
                b.iter_custom(|it| time_gpu(it, || r.refine(&fx.batch)))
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
