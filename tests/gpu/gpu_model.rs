//! The stage-1 network on burn-wgpu (software adapter) against burn-ndarray, with the same
//! weights (initialised on ndarray, saved, loaded onto wgpu) and the same batch (three scenes
//! of the bundled shard through the feature pipeline):
//! - the `tiny` config's forward pass: occupancy logits, flow, plans and scores;
//! - one training step: losses, backward, global-norm clip, AdamW step: the loss terms, the
//!   gradient norm, the clipped gradients and the updated weights;
//! - the clip's global norm of gradients with more than 65,536 elements each (whole-tensor
//!   reductions of that size are wrong on lavapipe; the clip reduces along axes).
//!
//! Tolerances (and why): the backends sum in different orders (matmul tiling, reductions),
//! so f32 results differ by rounding, which the 5 attention / LSTM / conv layers amplify a
//! little. Measured on lavapipe (llvmpipe, LLVM 15), batch of 3: forward max |Δ| 8.3e-7 on
//! logits of scale 1.44 (5.8e-7 of it; flow 7.5e-7 on 1.37, plans 2.9e-6 m on 55 m, scores
//! 1.2e-7 on 0.65); loss terms and gradient norm at most 1.6e-7 relative (a few f32 ulps);
//! clipped gradients 3.1e-7 on a largest of 0.188 (1.7e-6 of it); weights after the step
//! 3.0e-8. The bounds below are 10 to 20 times those. The
//! AdamW step uses ε = 1e-3 (burn's default is 1e-8) so that the first step's update,
//! lr·g/(|g| + ε), is smooth in g: with ε ≈ 0 it is lr·sign(g), and a gradient that rounds
//! to the other sign on one backend would move a weight by 2·lr.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use opgp::features::{FeatureConfig, Sample, build_sample};
use opgp::model::batching::training_batch;
use opgp::model::{HostBatch, Opgp, OpgpConfig, PlanFrame, opgp_loss};
use opgp::train::clip::{clip_grad_norm, global_grad_norm};
use opgp::womd::tfrecord::{ReaderOptions, read_scenarios};

use crate::common::rng::rng_lock;
use crate::gpu::shared;

/// Forward outputs: max |Δ| at most this times the output's largest magnitude.
const FORWARD_REL: f32 = 1e-5;
/// Loss terms and the gradient norm: relative error.
const LOSS_REL: f64 = 2e-6;
/// Clipped gradients: max |Δ| at most this times the largest gradient.
const GRAD_REL: f32 = 2e-5;
/// Weights after one AdamW step (lr 1e-3): max |Δ|.
const WEIGHT_ABS: f32 = 5e-7;

fn tiny() -> OpgpConfig {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/configs/tiny.toml");
    OpgpConfig::from_file(path).expect("tiny config")
}

#[allow(
    deprecated,
    reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
)]
fn cpu() -> Device {
    Device::ndarray()
}

/// Three scenes of the bundled shard, featurised at their current step, as one batch.
fn bundled_batch(cfg: &OpgpConfig) -> HostBatch {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets/data/val/synth-00000-of-00001.tfrecord");
    let samples: Vec<Sample> = read_scenarios(path, ReaderOptions::default())
        .expect("bundled shard reads")
        .iter()
        .take(3)
        .map(|sc| {
            build_sample(sc, &FeatureConfig::opgp(), sc.current_time_index() as usize)
                .expect("bundled scene featurises")
        })
        .collect();
    let refs: Vec<&Sample> = samples.iter().collect();
    training_batch(&refs, &cfg.input).expect("batch layout")
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

/// Max |a − b| and max |a|.
fn max_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let d = a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    (d, a.iter().fold(0.0f32, |m, x| m.max(x.abs())))
}

fn assert_close(what: &str, cpu: &[f32], gpu: &[f32], rel: f32) {
    assert!(gpu.iter().all(|v| v.is_finite()), "{what}: non-finite values on wgpu");
    let (d, scale) = max_diff(cpu, gpu);
    eprintln!("{what}: max |Δ| {d:.3e}, scale {scale:.3e} ({} values)", cpu.len());
    assert!(scale > 0.0 && d <= rel * scale, "{what}: max |Δ| {d} > {rel} · {scale}");
}

/// Every float parameter's values (or, with `grads`, its gradient) in visit order.
struct Flatten<'a> {
    grads: Option<&'a GradientsParams>,
    out: Vec<f32>,
}

impl ModuleVisitor for Flatten<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = match self.grads {
            Some(g) => g.get::<D>(param.id).expect("every parameter has a gradient"),
            None => param.val(),
        };
        self.out.extend(values(t));
    }
}

fn flatten<M: Module>(module: &M, grads: Option<&GradientsParams>) -> Vec<f32> {
    let mut f = Flatten { grads, out: Vec::new() };
    module.visit(&mut f);
    f.out
}

/// The tiny network initialised on ndarray (seed 5), saved, and loaded onto `device`.
fn tiny_on(cfg: &OpgpConfig, checkpoint: &std::path::Path, device: &Device) -> Opgp {
    Opgp::new(cfg, device).expect("tiny config").load(checkpoint).expect("checkpoint loads")
}

fn save_tiny(cfg: &OpgpConfig, dir: &tempfile::TempDir) -> std::path::PathBuf {
    save_tiny_mapped(cfg, dir, |model| model)
}

/// As [`save_tiny`], with `map` applied to the weights before they are saved.
fn save_tiny_mapped(
    cfg: &OpgpConfig,
    dir: &tempfile::TempDir,
    map: impl FnOnce(Opgp) -> Opgp,
) -> std::path::PathBuf {
    let _rng = rng_lock();
    let cpu = cpu();
    cpu.seed(5);
    let path = dir.path().join("tiny.bpk");
    map(Opgp::new(cfg, &cpu).expect("tiny config")).save(&path).expect("save");
    path
}

#[test]
fn tiny_forward_on_wgpu_equals_ndarray() {
    let Some((_, gpu)) = shared("tiny_forward_on_wgpu_equals_ndarray") else { return };
    let cfg = tiny();
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = save_tiny(&cfg, &dir);
    let batch = bundled_batch(&cfg);
    let run = |device: &Device| {
        let model = tiny_on(&cfg, &ckpt, device);
        let out = model.forward(&batch.input.to_tensors(&cfg, device).expect("input shapes"));
        (
            values(out.occupancy.clone()),
            values(out.flow.clone().expect("tiny has a flow head")),
            values(out.plans().expect("planning head")),
            values(out.scores().expect("planning head")),
        )
    };
    let (c, g) = (run(&cpu()), run(gpu));
    assert_close("occupancy logits", &c.0, &g.0, FORWARD_REL);
    assert_close("flow", &c.1, &g.1, FORWARD_REL);
    assert_close("plans", &c.2, &g.2, FORWARD_REL);
    assert_close("scores", &c.3, &g.3, FORWARD_REL);
    // The same weights with the plans integrated along the scenes' routes (the gather of the
    // route stations).
    let mut along = cfg.clone();
    along.plan.frame = PlanFrame::Route;
    let plans = |device: &Device| {
        let model = tiny_on(&along, &ckpt, device);
        let out = model.forward(&batch.input.to_tensors(&along, device).expect("input shapes"));
        values(out.plans().expect("planning head"))
    };
    let unicycle = c.2;
    let (c, g) = (plans(&cpu()), plans(gpu));
    assert_close("route-frame plans", &c, &g, FORWARD_REL);
    assert_ne!(c, unicycle, "the frame changes the plans");
}

/// Adds a fixed ±0.05 pattern to every float parameter, so a head whose last layer starts
/// at zero (the score-context residual) contributes to the scores.
struct Perturb {
    seen: usize,
}

impl ModuleMapper for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let seen = &mut self.seen;
        param.map(|t| {
            let shape = t.shape();
            let n = shape.num_elements();
            let v: Vec<f32> =
                (0..n).map(|i| ((((*seen + i) * 7919) % 101) as f32 / 100.0 - 0.5) * 0.1).collect();
            *seen += n;
            let noise = Tensor::<D>::from_data(TensorData::new(v, shape), &t.device());
            t + noise
        })
    }
}

/// The score-context head (ego speeds, leader, route, red stops and occupancy under each
/// plan: selects, gathers, max-pooling and an argmin) gives the same scores on wgpu as on
/// ndarray, with weights that make it matter.
#[test]
fn score_context_forward_on_wgpu_equals_ndarray() {
    let Some((_, gpu)) = shared("score_context_forward_on_wgpu_equals_ndarray") else { return };
    let mut cfg = tiny();
    cfg.plan.score_context = true;
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = save_tiny_mapped(&cfg, &dir, |model| model.map(&mut Perturb { seen: 0 }));
    let batch = bundled_batch(&cfg);
    let scores = |device: &Device| {
        let model = tiny_on(&cfg, &ckpt, device);
        let out = model.forward(&batch.input.to_tensors(&cfg, device).expect("input shapes"));
        values(out.scores().expect("planning head"))
    };
    let (c, g) = (scores(&cpu()), scores(gpu));
    assert_close("score-context scores", &c, &g, FORWARD_REL);
}

#[test]
fn tiny_adamw_step_on_wgpu_equals_ndarray() {
    let Some((_, gpu)) = shared("tiny_adamw_step_on_wgpu_equals_ndarray") else { return };
    let cfg = tiny();
    assert_eq!(cfg.dropout, 0.0, "no dropout: the backends' generators differ");
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = save_tiny(&cfg, &dir);
    let batch = bundled_batch(&cfg);
    let max_norm = 1.0;
    let run = |device: &Device| {
        let ad = device.clone().autodiff();
        let model = tiny_on(&cfg, &ckpt, &ad);
        let input = batch.input.to_tensors(&cfg, &ad).expect("input shapes");
        let targets = batch.targets.to_tensors(&cfg, &ad).expect("target shapes");
        let terms = opgp_loss(&model.forward(&input), &targets, &cfg.loss);
        let losses = terms.values();
        let mut grads = GradientsParams::from_grads(terms.total.backward(), &model);
        let norm = clip_grad_norm(&model, &mut grads, max_norm);
        let clipped = flatten(&model, Some(&grads));
        let mut opt = AdamWConfig::new().with_weight_decay(1e-4).with_epsilon(1e-3).init();
        let model = opt.step(1e-3, model, grads);
        (losses, norm, clipped, flatten(&model, None))
    };
    let (c, g) = (run(&cpu()), run(gpu));
    eprintln!("loss terms ndarray {:?}, wgpu {:?}; norm {} vs {}", c.0, g.0, c.1, g.1);
    for (i, (x, y)) in c.0.iter().zip(&g.0).enumerate() {
        let rel = f64::from((x - y).abs()) / f64::from(x.abs()).max(1e-3);
        assert!(rel <= LOSS_REL, "loss term {i}: {x} vs {y}");
    }
    assert!(c.1 > f64::from(max_norm), "the clip is active: norm {}", c.1);
    assert!((c.1 - g.1).abs() <= LOSS_REL * c.1, "gradient norm {} vs {}", c.1, g.1);
    assert!(c.2.len() > 100_000, "{} gradient values", c.2.len());
    assert_close("clipped gradients", &c.2, &g.2, GRAD_REL);
    let (d, _) = max_diff(&c.3, &g.3);
    eprintln!("weights after the step: max |Δ| {d:.3e}");
    assert!(d <= WEIGHT_ABS, "weights after one AdamW step: max |Δ| {d} > {WEIGHT_ABS}");
}

/// Two parameters of 120,000 and 100,003 elements.
#[derive(Module, Debug)]
struct Big {
    w: Param<Tensor<2>>,
    b: Param<Tensor<1>>,
}

#[test]
fn clip_norm_of_large_gradients_on_wgpu_is_exact() {
    let Some((_, gpu)) = shared("clip_norm_of_large_gradients_on_wgpu_is_exact") else { return };
    // Small integers: every partial sum of their squares is an integer below 2^24, so f32
    // sums are exact in any order and the norms can be compared exactly.
    let wv: Vec<f32> = (0..120_000).map(|i| ((i * 31) % 7) as f32 - 3.0).collect();
    let bv: Vec<f32> = (0..100_003).map(|i| ((i * 17) % 5) as f32).collect();
    let want = wv.iter().chain(&bv).map(|&x| f64::from(x * x)).sum::<f64>().sqrt();
    let norm = |device: &Device| {
        let big = Big {
            w: Param::from_tensor(Tensor::zeros([300, 400], device)),
            b: Param::from_tensor(Tensor::zeros([100_003], device)),
        };
        let mut g = GradientsParams::new();
        g.register::<2>(
            big.w.id,
            Tensor::from_data(TensorData::new(wv.clone(), [300, 400]), device),
        );
        g.register::<1>(
            big.b.id,
            Tensor::from_data(TensorData::new(bv.clone(), [100_003]), device),
        );
        let before = global_grad_norm(&big, &g);
        let reported = clip_grad_norm(&big, &mut g, 100.0);
        (before, reported, global_grad_norm(&big, &g))
    };
    let (c, w) = (norm(&cpu()), norm(gpu));
    assert_eq!(c.0, want, "ndarray");
    assert_eq!(w.0, want, "wgpu");
    assert_eq!(w.1, want, "clip_grad_norm returns the norm before clipping");
    // After the clip the norm is 100 (up to f32 rounding of the scaled gradients).
    assert!((w.2 - 100.0).abs() < 1e-3 && (c.2 - 100.0).abs() < 1e-3, "{} / {}", c.2, w.2);
}

/// burn's backward of a broadcast bias sums the gradient over every leading axis, folded
/// into one axis (here 98,304 rows): the bias gradient of a Linear layer on wgpu should equal
/// ndarray's, and so should a plain `sum_dim(0)` over those rows. Both are wrong on lavapipe
/// (measured: the `[98_304, 8]` column sums 0, 1, −3, 3, −1, 0, 1, −3 against 1, −2, 0, 2, −1,
/// 1, −2, 0; the bias gradient −4 against −2): a reduction along an axis longer than 65,536
/// is wrong there too, not only a whole-tensor one. That is the pattern of the pixel-level
/// layers' bias gradients (B·H·W rows) at batch sizes past 4 on a 128² grid. Ignored until
/// that is worked around (the model cannot split burn's own backward reductions).
#[test]
#[ignore = "lavapipe reduces axes longer than 65,536 wrongly, also burn's bias backward"]
fn bias_gradient_over_many_rows_on_wgpu_equals_ndarray() {
    use burn::nn::{Linear, LinearConfig};
    let Some((_, gpu)) = shared("bias_gradient_over_many_rows_on_wgpu_equals_ndarray") else {
        return;
    };
    let rows = 98_304usize;
    // Small integers again: every sum is exact in f32, in any order.
    let x: Vec<f32> = (0..rows * 8).map(|i| ((i * 13) % 5) as f32 - 2.0).collect();
    let grads = |device: &Device| {
        let ad = device.clone().autodiff();
        let layer: Linear = LinearConfig::new(8, 3).init(&ad);
        let layer = Linear {
            weight: Param::from_tensor(Tensor::ones([8, 3], &ad)),
            bias: layer.bias.map(|_| Param::from_tensor(Tensor::zeros([3], &ad))),
        };
        let input: Tensor<3> = Tensor::from_data(TensorData::new(x.clone(), [2, rows / 2, 8]), &ad);
        let y = layer.forward(input);
        let g = GradientsParams::from_grads(
            y.square().sum_dim(2).sum_dim(1).sum_dim(0).backward(),
            &layer,
        );
        let bias = layer.bias.as_ref().expect("bias");
        values(g.get::<1>(bias.id).expect("bias gradient"))
    };
    // d/db Σ y² = 2 Σ_rows y, y = row sum of x (weights one, bias zero), the same per output.
    let want = 2.0 * x.iter().sum::<f32>();
    let direct = |device: &Device| {
        let t: Tensor<2> = Tensor::from_data(TensorData::new(x.clone(), [rows, 8]), device);
        values(t.sum_dim(0))
    };
    let column_sums: Vec<f32> = (0..8).map(|c| x.iter().skip(c).step_by(8).sum::<f32>()).collect();
    assert_eq!(direct(&cpu()), column_sums, "ndarray sum_dim(0)");
    assert_eq!(grads(&cpu()), vec![want; 3], "ndarray");
    assert_eq!(direct(gpu), column_sums, "wgpu sum_dim(0)");
    assert_eq!(grads(gpu), vec![want; 3], "wgpu");
}

/// The workaround for the test above, for whoever lifts it: add the bias expanded to
/// `[1, R, C]` onto the rows cut as `[N / R, R, C]` (R ≤ 65,536); the backward then sums
/// over the N / R chunks and, through the expand, over R: two short reductions. Equal to
/// ndarray's gradient, exactly, on lavapipe.
#[test]
fn bias_added_through_an_expand_gets_the_right_gradient_on_wgpu() {
    let Some((_, gpu)) = shared("bias_added_through_an_expand_gets_the_right_gradient") else {
        return;
    };
    let (rows, chunk) = (98_304usize, 4_096usize);
    let x: Vec<f32> = (0..rows * 3).map(|i| ((i * 13) % 5) as f32 - 2.0).collect();
    let grad = |device: &Device| {
        let ad = device.clone().autodiff();
        let bias = Param::from_tensor(Tensor::<1>::zeros([3], &ad));
        let y: Tensor<3> =
            Tensor::from_data(TensorData::new(x.clone(), [rows / chunk, chunk, 3]), &ad);
        let b = bias.val().reshape([1, 1, 3]).expand([1, chunk, 3]);
        let loss = (y + b).square().sum_dim(2).sum_dim(1).sum_dim(0);
        let grads = loss.backward();
        values(bias.val().grad(&grads).expect("bias gradient"))
    };
    // d/db_c Σ (x + b)² at b = 0: 2 Σ_rows x_c.
    let want: Vec<f32> = (0..3).map(|c| 2.0 * x.iter().skip(c).step_by(3).sum::<f32>()).collect();
    assert_eq!(grad(&cpu()), want, "ndarray");
    assert_eq!(grad(gpu), want, "wgpu");
}
