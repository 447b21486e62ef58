//! `opgp train` as a library: the schedule, the validation split, the sample → tensor layout,
//! determinism, checkpoints and resume, on a small synthetic cache.

use std::path::Path;

use opgp::cache::ShardWriter;
use opgp::features::{build_sample, FeatureConfig, Sample};
use opgp::model::batching::{ego_state, host_batch, POSITION_SCALE};
use opgp::model::{OpgpConfig, TrainConfig};
use opgp::train::{is_validation, learning_rate, load_run, train, TrainOptions};
use opgp::womd::synth::{generate, SynthConfig};

fn samples(n: u64) -> Vec<Sample> {
    let cfg = FeatureConfig::opgp();
    let synth = SynthConfig::default();
    (0..n).filter_map(|i| build_sample(&generate(&synth, 5, i), &cfg, 10).ok()).collect()
}

fn write_cache(dir: &Path, samples: &[Sample]) {
    std::fs::create_dir_all(dir).expect("cache dir");
    let mut w = ShardWriter::create(&dir.join("s.opgc"), &FeatureConfig::opgp()).expect("shard");
    for s in samples {
        w.push(s).expect("push");
    }
    w.finish().expect("finish");
}

fn tiny() -> OpgpConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/configs/tiny.toml");
    let mut cfg = OpgpConfig::from_file(path).expect("tiny config");
    cfg.train.batch_size = 3;
    cfg.train.val_fraction = 0.0;
    cfg
}

#[test]
fn learning_rate_follows_cosine_with_warm_restarts() {
    let c = TrainConfig { lr: 1e-3, lr_min: 1e-5, restart_epochs: 2.0, ..TrainConfig::default() };
    assert!((learning_rate(&c, 0.0) - 1e-3).abs() < 1e-15);
    // Half a cycle: the mean of the two ends.
    assert!((learning_rate(&c, 1.0) - (1e-3 + 1e-5) / 2.0).abs() < 1e-12);
    // A quarter: lr_min + (lr - lr_min)(1 + cos(pi/4))/2.
    let want = 1e-5 + (1e-3 - 1e-5) * (1.0 + std::f64::consts::FRAC_1_SQRT_2) / 2.0;
    assert!((learning_rate(&c, 0.5) - want).abs() < 1e-12);
    // Warm restart at every multiple of restart_epochs.
    assert!((learning_rate(&c, 4.0) - 1e-3).abs() < 1e-15);
    assert!(learning_rate(&c, 1.999) < 1.1e-5);
}

#[test]
fn validation_split_is_stable_and_has_the_requested_size() {
    let ids: Vec<String> = (0..4000).map(|i| format!("{i:016x}")).collect();
    let n = ids.iter().filter(|id| is_validation(id, 0.1)).count();
    assert!((340..460).contains(&n), "{n} of 4000 held out for fraction 0.1");
    assert!(ids.iter().all(|id| !is_validation(id, 0.0)));
    assert!(ids.iter().all(|id| is_validation(id, 1.0)));
    let again = ids.iter().filter(|id| is_validation(id, 0.1)).count();
    assert_eq!(n, again);
}

#[test]
fn samples_become_the_network_layout() {
    let s = &samples(2)[0];
    let cfg = tiny();
    let (hi, ht) = host_batch(&[s], &cfg.input).expect("layout matches the config");
    let g = cfg.input.grid;
    assert_eq!(hi.visual.len(), cfg.input.visual_channels * g * g);
    // The ego state is the SDC's last history step, unscaled and reordered to (x, y, heading, vx, vy).
    let t = cfg.input.history_steps - 1;
    let st = &s.agents.states[t * 5..t * 5 + 5];
    assert_eq!(ego_state(s, &cfg.input), [st[0], st[1], st[4], st[2], st[3]]);
    assert_eq!(&hi.ego_state[..], &[st[0], st[1], st[4], st[2], st[3]]);
    // Agent inputs are scaled: the first feature is x / 20 m.
    assert_eq!(hi.agents[t * cfg.input.agent_features], st[0] * POSITION_SCALE);
    // Class 3 (occluded) is the union of the three classes' occluded planes.
    let n = g * g;
    let frames = cfg.input.occupancy_frames;
    for k in 0..frames {
        let occ = &ht.occupancy[(3 * frames + k) * n..(3 * frames + k + 1) * n];
        for cell in (0..n).step_by(97) {
            let want = (0..3).any(|c| s.occluded.get(k * 3 + c, cell / g, cell % g));
            assert_eq!(occ[cell] != 0.0, want, "frame {k} cell {cell}");
        }
        // Observed vehicles at frame k.
        let veh = &ht.occupancy[k * n..(k + 1) * n];
        assert_eq!(veh.iter().filter(|&&v| v != 0.0).count(), s.observed.count(k * 3));
    }
    assert_eq!(ht.ego_future, s.ego_future);
}

#[test]
fn same_seed_same_curve_and_resume_continues_where_it_stopped() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    write_cache(&cache, &samples(6));
    let opts = |out: &str, epochs: usize, resume: bool| {
        let mut config = tiny();
        config.train.epochs = epochs;
        config.train.seed = 3;
        TrainOptions {
            config,
            cache: cache.clone(),
            features: FeatureConfig::opgp(),
            val_cache: None,
            out: dir.path().join(out),
            resume,
            progress: false,
        }
    };
    #[allow(deprecated, reason = "burn 0.22 marks ndarray deprecated in favour of flex, which we do not build")]
    let device = burn::tensor::Device::ndarray();
    let a = train(&opts("a", 2, false), &device).expect("train a");
    let b = train(&opts("b", 2, false), &device).expect("train b");
    let losses = |h: &[opgp::train::EpochMetrics]| h.iter().map(|m| m.train_loss).collect::<Vec<_>>();
    assert_eq!(losses(&a), losses(&b), "same seed, same loss curve");
    assert!(a[1].train_loss < a[0].train_loss, "the loss falls: {:?}", losses(&a));
    // One epoch, stop, resume to two: the same curve as the uninterrupted run.
    train(&opts("c", 1, false), &device).expect("train c, epoch 1");
    let c = train(&opts("c", 2, true), &device).expect("resume c");
    assert_eq!(losses(&c), losses(&a), "resume continues the schedule and the optimiser state");
    assert_eq!(c[1].step, a[1].step);
    let csv = std::fs::read_to_string(dir.path().join("c/metrics.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 3, "header + one row per epoch:\n{csv}");
    assert!(csv.lines().next().is_some_and(|h| h.contains("train_loss")));
    // The checkpoint loads back as a network.
    let (_, cfg) = load_run(&dir.path().join("c"), &device).expect("load the run");
    assert_eq!(cfg.train.seed, 3);
}

/// The shipped tiny model (assets/models/tiny, trained on `opgp synth --seed 1` scenes) against
/// simple baselines on the bundled validation shard (`--seed 20230505`, never trained on):
/// Waymo's vehicle occupancy PR-AUC above "current occupancy stays where it is", and the
/// top-scoring plan's error below a constant-velocity extrapolation of the ego.
#[test]
fn shipped_tiny_model_beats_the_constant_velocity_baseline() {
    use opgp::eval::{evaluate, ConstantVelocity, EvalConfig, EvalInput, EvalOptions, EvalReport, NetworkStage1, ShardSpec};
    use opgp::refine::{Refiner, RefinerConfig};
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    #[allow(deprecated, reason = "burn 0.22 marks ndarray deprecated in favour of flex, which we do not build")]
    let device = burn::tensor::Device::ndarray();
    let net = NetworkStage1::load(&root.join("assets/models/tiny"), device).expect("the shipped model loads");
    let input = EvalInput::TfRecord {
        files: vec![root.join("assets/data/val/synth-00000-of-00001.tfrecord")],
        features: FeatureConfig::opgp(),
    };
    let refiner = Refiner::new(RefinerConfig::default(), None).expect("refiner");
    let opts = EvalOptions {
        shard: ShardSpec { index: 0, count: 1 },
        batch_items: 8,
        out_dir: None,
        resume: false,
        skip_corrupt: false,
        device: "cpu".into(),
        config: EvalConfig::default(),
    };
    let report = |s: &dyn opgp::eval::Stage1| {
        let out = evaluate(&input, s, &refiner, &opts).expect("evaluate");
        let json = EvalReport::new(&out.partial.accumulator, "cpu", &s.name()).to_json();
        serde_json::from_str::<serde_json::Value>(&json).expect("json")
    };
    let (n, cv) = (report(&net), report(&ConstantVelocity));
    let auc = |r: &serde_json::Value| r["occupancy"]["vehicle"]["auc"].as_f64().expect("vehicle auc");
    let l2 = |r: &serde_json::Value, k: &str| r["planning"]["vanilla_il"][k].as_f64().expect("l2");
    eprintln!("vehicle AUC {:.3} vs {:.3}; L2 3 s {:.2} vs {:.2}, 5 s {:.2} vs {:.2}", auc(&n), auc(&cv), l2(&n, "l2_3s"), l2(&cv, "l2_3s"), l2(&n, "l2_5s"), l2(&cv, "l2_5s"));
    assert!(auc(&n) > auc(&cv), "vehicle occupancy PR-AUC {} <= persistence {}", auc(&n), auc(&cv));
    assert!(l2(&n, "l2_3s") < l2(&cv, "l2_3s") && l2(&n, "l2_5s") < l2(&cv, "l2_5s"));
}
