//! Stage-1 network throughput on both CPU backends (burn-flex, the default, and burn-ndarray):
//! inference and one AdamW training step (forward, loss, backward, update), in samples/s, for
//! `tiny.toml` and `paper.toml`; and the `layers` rows, each layer we wrote around an
//! ndarray limitation against burn's own op on flex, forward + backward (what training pays):
//! - `conv3x3`: `ConvSame`'s two forms, 9 shifted matmuls (channels last) vs burn's `conv2d`
//!   (NCHW, flex's im2col + gemm) with the permutes a channels-last model needs;
//! - `upsample`: `upsample_bilinear_2x_nhwc` (two matmuls) vs `interpolate` (bilinear,
//!   align corners);
//! - `pixel_skip`: the occupancy head's full-resolution skip as a channels-first matmul vs a
//!   `Linear` and a 5-D permute.
//!
//! `cargo bench --bench model`; set `OPGP_BENCH_SMOKE=1` for a quick run that only checks
//! everything works (short measurement, 32-cell grid for the paper config).
#![allow(deprecated)] // Device::ndarray(): burn 0.22 prefers flex; ndarray rows compare.

use std::hint::black_box;
use std::time::Duration;

use burn::module::Module;
use burn::nn::LinearConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Distribution, Tensor};
use criterion::{Criterion, Throughput};
use opgp::compute::CpuBackend;
use opgp::model::layers::{ConvSame, linear_2x_resize, upsample_bilinear_2x_nhwc_with};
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

fn bench_config(c: &mut Criterion, label: &str, cfg: &OpgpConfig, batch: usize, device: Device) {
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

/// Forward + backward of `f` on a fresh random input of `dims` (the gradient of the sum).
fn fwd_bwd(device: &Device, dims: [usize; 4], f: &dyn Fn(Tensor<4>) -> Tensor<4>) -> f32 {
    let x = Tensor::<4>::random(dims, Distribution::Normal(0.0, 1.0), device).require_grad();
    let y = f(x.clone());
    let grads = y.sum().backward();
    x.grad(&grads)
        .map(|g| g.into_data().as_slice::<f32>().map(|s| s[0]).unwrap_or(0.0))
        .unwrap_or(0.0)
}

fn bench_layers(c: &mut Criterion, smoke: bool) {
    let device = CpuBackend::Flex.device().autodiff();
    device.seed(0);
    let (n, r) = if smoke { (2, 16) } else { (40, 32) };
    let mut g = c.benchmark_group("layers");
    // A 3 × 3, 64 → 32 convolution of the occupancy pyramid (paper configs: kernel 3), on
    // the per-frame maps of a batch of 8 (B·T = 40).
    let conv = ConvSame::new(64, 32, 3, &device);
    g.bench_function("conv3x3/shifted_matmuls", |b| {
        b.iter(|| black_box(fwd_bwd(&device, [n, r, r, 64], &|x| conv.forward_shifted(x))))
    });
    g.bench_function("conv3x3/burn_conv2d", |b| {
        b.iter(|| black_box(fwd_bwd(&device, [n, r, r, 64], &|x| conv.forward_conv2d(x))))
    });
    // The ×2 bilinear resize of the pyramid's middle level: [40, 16, 16, 64] → 32².
    let h = r / 2;
    let m = linear_2x_resize(h, &device);
    g.bench_function("upsample/two_matmuls", |b| {
        b.iter(|| {
            black_box(fwd_bwd(&device, [n, h, h, 64], &|x| {
                upsample_bilinear_2x_nhwc_with(x, m.clone(), m.clone())
            }))
        })
    });
    let up = InterpolateOptions::new(InterpolateMode::Bilinear)
        .with_align_corners(true)
        .with_output_size([2 * h, 2 * h]);
    g.bench_function("upsample/burn_interpolate", |b| {
        b.iter(|| {
            black_box(fwd_bwd(&device, [n, h, h, 64], &|x| {
                interpolate(x.permute([0, 3, 1, 2]), up.clone()).permute([0, 2, 3, 1])
            }))
        })
    });
    // The occupancy head's pixel skip: [8, 128², 32] → 5 frames × 6 channels, to the
    // channels-first layout of the logits.
    let (bs, px) = if smoke { (1, 32) } else { (8, 128) };
    let skip = LinearConfig::new(32, 30).init(&device);
    g.bench_function("pixel_skip/channels_first_matmul", |b| {
        b.iter(|| {
            black_box(fwd_bwd(&device, [bs, px, px, 32], &|x| {
                let wt = skip.weight.val().transpose().unsqueeze_dim::<3>(0);
                let s = wt.matmul(x.reshape([bs, px * px, 32]).swap_dims(1, 2));
                (s + skip
                    .bias
                    .as_ref()
                    .map(|b| b.val())
                    .unwrap_or_else(|| Tensor::zeros([30], &device))
                    .reshape([1, 30, 1]))
                .reshape([bs, 30, px, px])
            }))
        })
    });
    g.bench_function("pixel_skip/linear_then_permute", |b| {
        b.iter(|| {
            black_box(fwd_bwd(&device, [bs, px, px, 32], &|x| {
                let s: Tensor<5> = skip.forward(x).reshape([bs, px, px, 5, 6]);
                s.permute([0, 4, 3, 1, 2]).reshape([bs, 30, px, px])
            }))
        })
    });
    g.finish();
    let _ = skip.num_params();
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
    bench_layers(&mut c, smoke);
    for backend in [CpuBackend::Flex, CpuBackend::Ndarray] {
        let name = backend.name();
        if smoke {
            bench_config(
                &mut c,
                &format!("{name}/tiny_grid32"),
                &with_grid(tiny.clone(), 32),
                2,
                backend.device(),
            );
            bench_config(
                &mut c,
                &format!("{name}/paper_grid32"),
                &with_grid(paper.clone(), 32),
                1,
                backend.device(),
            );
        } else {
            bench_config(&mut c, &format!("{name}/tiny"), &tiny, 4, backend.device());
            bench_config(&mut c, &format!("{name}/paper"), &paper, 1, backend.device());
        }
    }
    c.final_summary();
}
