//! The score-context head's features on a hand-built scene (every value derived by hand in
//! the comments), and training only that head on a trained network (`--init`): the plans and
//! the occupancy stay bit for bit those of the network it started from.

use std::path::{Path, PathBuf};

use burn::nn::PaddingConfig2d;
use burn::nn::pool::MaxPool2dConfig;
use burn::tensor::{Device, Tensor, TensorData};
use opgp::features::Sample;
use opgp::model::batching::{POSITION_SCALE, training_batch};
use opgp::model::score_context::{
    GridGeometry, ScoreContextInput, ego_and_leader, extra_features, score_features,
};
use opgp::model::{OpgpConfig, Trainable};
use opgp::train::{TrainOptions, load_run, train};

use crate::common::rng::rng_lock;
use crate::train::{samples, tiny, tiny_options, write_cache};

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

const GRID: usize = 128;
const S: usize = 50;

/// Plans `[1, 2, 50, 3]`: mode 0 drives straight at 12.5 m/s, mode 1 stands still with
/// heading 0.3.
fn plans(device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(2 * S * 3);
    for i in 0..S {
        v.extend([1.25 * (i + 1) as f32, 0.0, 0.0]);
    }
    for _ in 0..S {
        v.extend([0.0, 0.0, 0.3]);
    }
    Tensor::from_data(TensorData::new(v, [1, 2, S, 3]), device)
}

/// History steps of the hand-built agents.
const T: usize = 3;

/// Agents `[B, 5, 3, 5]` (network units: positions × 0.05, speeds × 0.1) and their mask. The
/// ego (agent 0) moves at (0.2, 0), (0.3, 0.4), (0.6, 0.8): speeds 0.2, 0.5, 1.0, the first
/// step invalid. With `leader`: agent 1 at (30 m, 1 m) with vx 0.4, in the corridor; agent 2
/// nearer at (10 m, 3 m), outside it; agent 3 at (5 m, 0) but invalid now; agent 4 behind
/// at (−5 m, 0). Without: agent 1 is moved out of the corridor to (30 m, −2.5 m).
fn agents(leader: &[bool], device: &Device) -> (Tensor<4>, Tensor<3>) {
    let (a, f) = (5, 5);
    let b = leader.len();
    let mut v = vec![0.0f32; b * a * T * f];
    let mut m = vec![1.0f32; b * a * T];
    for (bi, &has) in leader.iter().enumerate() {
        let at = |agent: usize, t: usize| ((bi * a + agent) * T + t) * f;
        for (t, vxy) in [[0.2, 0.0], [0.3, 0.4], [0.6, 0.8]].iter().enumerate() {
            v[at(0, t) + 2] = vxy[0];
            v[at(0, t) + 3] = vxy[1];
        }
        m[bi * a * T] = 0.0;
        let now = T - 1;
        let y1 = if has { 1.0 } else { -2.5 };
        for (agent, x, y) in [(1, 30.0, y1), (2, 10.0, 3.0), (3, 5.0, 0.0), (4, -5.0, 0.0)] {
            v[at(agent, now)] = x * POSITION_SCALE;
            v[at(agent, now) + 1] = y * POSITION_SCALE;
        }
        v[at(1, now) + 2] = 0.4;
        m[(bi * a + 3) * T + now] = 0.0;
    }
    (
        Tensor::from_data(TensorData::new(v, [b, a, T, f]), device),
        Tensor::from_data(TensorData::new(m, [b, a, T]), device),
    )
}

/// Ego speeds and the leader, derived by hand (see [`agents`]): with a leader, gap 30 / 60
/// and closing speed 1.0 − 0.4; without one, gap 1 (60 m, clamped) and closing 0.
#[test]
fn ego_and_leader_reads_the_nearest_agent_ahead_in_the_corridor() {
    let device = Device::ndarray();
    let (a, m) = agents(&[true, false], &device);
    let (speeds, leader) = ego_and_leader(&a, &m);
    let (speeds, leader) = (values(speeds), values(leader));
    let want_speeds = [0.0, 0.5, 1.0, 0.0, 0.5, 1.0];
    for (g, w) in speeds.iter().zip(want_speeds) {
        assert!((g - w).abs() < 1e-6, "speeds {speeds:?}");
    }
    let want_leader = [0.5, 0.6, 1.0, 0.0];
    for (g, w) in leader.iter().zip(want_leader) {
        assert!((g - w).abs() < 1e-6, "leader {leader:?}");
    }
}

#[test]
fn score_features_match_hand_derived_values() {
    let device = Device::ndarray();
    // Lane 0: centre points (0, 3), (10, 3), (20, 3), (30, 3); lane 1: one valid point
    // (0, −5), three padded ones at the origin that must not count.
    let (l, p, f) = (2, 4, 17);
    let mut lanes = vec![0.0f32; l * p * f];
    let mut mask = vec![0.0f32; l * p];
    for j in 0..p {
        lanes[j * f] = 10.0 * j as f32 * POSITION_SCALE;
        lanes[j * f + 1] = 3.0 * POSITION_SCALE;
        mask[j] = 1.0;
    }
    lanes[p * f + 1] = -5.0 * POSITION_SCALE;
    mask[p] = 1.0;
    // A red signal's stop point at (20, 3) (state 4 = stop); a green one's at (30, 3) and a
    // red state without a stop point at (10, 3) do not count; nor does a padded red point.
    lanes[2 * f + 13] = 4.0;
    lanes[2 * f + 14] = 1.0;
    lanes[3 * f + 13] = 6.0;
    lanes[3 * f + 14] = 1.0;
    lanes[f + 13] = 1.0;
    lanes[(p + 1) * f + 13] = 4.0;
    lanes[(p + 1) * f + 14] = 1.0;
    let lanes = Tensor::<4>::from_data(TensorData::new(lanes, [1, l, p, f]), &device);
    let lanes_mask = Tensor::<3>::from_data(TensorData::new(mask, [1, l, p]), &device);
    // Occupancy logits −20 everywhere, but: a vehicle at frame 0 (1 s) in cell (88, 66); a
    // pedestrian at frame 4 (5 s) in cell (96, 64) (under mode 1); vehicles along all of
    // row 0 at frame 4 (where a plan off the top of the grid would be clamped to).
    let n = GRID * GRID;
    let mut occ = vec![-20.0f32; 4 * 5 * n];
    let at =
        |class: usize, frame: usize, r: usize, c: usize| (class * 5 + frame) * n + r * GRID + c;
    occ[at(0, 0, 88, 66)] = 20.0;
    occ[at(1, 4, 96, 64)] = 20.0;
    for c in 0..GRID {
        occ[at(0, 4, 0, c)] = 20.0;
    }
    let occupancy = Tensor::<5>::from_data(TensorData::new(occ, [1, 4, 5, GRID, GRID]), &device);
    let d = 3;
    let query = Tensor::<3>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], [1, 2, d]),
        &device,
    );
    let scores =
        Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 3.0f32.ln()], [1, 2]), &device);
    let ego_state =
        Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 0.0, 0.0, 3.0, 4.0], [1, 5]), &device);
    let (agents_t, agents_mask) = agents(&[true], &device);
    let grid = GridGeometry { pixels_per_meter: 1.6, sdc_row: 96.0, sdc_col: 64.0 };
    let pool = MaxPool2dConfig::new([5, 5])
        .with_strides([1, 1])
        .with_padding(PaddingConfig2d::Same)
        .init();
    let out = score_features(
        ScoreContextInput {
            query,
            scores,
            plans: plans(&device),
            ego_state,
            agents: &agents_t,
            agents_mask: &agents_mask,
            lanes: &lanes,
            lanes_mask: &lanes_mask,
            occupancy: &occupancy,
            steps_per_second: 10,
        },
        grid,
        &pool,
    );
    let width = d + extra_features(l, T);
    assert_eq!(out.dims(), [1, 2, width]);
    let v = values(out);
    let (m0, m1) = (&v[..width], &v[width..]);
    let close = |got: &[f32], want: &[f32], what: &str| {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-4, "{what}[{i}]: got {g}, want {w} (all {got:?})");
        }
    };
    close(&m0[..3], &[1.0, 2.0, 3.0], "mode 0 query");
    close(&m1[..3], &[4.0, 5.0, 6.0], "mode 1 query");
    // Scores 0 and ln 3: log-softmax ln(1/4) and ln(3/4).
    close(&m0[3..5], &[0.0, 0.25f32.ln()], "mode 0 score");
    close(&m1[3..5], &[3.0f32.ln(), 0.75f32.ln()], "mode 1 score");
    // Positions at 1…5 s (steps 9, 19, …): x = 12.5 t, × 0.05.
    let pos0: Vec<f32> = (1..=5).flat_map(|t| [12.5 * t as f32 * 0.05, 0.0]).collect();
    close(&m0[5..15], &pos0, "mode 0 positions");
    close(&m1[5..15], &[0.0; 10], "mode 1 positions");
    close(&m0[15..20], &[0.0; 5], "mode 0 headings");
    close(&m1[15..20], &[0.3; 5], "mode 1 headings");
    // 12.5 m covered each second, × 0.1; the current speed ‖(3, 4)‖ = 5, × 0.1.
    close(&m0[20..25], &[1.25; 5], "mode 0 distance per second");
    close(&m1[20..25], &[0.0; 5], "mode 1 distance per second");
    close(&m0[25..26], &[0.5], "speed");
    // The ego's speeds and its leader, the same for every mode (see `agents`).
    for m in [m0, m1] {
        close(&m[26..29], &[0.0, 0.5, 1.0], "ego speeds");
        close(&m[29..31], &[0.5, 0.6], "leader");
    }
    // The rest follows 5 features further on than without the ego's history and leader.
    let (m0, m1) = (&m0[5..], &m1[5..]);
    // Route distances (t, lane), clamped at 20 m, / 20. Mode 0 at x = 12.5, 25, 37.5, 50,
    // 62.5: lane 0 nearest (10, 3), (20, 3) or (30, 3), (30, 3), (30, 3), (30, 3);
    // lane 1 only (0, −5).
    let r0 = [
        (2.5f32 * 2.5 + 9.0).sqrt(),
        (12.5f32 * 12.5 + 25.0).sqrt(),
        (25.0f32 + 9.0).sqrt(),
        20.0,
        (7.5f32 * 7.5 + 9.0).sqrt(),
        20.0,
        20.0,
        20.0,
        20.0,
        20.0,
    ];
    let r0: Vec<f32> = r0.iter().map(|d| d / 20.0).collect();
    close(&m0[26..36], &r0, "mode 0 route distances");
    // Mode 1 stays at the origin: 3 m from lane 0 (its point (0, 3)), 5 m from lane 1.
    let r1: Vec<f32> = (0..5).flat_map(|_| [3.0 / 20.0, 5.0 / 20.0]).collect();
    close(&m1[26..36], &r1, "mode 1 route distances");
    // Distance to the red stop point (20, 3): mode 0 at x = 12.5, 25, 37.5, 50, 62.5.
    let red0: Vec<f32> = [12.5f32, 25.0, 37.5, 50.0, 62.5]
        .iter()
        .map(|x| ((x - 20.0).powi(2) + 9.0).sqrt().min(20.0) / 20.0)
        .collect();
    close(&m0[36..41], &red0, "mode 0 red stop distance");
    close(&m1[36..41], &[(400.0f32 + 9.0).sqrt().min(20.0) / 20.0; 5], "mode 1 red stop distance");
    // Occupancy every 0.5 s, (vehicle ×10, pedestrian ×10, cyclist ×10). Mode 0 at 0.5 s is
    // at x = 6.25: row ⌊96.5 − 10⌋ = 86, col 64, two cells from the vehicle at (88, 66),
    // inside the 5 × 5 window: 1. At 5 s it is at x = 62.5, row ⌊96.5 − 100⌋ = −4, off the
    // grid: 0, although the clamped row 0 is occupied. Mode 1 (row 96, col 64) sits on the
    // pedestrian of frame 4 at 4.5 s and 5 s.
    let mut occ0 = vec![0.0f32; 30];
    occ0[0] = 1.0;
    close(&m0[41..71], &occ0, "mode 0 occupancy");
    let mut occ1 = vec![0.0f32; 30];
    occ1[18] = 1.0;
    occ1[19] = 1.0;
    close(&m1[41..71], &occ1, "mode 1 occupancy");
}

/// Train options for `config` on `cache` into `out`, from `init` (shared with `route_frame`).
pub(crate) fn options(
    config: OpgpConfig,
    cache: &Path,
    out: &Path,
    init: Option<&Path>,
) -> TrainOptions {
    let seed = config.train.seed;
    let epochs = config.train.epochs;
    TrainOptions {
        config,
        init: init.map(Path::to_path_buf),
        ..tiny_options(cache, out, epochs, seed, false)
    }
}

/// The tiny network trained 1 epoch with `seed` on a 6-sample cache in `dir`: the samples,
/// the cache, the run folder and its config (shared with `route_frame`).
pub(crate) fn trained_base(dir: &Path, seed: u64) -> (Vec<Sample>, PathBuf, PathBuf, OpgpConfig) {
    let cache = dir.join("cache");
    let samples = samples(6);
    write_cache(&cache, &samples);
    let mut cfg = tiny();
    cfg.train.seed = seed;
    cfg.train.epochs = 1;
    let base = dir.join("base");
    train(&options(cfg.clone(), &cache, &base, None), &Device::ndarray()).expect("train the base");
    (samples, cache, base, cfg)
}

#[test]
fn training_only_the_score_context_keeps_plans_and_occupancy() {
    let _rng = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let (samples, cache, base, base_cfg) = trained_base(dir.path(), 4);
    let device = Device::ndarray();

    let mut cfg = tiny();
    cfg.train.seed = 4;
    cfg.plan.score_context = true;
    cfg.train.trainable = Trainable::ScoreContext;
    cfg.train.epochs = 3;
    cfg.train.lr = 1e-2;
    // Without --init there is nothing to fine-tune.
    let err = train(&options(cfg.clone(), &cache, &dir.path().join("x"), None), &device)
        .expect_err("score_context without --init");
    assert!(err.to_string().contains("--init"), "{err}");
    // A different network is refused.
    let mut other = cfg.clone();
    other.plan.head_hidden += 8;
    let err = train(&options(other, &cache, &dir.path().join("y"), Some(&base)), &device)
        .expect_err("a different network");
    assert!(err.to_string().contains("network config differs"), "{err}");

    let tuned = dir.path().join("tuned");
    let history =
        train(&options(cfg, &cache, &tuned, Some(&base)), &device).expect("train the head");
    let (a, _) = load_run(&base, &device).expect("base run");
    let (b, b_cfg) = load_run(&tuned, &device).expect("tuned run");
    assert!(b_cfg.plan.score_context);
    assert!(b.num_params() > a.num_params(), "the tuned network carries the extra head");
    let refs: Vec<&_> = samples.iter().collect();
    let batch = training_batch(&refs, &b_cfg.input).expect("batch");
    let input = batch.input.to_tensors(&b_cfg, &device).expect("tensors");
    let (oa, ob) = (a.forward(&input), b.forward(&input));
    assert_eq!(values(oa.occupancy.clone()), values(ob.occupancy.clone()), "occupancy untouched");
    assert_eq!(
        values(oa.flow.clone().expect("flow")),
        values(ob.flow.clone().expect("flow")),
        "flow untouched"
    );
    assert_eq!(
        values(oa.plans().expect("plans")),
        values(ob.plans().expect("plans")),
        "plans untouched"
    );
    assert_ne!(values(oa.scores().expect("scores")), values(ob.scores().expect("scores")));
    // Starting a run without the head from one that has it would drop trained weights.
    let mut plain = base_cfg.clone();
    plain.train.epochs = 1;
    let err = train(&options(plain, &cache, &dir.path().join("z"), Some(&tuned)), &device)
        .expect_err("dropping the head");
    assert!(err.to_string().contains("network config differs"), "{err}");
    let (first, last) = (&history[0], &history[2]);
    assert!(last.train_score < first.train_score, "the score loss falls: {history:?}");
}

/// `assets/models/small-ranked` is `assets/models/small` plus a trained score-context head:
/// on fresh scenes its occupancy, flow and plans are the bundled model's bit for bit, and
/// only the scores differ (they pick another top mode in at least one of 4 scenes).
#[test]
fn the_ranked_model_is_the_bundled_network_with_other_scores() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/models");
    let device = Device::ndarray();
    let (plain, plain_cfg) = load_run(&root.join("small"), &device).expect("small");
    let (ranked, ranked_cfg) = load_run(&root.join("small-ranked"), &device).expect("ranked");
    assert!(ranked_cfg.plan.score_context && !plain_cfg.plan.score_context);
    let samples = samples(4);
    let refs: Vec<&_> = samples.iter().collect();
    let batch = training_batch(&refs, &ranked_cfg.input).expect("batch");
    let input = batch.input.to_tensors(&ranked_cfg, &device).expect("tensors");
    let (a, b) = (plain.forward(&input), ranked.forward(&input));
    assert_eq!(values(a.occupancy.clone()), values(b.occupancy.clone()), "occupancy");
    assert_eq!(values(a.flow.clone().expect("flow")), values(b.flow.clone().expect("flow")));
    assert_eq!(values(a.plans().expect("plans")), values(b.plans().expect("plans")), "plans");
    let (sa, sb) = (values(a.scores().expect("scores")), values(b.scores().expect("scores")));
    let k = ranked_cfg.plan.modes;
    let top = |s: &[f32]| -> Vec<usize> {
        s.chunks(k)
            .map(|m| (0..k).fold(0, |best, i| if m[i] > m[best] { i } else { best }))
            .collect()
    };
    assert_ne!(top(&sa), top(&sb), "the head changes some choice: {sa:?} vs {sb:?}");
}

#[test]
fn inconsistent_score_settings_are_config_errors() {
    let mut dim = tiny();
    dim.plan.head = opgp::model::PlanHeadKind::Dim;
    dim.plan.modes = 1;
    dim.plan.score_context = true;
    assert!(dim.validate().expect_err("dim + score_context").to_string().contains("score_context"));
    let mut alone = tiny();
    alone.train.trainable = Trainable::ScoreContext;
    let err = alone.validate().expect_err("trainable score_context without the head");
    assert!(err.to_string().contains("plan.score_context = true"), "{err}");
    let mut cold = tiny();
    cold.loss.score_temperature_m = 0.0;
    assert!(cold.validate().is_err(), "a zero temperature");
    let mut fine = tiny();
    fine.plan.score_context = true;
    fine.train.trainable = Trainable::ScoreContext;
    fine.validate().expect("a consistent fine-tune config");
}

#[test]
fn the_score_context_config_is_small_plus_the_head() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join("assets/configs");
    let sc = OpgpConfig::from_file(dir.join("score-context.toml")).expect("score-context.toml");
    let small = OpgpConfig::from_file(dir.join("small.toml")).expect("small.toml");
    let bundled = OpgpConfig::from_file(root.join("assets/models/small/config.toml"))
        .expect("the bundled model's config");
    assert!(sc.plan.score_context);
    assert_eq!(sc.train.trainable, Trainable::ScoreContext);
    let mut plan = sc.plan.clone();
    plan.score_context = false;
    // The bundled model's planning settings (route frame, lateral channel off), so that
    // `--init assets/models/small` loads into it and ranks the plans it makes.
    assert_eq!(plan, bundled.plan);
    // The same network and losses as small.toml.
    assert_eq!((&sc.input, &sc.visual, &sc.vector), (&small.input, &small.visual, &small.vector));
    assert_eq!(
        (&sc.occupancy, &sc.loss, sc.dropout),
        (&small.occupancy, &small.loss, small.dropout)
    );
}
