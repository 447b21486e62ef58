//! Stage-1 network tests on burn's ndarray CPU backend: output shapes (tiny and paper),
//! the paper parameter count, padding masks, overfitting, determinism, checkpoint round
//! trips, and hand-derived values of the unicycle integration, the focal loss, the
//! winner-take-all choice and the bilinear upsampling.

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use opgp::model::layers::upsample_bilinear_2x;
use opgp::model::{
    ModelError, Opgp, OpgpConfig, PlanConfig, focal_loss, integrate_unicycle, opgp_loss,
    synthetic_batch, winner_take_all,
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
    assert_eq!(out.flow.expect("flow head").dims(), [batch, 2, 5, g, g]);
    assert_eq!(out.plans.dims(), [batch, k, 50, 3]);
    assert_eq!(out.scores.dims(), [batch, k]);
    assert!(values(out.plans).iter().all(|v| v.is_finite()));
}

#[test]
fn configs_parse_and_paper_toml_is_the_default() {
    assert_eq!(config("paper.toml"), OpgpConfig::paper());
    let tiny = config("tiny.toml");
    assert_eq!(tiny.visual.embed_dim, 16);
    assert_eq!(tiny.plan.modes, 6);
    assert_eq!(tiny.input, OpgpConfig::paper().input);
    assert_eq!(OpgpConfig::paper().scene_tokens(), 32 + 30 + 15);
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
    // Independent count from the layer formulas (see the report / model docs): 19,964,689.
    assert_eq!(n, PAPER_PARAMS);
    // The full paper network on the 128 grid, B = 1 (about 2 s on 2 cores).
    check_shapes(&paper, 1);
}

/// Parameter count of `paper.toml`, derived by hand from the layer shapes.
const PAPER_PARAMS: usize = 19_964_689;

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
    assert_eq!(values(a.plans.clone()), values(b.plans));
    assert_eq!(values(a.occupancy.clone()), values(b.occupancy));
    // …while a valid agent does matter.
    hi.agents[0] += 1.0;
    let c = model.forward(&hi.to_tensors(&cfg, &device).expect("shapes"));
    assert_ne!(values(a.plans), values(c.plans));
}

/// Trains on 8 fixed synthetic samples (full batch) and returns the loss per step.
fn train_losses(cfg: &OpgpConfig, seed: u64, steps: usize, lr: f64) -> Vec<f32> {
    let device = Device::ndarray().autodiff();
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
        values(other.forward(&input).plans),
        values(want.plans.clone()),
        "seeds should differ"
    );
    let loaded = other.load(&path).expect("load");
    let got = loaded.forward(&input);
    assert_eq!(values(got.plans), values(want.plans));
    assert_eq!(values(got.scores), values(want.scores));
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
