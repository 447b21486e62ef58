//! Stage-1 network tests on burn's ndarray CPU backend: output shapes (tiny and paper),
//! the paper parameter count, padding masks, overfitting, determinism, checkpoint round
//! trips, and hand-derived values of the unicycle integration, the focal loss, the
//! winner-take-all choice and the bilinear upsampling.

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use opgp::model::layers::upsample_bilinear_2x;
use opgp::model::{
    ModelError, Opgp, OpgpConfig, PlanConfig, PlanHeadKind, focal_loss, gaussian_nll,
    integrate_unicycle, min_fde_mode, opgp_loss, synthetic_batch, winner_take_all, wrap_angle,
};

use crate::common::rng as common_rng;
use common_rng::rng_lock;

fn config(name: &str) -> OpgpConfig {
    let path = format!("{}/assets/configs/{name}", env!("CARGO_MANIFEST_DIR"));
    OpgpConfig::from_file(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The config with a smaller square grid (the SDC keeps its relative position).
fn with_grid(mut cfg: OpgpConfig, grid: usize) -> OpgpConfig {
    let scale = grid as f32 / cfg.input.grid as f32;
    cfg.input.sdc_row *= scale;
    cfg.input.sdc_col *= scale;
    cfg.input.grid = grid;
    cfg.input.output_grid = grid;
    cfg.validate().expect("grid override is valid");
    cfg
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

fn check_shapes(cfg: &OpgpConfig, batch: usize) {
    let device = Device::ndarray();
    device.seed(3);
    let model = Opgp::new(cfg, &device).expect("valid config");
    let (hi, _) = synthetic_batch(cfg, batch, 1);
    let out = model.forward(&hi.to_tensors(cfg, &device).expect("shapes"));
    let (g, k) = (cfg.input.output_grid, cfg.plan.modes);
    assert_eq!(out.occupancy.dims(), [batch, 4, 5, g, g]);
    assert_eq!(out.flow.as_ref().expect("flow head").dims(), [batch, 2, 5, g, g]);
    assert_eq!(out.plans().expect("planning head").dims(), [batch, k, 50, 3]);
    assert_eq!(out.scores().expect("planning head").dims(), [batch, k]);
    assert!(values(out.plans().expect("planning head")).iter().all(|v| v.is_finite()));
}

#[test]
fn configs_parse_and_paper_toml_is_the_default() {
    assert_eq!(config("paper.toml"), OpgpConfig::paper());
    let tiny = config("tiny.toml");
    assert_eq!(tiny.visual.embed_dim, 16);
    assert_eq!(tiny.plan.modes, 6);
    assert_eq!(tiny.input, OpgpConfig::paper().input);
    assert_eq!(OpgpConfig::paper().scene_tokens(), 32 + 30 + 15);
    // The current-step fine-tune starts from the bundled model (`--init`): the same network,
    // plan head and losses, only [train] differs.
    let (bundled, c) = (config("../models/small/config.toml"), config("current-step.toml"));
    let net =
        |c: &OpgpConfig| (c.input.clone(), c.visual.clone(), c.vector.clone(), c.occupancy.clone());
    assert_eq!(net(&c), net(&bundled));
    assert_eq!((&c.plan, &c.loss), (&bundled.plan, &bundled.loss));
    // A config that cannot be built is refused with a message, not a panic.
    let mut bad = OpgpConfig::paper();
    bad.visual.heads = vec![6, 12];
    assert!(matches!(bad.validate(), Err(ModelError::Config(_))));
}

#[test]
fn tiny_output_shapes() {
    let _g = rng_lock();
    check_shapes(&config("tiny.toml"), 2);
}

#[test]
fn paper_output_shapes_and_parameter_count() {
    let _g = rng_lock();
    let paper = config("paper.toml");
    let device = Device::ndarray();
    let n = Opgp::new(&paper, &device).expect("paper config").num_params();
    println!("paper config parameters: {n}");
    // Independent count from the layer formulas (see the report / model docs): 19,978,897.
    assert_eq!(n, PAPER_PARAMS);
    // The full paper network on the 128 grid, B = 1 (about 2 s on 2 cores).
    check_shapes(&paper, 1);
}

/// Parameter count of `paper.toml`, derived by hand from the layer shapes: 19,964,689 with
/// 42 visual channels and one linear layer on all 17 lane features, plus 6 · 192 for the 6
/// history-flow channels of the first pixel layer, plus (10 + 41 − 17) · 384 for the lane
/// encoder (a linear layer on the 10 numbers and seven 384-wide embeddings with 4 + 11 + 11 +
/// 9 + 2 + 2 + 2 = 41 rows instead of a linear layer on 17 features).
const PAPER_PARAMS: usize = 19_964_689 + 6 * 192 + (10 + 41 - 17) * 384;

#[test]
fn padded_agents_and_map_points_do_not_change_outputs() {
    let _g = rng_lock();
    let cfg = with_grid(config("tiny.toml"), 32);
    let device = Device::ndarray();
    device.seed(5);
    let model = Opgp::new(&cfg, &device).expect("valid");
    let (mut hi, _) = synthetic_batch(&cfg, 1, 9);
    let i = &cfg.input;
    // Neighbour 3 absent at every step; the first 10 points of lane 1 missing.
    let steps = i.history_steps;
    hi.agents_mask[3 * steps..4 * steps].fill(0.0);
    hi.lanes_mask[i.lane_points..i.lane_points + 10].fill(0.0);
    let a = model.forward(&hi.to_tensors(&cfg, &device).expect("shapes"));
    let f = i.agent_features;
    for v in &mut hi.agents[3 * steps * f..4 * steps * f] {
        *v += 7.0;
    }
    let lf = i.lane_features;
    for v in &mut hi.lanes[i.lane_points * lf..(i.lane_points + 10) * lf] {
        *v -= 3.0;
    }
    let b = model.forward(&hi.to_tensors(&cfg, &device).expect("shapes"));
    assert_eq!(
        values(a.plans().expect("planning head")),
        values(b.plans().expect("planning head"))
    );
    assert_eq!(values(a.occupancy.clone()), values(b.occupancy));
    // …while a valid agent does matter.
    hi.agents[0] += 1.0;
    let c = model.forward(&hi.to_tensors(&cfg, &device).expect("shapes"));
    assert_ne!(
        values(a.plans().expect("planning head")),
        values(c.plans().expect("planning head"))
    );
}

/// Trains on 8 fixed synthetic samples (full batch) on the default CPU backend (flex) and
/// returns the loss per step.
fn train_losses(cfg: &OpgpConfig, seed: u64, steps: usize, lr: f64) -> Vec<f32> {
    let device = opgp::compute::CpuBackend::default().device().autodiff();
    device.seed(seed);
    let mut model = Opgp::new(cfg, &device).expect("valid");
    let (hi, ht) = synthetic_batch(cfg, 8, 11);
    let input = hi.to_tensors(cfg, &device).expect("input shapes");
    let targets = ht.to_tensors(cfg, &device).expect("target shapes");
    let mut opt = AdamWConfig::new().init();
    let mut losses = Vec::with_capacity(steps);
    for _ in 0..steps {
        let out = model.forward(&input);
        let loss = opgp_loss(&out, &targets, &cfg.loss).total;
        losses.push(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = opt.step(lr, model, grads);
    }
    losses
}

#[test]
fn overfits_eight_samples() {
    let _g = rng_lock();
    let cfg = with_grid(config("tiny.toml"), 32);
    let losses = train_losses(&cfg, 1, 300, 2e-3);
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    println!(
        "overfit: loss {first:.4} -> {last:.4} ({:.1}x) over {} steps",
        first / last,
        losses.len()
    );
    assert!(last * 10.0 <= first, "loss fell only from {first} to {last}");
}

#[test]
fn same_seed_gives_the_same_loss_curve() {
    let _g = rng_lock();
    let mut cfg = with_grid(config("tiny.toml"), 32);
    cfg.dropout = 0.1; // dropout draws from the RNG too
    let a = train_losses(&cfg, 42, 4, 1e-3);
    let b = train_losses(&cfg, 42, 4, 1e-3);
    let c = train_losses(&cfg, 43, 4, 1e-3);
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn saved_and_loaded_model_gives_identical_outputs() {
    let _g = rng_lock();
    let cfg = with_grid(config("tiny.toml"), 32);
    let device = Device::ndarray();
    let (hi, _) = synthetic_batch(&cfg, 2, 4);
    let input = hi.to_tensors(&cfg, &device).expect("shapes");
    device.seed(1);
    let original = Opgp::new(&cfg, &device).expect("valid");
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("tiny.bpk");
    original.save(&path).expect("save");
    device.seed(2);
    let other = Opgp::new(&cfg, &device).expect("valid");
    let want = original.forward(&input);
    assert_ne!(
        values(other.forward(&input).plans().expect("planning head")),
        values(want.plans().expect("planning head")),
        "seeds should differ"
    );
    let loaded = other.load(&path).expect("load");
    let got = loaded.forward(&input);
    assert_eq!(
        values(got.plans().expect("planning head")),
        values(want.plans().expect("planning head"))
    );
    assert_eq!(
        values(got.scores().expect("planning head")),
        values(want.scores().expect("planning head"))
    );
    assert_eq!(values(got.occupancy), values(want.occupancy));
    // A checkpoint of another architecture is an error, not a panic.
    let paper = with_grid(config("paper.toml"), 32);
    let big = Opgp::new(&paper, &device).expect("valid");
    assert!(matches!(big.load(&path), Err(ModelError::Record { .. })));
}

fn unicycle(accel: f32, yaw: f32, ego: [f32; 5]) -> Vec<f32> {
    let device = Device::ndarray();
    let mut a = Vec::new();
    for _ in 0..50 {
        a.extend([accel, yaw]);
    }
    let actions = Tensor::<4>::from_data(TensorData::new(a, [1, 1, 50, 2]), &device);
    let ego = Tensor::<2>::from_data(TensorData::new(ego.to_vec(), [1, 5]), &device);
    values(integrate_unicycle(actions, ego, &PlanConfig::default()))
}

#[test]
fn unicycle_constant_acceleration() {
    // v0 = |(6, 8)| = 10 m/s, heading 0 (the velocity direction must not be used), a = 1:
    // v_i = 10 + 0.1 i, x_n = 1 + 0.1 Σ v_i = 1 + n + 0.005 n (n + 1).
    let p = unicycle(1.0, 0.0, [1.0, 2.0, 0.0, 6.0, 8.0]);
    for n in [1usize, 10, 50] {
        let (x, y, h) = (p[(n - 1) * 3], p[(n - 1) * 3 + 1], p[(n - 1) * 3 + 2]);
        let want = 1.0 + n as f32 + 0.005 * (n * (n + 1)) as f32;
        assert!((x - want).abs() < 1e-4, "step {n}: x {x} vs {want}");
        assert_eq!((y, h), (2.0, 0.0));
    }
    assert!((p[49 * 3] - 63.75).abs() < 1e-4);
    // a = 7 is clamped to 5: x_50 = 1 + 0.1 Σ (10 + 0.5 i) = 1 + 50 + 63.75.
    let p = unicycle(7.0, 0.0, [1.0, 2.0, 0.0, 6.0, 8.0]);
    assert!((p[49 * 3] - 114.75).abs() < 1e-3);
    // Braking from 1 m/s at -5 m/s²: v = 0.5, then 0 for good: x_50 = 0.05.
    let p = unicycle(-5.0, 0.0, [0.0, 0.0, 0.0, 1.0, 0.0]);
    assert!((p[49 * 3] - 0.05).abs() < 1e-6);
}

#[test]
fn unicycle_constant_yaw_rate() {
    // v = 10, θ_i = 0.3 + 0.05 i: Σ_{i=1..n} cos(θ0 + iφ) = sin(nφ/2)/sin(φ/2) · cos(θ0 + (n+1)φ/2).
    let p = unicycle(0.0, 0.5, [0.0, 0.0, 0.3, 10.0, 0.0]);
    let (phi, t0) = (0.05f64, 0.3f64);
    for n in [1usize, 25, 50] {
        let k = (n as f64 * phi / 2.0).sin() / (phi / 2.0).sin();
        let ang = t0 + (n + 1) as f64 * phi / 2.0;
        let (x, y) = (k * ang.cos(), k * ang.sin()); // · v dt = 1
        let got = &p[(n - 1) * 3..n * 3];
        assert!((got[0] as f64 - x).abs() < 1e-3, "step {n}: x {} vs {x}", got[0]);
        assert!((got[1] as f64 - y).abs() < 1e-3, "step {n}: y {} vs {y}", got[1]);
        assert!((got[2] as f64 - (t0 + n as f64 * phi)).abs() < 1e-5);
    }
    // n = 50 by hand: x = -0.159585, y = 37.963004.
    assert!((p[147] + 0.159585).abs() < 2e-3 && (p[148] - 37.963).abs() < 2e-3);
}

#[test]
fn focal_loss_matches_hand_values() {
    let device = Device::ndarray();
    let x = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 2.0, -1.0], [3]), &device);
    let t = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 0.0, 1.0], [3]), &device);
    // α = 0.25, γ = 1: 0.25·0.5·ln2, 0.75·σ(2)·ln(1+e²), 0.25·σ(1)·ln(1+e).
    let l = values(focal_loss(x.clone(), t.clone(), 0.25, 1.0));
    for (got, want) in l.iter().zip([0.086_643_4_f32, 1.405_044, 0.240_017_8]) {
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
    let mean2: f32 = values(focal_loss(x, t, 0.25, 2.0)).iter().sum::<f32>() / 3.0;
    assert!((mean2 - 0.4854491).abs() < 1e-5, "{mean2}");
}

#[test]
fn winner_take_all_picks_the_best_mode() {
    let device = Device::ndarray();
    // Ground truth along y = 0, x = 1..4. Mode 0: offset 1 everywhere except 3 at the end
    // (ADE 1.5, FDE 3 → 3.0); mode 1: offset 2, ends exact (ADE 1.5, FDE 0 → 1.5);
    // mode 2: offset 1.2 (ADE 1.2, FDE 1.2 → 1.8). ADE alone would pick mode 2.
    let gt: Vec<f32> = (1..=4).flat_map(|i| [i as f32, 0.0, 0.0, 0.0, 0.0]).collect();
    let offsets = [[1.0f32, 1.0, 1.0, 3.0], [2.0, 2.0, 2.0, 0.0], [1.2, 1.2, 1.2, 1.2]];
    let plans: Vec<f32> = offsets
        .iter()
        .flat_map(|o| (0..4).flat_map(move |i| [(i + 1) as f32, o[i], 0.0]))
        .collect();
    let plans = Tensor::<4>::from_data(TensorData::new(plans, [1, 3, 4, 3]), &device);
    let gt = Tensor::<3>::from_data(TensorData::new(gt, [1, 4, 5]), &device);
    let valid = Tensor::<2>::ones([1, 4], &device);
    let pick = |w: f32| {
        winner_take_all(plans.clone(), gt.clone(), valid.clone(), w)
            .into_data()
            .try_to_vec::<i64>()
            .expect("int")
    };
    assert_eq!(pick(0.5), vec![1]);
    assert_eq!(pick(0.0), vec![2]);
}

#[test]
fn bilinear_upsampling_matches_align_corners() {
    let device = Device::ndarray();
    let x =
        Tensor::<4>::from_data(TensorData::new(vec![0.0f32, 1.0, 2.0, 3.0], [1, 1, 2, 2]), &device);
    let y = values(upsample_bilinear_2x(x));
    // Sample points 0, 1/3, 2/3, 1 on both axes of f(r, c) = 2r + c.
    for i in 0..4 {
        for j in 0..4 {
            let want = (2 * i + j) as f32 / 3.0;
            assert!((y[i * 4 + j] - want).abs() < 1e-6, "({i},{j}): {} vs {want}", y[i * 4 + j]);
        }
    }
}

#[test]
fn wrongly_sized_buffers_are_errors() {
    let cfg = config("tiny.toml");
    let (mut hi, mut ht) = synthetic_batch(&with_grid(cfg.clone(), 32), 1, 0);
    let device = Device::ndarray();
    assert!(matches!(hi.to_tensors(&cfg, &device), Err(ModelError::Shape { name: "visual", .. })));
    let small = with_grid(cfg, 32);
    hi.ego_state.pop();
    assert!(matches!(
        hi.to_tensors(&small, &device),
        Err(ModelError::Shape { name: "ego_state", .. })
    ));
    ht.ego_future.push(0.0);
    assert!(matches!(
        ht.to_tensors(&small, &device),
        Err(ModelError::Shape { name: "ego_future", .. })
    ));
}

#[test]
fn conv_same_matches_burn_conv2d() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;
    use opgp::model::layers::ConvSame;
    let _g = rng_lock();
    let device = Device::ndarray();
    device.seed(8);
    let conv = Conv2dConfig::new([3, 5], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(&device);
    let bias = conv.bias.as_ref().expect("bias").val();
    let ours = ConvSame::from_conv2d_weights(conv.weight.val(), bias);
    let x = Tensor::<4>::random([2, 3, 7, 6], Distribution::Default, &device);
    let want = values(conv.forward(x.clone()));
    let got = values(ours.forward(x.permute([0, 2, 3, 1])).permute([0, 3, 1, 2]));
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5, "{g} vs {w}");
    }
}

/// `ConvSame` on flex (burn's conv2d) equals its shifted-matmul form on ndarray, forward and
/// the input's and weight's gradients, for a 3 × 3 and a 5 × 5 kernel (1e-4 of each output's
/// scale; f32 sums in another order).
#[test]
fn conv_same_on_flex_equals_the_shifted_matmuls() {
    use burn::module::Module;
    use burn::tensor::{Distribution, TensorData};
    use opgp::model::layers::ConvSame;
    let _g = rng_lock();
    let flex = opgp::compute::CpuBackend::Flex.device().autodiff();
    let nd = Device::ndarray().autodiff();
    assert!(opgp::compute::is_flex(&flex) && !opgp::compute::is_flex(&nd));
    assert!(opgp::compute::is_flex(&opgp::compute::CpuBackend::Flex.device()));
    for k in [3, 5] {
        nd.seed(k as u64);
        let conv = ConvSame::new(4, 6, k, &nd);
        let x = Tensor::<4>::random([2, 9, 7, 4], Distribution::Normal(0.0, 1.0), &nd);
        let xd = x.to_data();
        let run = |device: &Device, conv: ConvSame| {
            let x = Tensor::<4>::from_data(xd.clone(), device).require_grad();
            let y = conv.forward(x.clone());
            let weighted = y.clone()
                * Tensor::<4>::from_data(
                    TensorData::new(
                        (0..2 * 9 * 7 * 6).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<_>>(),
                        [2, 9, 7, 6],
                    ),
                    device,
                );
            let grads = weighted.sum().backward();
            let gx = values(x.grad(&grads).expect("input gradient"));
            (values(y), gx)
        };
        let (yn, gn) = run(&nd, conv.clone());
        let (yf, gf) = run(&flex, conv.fork(&flex));
        for (name, a, b) in [("output", &yf, &yn), ("input gradient", &gf, &gn)] {
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let d = a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(scale > 0.1 && d <= 1e-4 * scale, "k = {k}, {name}: {d} of {scale}");
        }
    }
}

#[test]
fn wrap_angle_maps_differences_into_minus_pi_pi() {
    use std::f32::consts::PI;
    let device = Device::ndarray();
    let d = [0.1f32, PI, -PI, 1.5 * PI, -1.5 * PI, 2.0 * PI + 0.25, -6.0];
    let want = [0.1f32, PI, PI, -0.5 * PI, 0.5 * PI, 0.25, -6.0 + 2.0 * PI];
    let got = values(wrap_angle(Tensor::<1>::from_data(TensorData::new(d.to_vec(), [7]), &device)));
    for ((g, w), x) in got.iter().zip(want).zip(d) {
        assert!((g - w).abs() < 1e-5, "wrap({x}) = {g}, want {w}");
    }
    // The gradient is 1: the multiple of 2π is a constant of the graph.
    let ad = Device::ndarray().autodiff();
    let x = Tensor::<1>::from_data(TensorData::new(d.to_vec(), [7]), &ad).require_grad();
    let grads = wrap_angle(x.clone()).sum().backward();
    let g = x.grad(&grads).expect("gradient");
    assert_eq!(values(g), vec![1.0; 7]);
}

/// Ground truth along y = 0 at x = 1..4 and plans offset sideways by `offsets` (one row per
/// mode), as `[1, K, 4, 3]` with heading `heading`.
fn offset_plans(offsets: &[[f32; 4]], heading: f32, device: &Device) -> (Tensor<4>, Tensor<3>) {
    let k = offsets.len();
    let plans: Vec<f32> = offsets
        .iter()
        .flat_map(|o| (0..4).flat_map(move |i| [(i + 1) as f32, o[i], heading]))
        .collect();
    let gt: Vec<f32> = (1..=4).flat_map(|i| [i as f32, 0.0, 3.0, 0.0, 0.0]).collect();
    (
        Tensor::<4>::from_data(TensorData::new(plans, [1, k, 4, 3]), device),
        Tensor::<3>::from_data(TensorData::new(gt, [1, 4, 5]), device),
    )
}

#[test]
fn min_fde_mode_is_the_last_valid_steps_argmin() {
    let device = Device::ndarray();
    // FDE at step 4: 3, 0, 1.2 → mode 1; at step 3 (step 4 not logged): 1, 2, 1.2 → mode 0.
    let (plans, gt) = offset_plans(
        &[[1.0, 1.0, 1.0, 3.0], [2.0, 2.0, 2.0, 0.0], [1.2, 1.2, 1.2, 1.2]],
        0.0,
        &device,
    );
    let pick = |valid: Vec<f32>| {
        let v = Tensor::<2>::from_data(TensorData::new(valid, [1, 4]), &device);
        min_fde_mode(plans.clone(), gt.clone(), v).into_data().try_to_vec::<i64>().expect("int")
    };
    assert_eq!(pick(vec![1.0; 4]), vec![1]);
    assert_eq!(pick(vec![1.0, 1.0, 1.0, 0.0]), vec![0]);
}

/// A one-sample, 2 x 2-cell, one-frame output and targets: occupancy logits 0 (p = 1/2), the
/// given occupancy targets per class, plans `plans` against `gt`, scores `scores`.
fn tiny_case(
    targets: [[f32; 4]; 4],
    plans: Tensor<4>,
    gt: Tensor<3>,
    scores: Vec<f32>,
) -> (opgp::model::OpgpOutput, opgp::model::ModelTargets) {
    let device = plans.device();
    let k = plans.dims()[1];
    let out = opgp::model::OpgpOutput {
        occupancy: Tensor::zeros([1, 4, 1, 2, 2], &device),
        flow: None,
        plan: Some(opgp::model::PlanOutput {
            plans,
            scores: Tensor::<2>::from_data(TensorData::new(scores, [1, k]), &device),
            log_scale: None,
        }),
    };
    let t = opgp::model::ModelTargets {
        occupancy: Tensor::<5>::from_data(
            TensorData::new(targets.concat(), [1, 4, 1, 2, 2]),
            &device,
        ),
        ego_mask: Tensor::zeros([1, 1, 2, 2], &device),
        flow: None,
        ego_future: gt,
        ego_future_valid: Tensor::ones([1, 4], &device),
    };
    (out, t)
}

fn loss_config() -> opgp::model::LossConfig {
    opgp::model::LossConfig {
        focal_alpha: vec![0.25, 0.5, 0.75, 0.5],
        keypoint_steps: Vec::new(),
        label_smoothing: 0.0,
        ..Default::default()
    }
}

#[test]
fn occupancy_loss_normalised_by_positives_matches_hand_values() {
    use opgp::model::OccupancyNormalisation;
    let device = Device::ndarray();
    let (plans, gt) = offset_plans(&[[0.0; 4]], 3.0, &device);
    // Positives per class: vehicle 2, pedestrian 1, cyclist 0, occluded 1 (of 4 cells).
    let targets = [[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0; 4], [0.0, 0.0, 0.0, 1.0]];
    let (out, t) = tiny_case(targets, plans, gt, vec![0.0]);
    // At p = 1/2 (γ = 1) a positive costs α·½·ln 2 and a negative (1 − α)·½·ln 2.
    let half_ln2 = 0.5 * std::f32::consts::LN_2;
    let alpha = [0.25f32, 0.5, 0.75, 0.5];
    let pos = [2.0f32, 1.0, 0.0, 1.0];
    let sum = |c: usize| (pos[c] * alpha[c] + (4.0 - pos[c]) * (1.0 - alpha[c])) * half_ln2;
    let total = |per: [f32; 4]| 100.0 * ((per[0] + per[1] + per[2]) / 3.0 + per[3]);
    for (norm, want) in [
        (OccupancyNormalisation::Mean, total([0, 1, 2, 3].map(|c| sum(c) / 4.0))),
        // The cyclist class has no positive: its sum is divided by 1.
        (OccupancyNormalisation::Positives, total([0, 1, 2, 3].map(|c| sum(c) / pos[c].max(1.0)))),
    ] {
        let cfg = opgp::model::LossConfig { occupancy_normalisation: norm, ..loss_config() };
        let got = opgp_loss(&out, &t, &cfg).occupancy.into_scalar::<f32>();
        assert!((got - want).abs() < 1e-4 * want, "{norm:?}: {got} vs {want}");
    }
}

#[test]
fn score_cross_entropy_names_the_configured_mode() {
    use opgp::model::ScoreTarget;
    let device = Device::ndarray();
    // Mode 0: ADE 1.1, FDE 1.4 → ADE + ½FDE = 1.8 (the winner); mode 1: ADE 1.825, FDE 1.3
    // (the min-FDE mode) → 2.475.
    let (plans, gt) = offset_plans(&[[1.0, 1.0, 1.0, 1.4], [2.0, 2.0, 2.0, 1.3]], 3.0, &device);
    let (out, t) = tiny_case([[0.0; 4]; 4], plans, gt, vec![0.3, -0.2]);
    let log_z = (0.3f32.exp() + (-0.2f32).exp()).ln();
    for (target, right) in [(ScoreTarget::Winner, 0.3f32), (ScoreTarget::MinFde, -0.2)] {
        let cfg = opgp::model::LossConfig { score_target: target, ..loss_config() };
        let got = opgp_loss(&out, &t, &cfg).score.into_scalar::<f32>();
        let want = 2.0 * (log_z - right);
        assert!((got - want).abs() < 1e-5, "{target:?}: {got} vs {want}");
    }
    // soft_min_fde at T = 0.5 m: q = softmax(−1.4 / 0.5, −1.3 / 0.5) = (e^−2.8, e^−2.6) / Σ.
    let cfg = opgp::model::LossConfig {
        score_target: ScoreTarget::SoftMinFde,
        score_temperature_m: 0.5,
        ..loss_config()
    };
    let (a, b) = ((-2.8f32).exp(), (-2.6f32).exp());
    let (q0, q1) = (a / (a + b), b / (a + b));
    let want = 2.0 * (q0 * (log_z - 0.3) + q1 * (log_z + 0.2));
    let got = opgp_loss(&out, &t, &cfg).score.into_scalar::<f32>();
    assert!((got - want).abs() < 1e-5, "soft_min_fde: {got} vs {want}");
}

#[test]
fn plan_loss_wraps_the_heading_error() {
    let device = Device::ndarray();
    // The logged heading is 3.0 rad; −3.0 is 2π − 6 = 0.283 rad away, not 6.
    let near = 3.0 + (std::f32::consts::TAU - 6.0);
    let plan_loss = |heading: f32| {
        let (plans, gt) = offset_plans(&[[0.0; 4]], heading, &device);
        let (out, t) = tiny_case([[0.0; 4]; 4], plans, gt, vec![0.0]);
        opgp_loss(&out, &t, &loss_config()).plan.into_scalar::<f32>()
    };
    let (wrapped, direct) = (plan_loss(-3.0), plan_loss(near));
    assert!((wrapped - direct).abs() < 1e-5, "{wrapped} vs {direct}");
    // Smooth-L1 of 0.283 on one of three coordinates: ½·0.283² / 3.
    let want = 0.5 * (near - 3.0).powi(2) / 3.0;
    assert!((direct - want).abs() < 1e-5, "{direct} vs {want}");
}

#[test]
fn lane_codes_are_embedded_and_clamped_to_their_table() {
    let _g = rng_lock();
    let cfg = with_grid(config("tiny.toml"), 32);
    let device = Device::ndarray();
    device.seed(5);
    let model = Opgp::new(&cfg, &device).expect("valid");
    let (mut hi, _) = synthetic_batch(&cfg, 1, 9);
    hi.lanes_mask.fill(1.0);
    let lf = cfg.input.lane_features;
    let with_lane_type = |hi: &mut opgp::model::HostInput, code: f32| {
        for p in hi.lanes.chunks_exact_mut(lf) {
            p[10] = code;
        }
        values(
            model
                .forward(&hi.to_tensors(&cfg, &device).expect("shapes"))
                .plans()
                .expect("planning head"),
        )
    };
    let (one, three, far) =
        (with_lane_type(&mut hi, 1.0), with_lane_type(&mut hi, 3.0), with_lane_type(&mut hi, 99.0));
    assert_ne!(one, three, "the lane type reaches the network");
    assert_eq!(three, far, "codes past the table (4 lane types) read as the last");
}

#[test]
fn visual_channels_follow_the_history_flow_switch() {
    let mut cfg = config("tiny.toml");
    assert!(cfg.input.history_flow);
    assert_eq!(cfg.input.visual_channels, 11 * 3 + 9 + 6);
    assert_eq!(cfg.expected_visual_channels(), 48);
    cfg.input.history_flow = false;
    assert!(matches!(cfg.validate(), Err(ModelError::Config(_))), "48 channels without flow");
    cfg.input.visual_channels = 42;
    cfg.validate().expect("42 channels without flow");
}

/// small.toml's addition to the paper's structure adds exactly the weights of its layer: the
/// pixel skip, a linear map embed → 5 frames × (4 classes + 2 flow).
#[test]
fn pixel_skip_adds_one_linear_map() {
    let _g = rng_lock();
    let device = Device::ndarray();
    let base = with_grid(config("tiny.toml"), 32);
    let count = |cfg: &OpgpConfig| Opgp::new(cfg, &device).expect("valid").num_params();
    let n0 = count(&base);
    let e = base.visual.embed_dim;
    let mut skip = base.clone();
    skip.occupancy.pixel_skip = true;
    assert_eq!(count(&skip) - n0, e * 30 + 30);
    check_shapes(&skip, 2);
}

/// `occupancy.prior_probability` starts every class near the prior (RetinaNet's bias init):
/// at π = 0.01 the median initial probability is within a factor 3 of it; without it about 1/2.
#[test]
fn prior_probability_sets_the_initial_class_probabilities() {
    let _g = rng_lock();
    let device = Device::ndarray();
    let median = |cfg: &OpgpConfig| {
        device.seed(4);
        let model = Opgp::new(cfg, &device).expect("valid");
        let (hi, _) = synthetic_batch(cfg, 1, 2);
        let out = model.forward(&hi.to_tensors(cfg, &device).expect("shapes"));
        let mut p = values(burn::tensor::activation::sigmoid(out.occupancy));
        p.sort_by(f32::total_cmp);
        p[p.len() / 2]
    };
    let mut cfg = with_grid(config("tiny.toml"), 32);
    let plain = median(&cfg);
    assert!((0.3..0.7).contains(&plain), "default init: median p {plain}");
    cfg.occupancy.prior_probability = Some(0.01);
    let prior = median(&cfg);
    assert!((0.0033..0.03).contains(&prior), "prior 0.01: median p {prior}");
    cfg.occupancy.prior_probability = Some(1.5);
    assert!(matches!(cfg.validate(), Err(ModelError::Config(_))));
}

/// `plan.head = "dim"` needs one mode; "none" has no planning head at all.
#[test]
fn baseline_heads_validate_and_shape_their_outputs() {
    let _g = rng_lock();
    let mut cfg = with_grid(config("tiny.toml"), 32);
    cfg.plan.head = PlanHeadKind::Dim;
    let err = cfg.validate().expect_err("dim with 6 modes");
    assert!(err.to_string().contains("plan.modes = 1"), "{err}");
    cfg.plan.modes = 1;
    cfg.validate().expect("dim with one mode");
    let device = Device::ndarray();
    device.seed(3);
    let dim = Opgp::new(&cfg, &device).expect("dim network");
    let (hi, _) = synthetic_batch(&cfg, 2, 1);
    let input = hi.to_tensors(&cfg, &device).expect("shapes");
    let plan = dim.forward(&input).plan.expect("dim has a plan");
    assert_eq!(plan.plans.dims(), [2, 1, 50, 3]);
    assert_eq!(plan.log_scale.expect("dim predicts its scale").dims(), [2, 1, 50, 3]);

    // Without a planning head: no plan, the same occupancy shape, and exactly the planning
    // head's parameters fewer (the DIM network's are the modes head's plus its scale MLP).
    let modes = with_grid(config("tiny.toml"), 32);
    let mut none = modes.clone();
    none.plan.head = PlanHeadKind::None;
    let full = Opgp::new(&modes, &device).expect("full network");
    let occ_only = Opgp::new(&none, &device).expect("occupancy-only network");
    let (a, b) = (full.forward(&input), occ_only.forward(&input));
    assert!(b.plan.is_none());
    assert_eq!(a.occupancy.dims(), b.occupancy.dims());
    assert!(values(b.occupancy).iter().all(|v| v.is_finite()));
    let (d, h, steps) = (modes.vector.d_model, modes.plan.head_hidden, 50);
    // One query per mode: 6 queries (full) vs 1 (dim); the scale MLP: d·h + h + h·3S + 3S.
    let queries = (modes.plan.modes - 1) * d;
    let scale_mlp = d * h + h + h * 3 * steps + 3 * steps;
    assert_eq!(dim.num_params() + queries, full.num_params() + scale_mlp);
    assert!(occ_only.num_params() < dim.num_params().min(full.num_params()));
}

/// The DIM loss against hand-derived values: one sample, two steps, the second invalid; a
/// heading error of 2π + 0.1 wraps to 0.1; a log scale of 5 is clamped to 3.
#[test]
fn gaussian_nll_is_hand_derived_and_its_gradient_matches_finite_differences() {
    let device = Device::ndarray();
    let t3 =
        |v: Vec<f32>, s: [usize; 3], d: &Device| Tensor::<3>::from_data(TensorData::new(v, s), d);
    let mean = vec![1.0, 2.0, 0.1 + 2.0 * std::f32::consts::PI, 9.0, 9.0, 9.0];
    let log_scale = vec![0.0, 0.5_f32.ln(), 5.0, 0.0, 0.0, 0.0];
    let gt = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let valid = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &device);
    let got = gaussian_nll(
        t3(mean.clone(), [1, 2, 3], &device),
        t3(log_scale.clone(), [1, 2, 3], &device),
        t3(gt.clone(), [1, 2, 5], &device),
        valid.clone(),
    )
    .into_scalar::<f32>();
    let h = 0.5 * (2.0 * std::f64::consts::PI).ln();
    // x: d = 1, σ = 1; y: d = 2, σ = 0.5 (z = 4); heading: d = 0.1, σ = e³.
    let want =
        ((0.5 + h) + (0.5 * 16.0 + 0.5f64.ln() + h) + (0.5 * (0.1 / 3f64.exp()).powi(2) + 3.0 + h))
            / 3.0;
    assert!((f64::from(got) - want).abs() < 1e-5, "nll {got}, want {want}");

    // Gradient with respect to the mean and the (unclamped) log scale.
    let ad = Device::ndarray().autodiff();
    let ls = vec![0.2, -0.4, 0.1, 0.0, 0.0, 0.0];
    let nll = |m: Vec<f32>, s: Vec<f32>| -> f64 {
        let v = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &device);
        f64::from(
            gaussian_nll(
                t3(m, [1, 2, 3], &device),
                t3(s, [1, 2, 3], &device),
                t3(gt.clone(), [1, 2, 5], &device),
                v,
            )
            .into_scalar::<f32>(),
        )
    };
    let m = t3(mean.clone(), [1, 2, 3], &ad).require_grad();
    let s = t3(ls.clone(), [1, 2, 3], &ad).require_grad();
    let vad = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &ad);
    let grads = gaussian_nll(m.clone(), s.clone(), t3(gt.clone(), [1, 2, 5], &ad), vad).backward();
    let (gm, gs) =
        (values(m.grad(&grads).expect("mean grad")), values(s.grad(&grads).expect("scale grad")));
    let eps = 1e-2f32;
    for i in 0..6 {
        let bump = |v: &[f32], d: f32| {
            let mut v = v.to_vec();
            v[i] += d;
            v
        };
        let fd_m = (nll(bump(&mean, eps), ls.clone()) - nll(bump(&mean, -eps), ls.clone()))
            / (2.0 * f64::from(eps));
        let fd_s = (nll(mean.clone(), bump(&ls, eps)) - nll(mean.clone(), bump(&ls, -eps)))
            / (2.0 * f64::from(eps));
        assert!(
            (f64::from(gm[i]) - fd_m).abs() < 2e-3 * (1.0 + fd_m.abs()),
            "d/dmean[{i}] {} vs {fd_m}",
            gm[i]
        );
        assert!(
            (f64::from(gs[i]) - fd_s).abs() < 2e-3 * (1.0 + fd_s.abs()),
            "d/dlog_scale[{i}] {} vs {fd_s}",
            gs[i]
        );
    }
    // The invalid step contributes nothing.
    assert_eq!(&gm[3..], &[0.0; 3]);
}

/// The DIM network's plan term is plan_weight · NLL of its one plan and its score term is zero;
/// without a planning head both are zero; the occupancy term does not depend on the head.
#[test]
fn baseline_losses_use_the_likelihood_or_nothing() {
    let _g = rng_lock();
    let device = Device::ndarray();
    let mut dim_cfg = with_grid(config("tiny.toml"), 32);
    dim_cfg.plan.head = PlanHeadKind::Dim;
    dim_cfg.plan.modes = 1;
    dim_cfg.loss.plan_weight = 2.0;
    device.seed(6);
    let dim = Opgp::new(&dim_cfg, &device).expect("dim");
    let (hi, ht) = synthetic_batch(&dim_cfg, 2, 5);
    let input = hi.to_tensors(&dim_cfg, &device).expect("shapes");
    let targets = ht.to_tensors(&dim_cfg, &device).expect("targets");
    let out = dim.forward(&input);
    let terms = opgp_loss(&out, &targets, &dim_cfg.loss);
    let p = out.plan.clone().expect("plan");
    let nll = gaussian_nll(
        p.plans.reshape([2, 50, 3]),
        p.log_scale.expect("scale").reshape([2, 50, 3]),
        targets.ego_future.clone(),
        targets.ego_future_valid.clone(),
    );
    let [occ, flow, plan, score, total] = [
        values(terms.occupancy.clone())[0],
        values(terms.flow.clone())[0],
        values(terms.plan.clone())[0],
        values(terms.score.clone())[0],
        values(terms.total.clone())[0],
    ];
    assert!((plan - 2.0 * values(nll)[0]).abs() < 1e-5, "plan term {plan}");
    assert_eq!(score, 0.0);
    let sum = occ + flow + plan;
    assert!((total - sum).abs() < 1e-4 * sum.abs().max(1.0));

    let mut none_cfg = dim_cfg.clone();
    none_cfg.plan.head = PlanHeadKind::None;
    none_cfg.plan.modes = 6;
    device.seed(6);
    let none = Opgp::new(&none_cfg, &device).expect("occupancy only");
    let t = opgp_loss(&none.forward(&input), &targets, &none_cfg.loss);
    assert_eq!((values(t.plan)[0], values(t.score)[0]), (0.0, 0.0));
    assert!((values(t.occupancy)[0] - occ).abs() < 1e-5);
}
