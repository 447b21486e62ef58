//! Stage-1 network throughput on burn's ndarray CPU backend: inference and one AdamW training
//! step (forward, loss, backward, update), in samples/s, for `tiny.toml` and `paper.toml`.
//!
//! `cargo bench --bench model`; set `OPGP_BENCH_SMOKE=1` for a quick run that only checks
//! everything works (short measurement, 32-cell grid for the paper config).
#![allow(deprecated)] // Device::ndarray(): burn 0.22 prefers flex, which we do not build.

use std::hint::black_box;
use std::time::Duration;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use criterion::{Criterion, Throughput};
use opgp::model::{Opgp, OpgpConfig, opgp_loss, synthetic_batch};

fn config(name: &str) -> OpgpConfig {
    let path = format!("{}/assets/configs/{name}", env!("CARGO_MANIFEST_DIR"));
    match OpgpConfig::from_file(&path) {
        Ok(c) => c,
        Err(e) => panic!("{path}: {e}"),
    }
}

fn with_grid(mut cfg: OpgpConfig, grid: usize) -> OpgpConfig {
    let scale = grid as f32 / cfg.input.grid as f32;
    cfg.input.sdc_row *= scale;
    cfg.input.sdc_col *= scale;
    cfg.input.grid = grid;
    cfg.input.output_grid = grid;
    cfg
}

fn bench_config(c: &mut Criterion, label: &str, cfg: &OpgpConfig, batch: usize) {
    let device = Device::ndarray();
    device.seed(0);
    let (hi, ht) = synthetic_batch(cfg, batch, 1);
    let mut group = c.benchmark_group(format!("model/{label}"));
    group.throughput(Throughput::Elements(batch as u64));

    let model = Opgp::new(cfg, &device).expect("valid config");
    let input = hi.to_tensors(cfg, &device).expect("input shapes");
    group.bench_function(format!("inference_b{batch}"), |b| {
        b.iter(|| {
            let out = model.forward(&input);
            // Reading the data waits for the work (into_data is lazy).
            black_box(
                out.plans()
                    .expect("planning head")
                    .into_data()
                    .as_slice::<f32>()
                    .map(|s| s[0])
                    .unwrap_or(0.0),
            )
        })
    });

    let ad = device.clone().autodiff();
    let mut model = Some(Opgp::new(cfg, &ad).expect("valid config"));
    let input = hi.to_tensors(cfg, &ad).expect("input shapes");
    let targets = ht.to_tensors(cfg, &ad).expect("target shapes");
    let mut opt = AdamWConfig::new().init();
    group.bench_function(format!("train_step_b{batch}"), |b| {
        b.iter(|| {
            let Some(m) = model.take() else { return 0.0 };
            let loss = opgp_loss(&m.forward(&input), &targets, &cfg.loss).total;
            let value = loss.clone().into_scalar::<f32>();
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            model = Some(opt.step(1e-4, m, grads));
            black_box(value)
        })
    });
    group.finish();
}

fn main() {
    let smoke = std::env::var_os("OPGP_BENCH_SMOKE").is_some();
    let mut c = Criterion::default().configure_from_args().sample_size(10);
    c = if smoke {
        c.warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_millis(500))
    } else {
        c.warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(20))
    };
    let tiny = config("tiny.toml");
    let paper = config("paper.toml");
    if smoke {
        bench_config(&mut c, "tiny_grid32", &with_grid(tiny, 32), 2);
        bench_config(&mut c, "paper_grid32", &with_grid(paper, 32), 1);
    } else {
        bench_config(&mut c, "tiny", &tiny, 4);
        bench_config(&mut c, "paper", &paper, 1);
    }
    c.final_summary();
}
