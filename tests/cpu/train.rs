//! `opgp train` as a library: the schedule, the validation split, the sample → tensor layout,
//! determinism, checkpoints and resume, on a small synthetic cache.

use std::path::Path;

use crate::common::rng as common_rng;
use common_rng::rng_lock;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use opgp::cache::ShardWriter;
use opgp::features::{FeatureConfig, Sample, build_sample};
use opgp::model::Opgp;
use opgp::model::batching::{
    HISTORY_FLOW_SCALE, POSITION_SCALE, ego_state, host_batch, training_batch,
};
use opgp::model::{OpgpConfig, TrainConfig};
use opgp::synth::{SynthConfig, generate};
use opgp::train::{
    TrainOptions, batch_gradients, is_validation, learning_rate, load_run, train, train_on,
};

/// `n` seeded synthetic scenes' samples at anchor step 10 (shared with `score_context`).
pub(crate) fn samples(n: u64) -> Vec<Sample> {
    let cfg = FeatureConfig::opgp();
    let synth = SynthConfig::default();
    (0..n).filter_map(|i| build_sample(&generate(&synth, 5, i), &cfg, 10).ok()).collect()
}

/// One cache shard of `samples` in `dir`.
pub(crate) fn write_cache(dir: &Path, samples: &[Sample]) {
    std::fs::create_dir_all(dir).expect("cache dir");
    let mut w = ShardWriter::create(&dir.join("s.opgc"), &FeatureConfig::opgp()).expect("shard");
    for s in samples {
        w.push(s).expect("push");
    }
    w.finish().expect("finish");
}

/// `tiny.toml` with batch 3 and no validation split.
pub(crate) fn tiny() -> OpgpConfig {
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
    // The last 6 visual channels are the history flow, (dx, dy) per class, scaled.
    let dense = s.history_flow.to_dense();
    assert!(dense.iter().any(|&v| v != 0.0), "the sample has some history flow");
    let first = cfg.input.visual_channels - 6;
    for c in 0..3 {
        for cell in 0..n {
            for j in 0..2 {
                let got = hi.visual[(first + 2 * c + j) * n + cell];
                assert_eq!(got, dense[(c * n + cell) * 2 + j] * HISTORY_FLOW_SCALE);
            }
        }
    }
}

/// Options to train the tiny config on `cache` into `out` for `epochs` with `seed`.
pub(crate) fn tiny_options(
    cache: &Path,
    out: &Path,
    epochs: usize,
    seed: u64,
    resume: bool,
) -> TrainOptions {
    let mut config = tiny();
    config.train.epochs = epochs;
    config.train.seed = seed;
    TrainOptions {
        config,
        cache: cache.to_path_buf(),
        features: FeatureConfig::opgp(),
        val_cache: None,
        out: out.to_path_buf(),
        resume,
        init: None,
        progress: false,
    }
}

#[test]
fn same_seed_same_curve_and_resume_continues_where_it_stopped() {
    let _rng = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    write_cache(&cache, &samples(6));
    let opts = |out: &str, epochs: usize, resume: bool| {
        tiny_options(&cache, &dir.path().join(out), epochs, 3, resume)
    };
    // The default CPU backend (flex), with the replicas `opgp train` uses on two cores.
    let device = opgp::compute::Compute::cpu().burn_device().expect("cpu device");
    let a = train(&opts("a", 2, false), &device).expect("train a");
    let b = train(&opts("b", 2, false), &device).expect("train b");
    let losses =
        |h: &[opgp::train::EpochMetrics]| h.iter().map(|m| m.train_loss).collect::<Vec<_>>();
    assert_eq!(losses(&a), losses(&b), "same seed, same loss curve");
    let pair = [device.clone(), device.clone()];
    let p = train_on(&opts("p", 2, false), &pair).expect("train p, two replicas");
    let q = train_on(&opts("q", 2, false), &pair).expect("train q, two replicas");
    assert_eq!(losses(&p), losses(&q), "same seed, same loss curve on two replicas");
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

/// Every gradient value of `model`'s parameters, in visiting order.
fn flat_grads(model: &Opgp, grads: &GradientsParams) -> Vec<f32> {
    struct Flat<'a>(&'a GradientsParams, Vec<f32>);
    impl ModuleVisitor for Flat<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.0.get::<D>(param.id) {
                self.1.extend(g.into_data().try_to_vec::<f32>().expect("f32 gradient"));
            }
        }
    }
    let mut v = Flat(grads, Vec::new());
    model.visit(&mut v);
    v.1
}

/// Data parallelism: two and three replicas on a batch of three different samples (split
/// 2 + 1 and 1 + 1 + 1) give the single-device gradient and losses, every term included (each
/// part normalised by the whole batch's denominators; a wrong split, a replica fed the whole
/// batch or a part normalised by its own positives would not), on the default CPU backend.
#[test]
fn data_parallel_gradients_equal_the_single_device_gradients() {
    let _rng = rng_lock();
    let cfg = tiny();
    let all = samples(3);
    assert_eq!(all.len(), 3);
    let refs: Vec<&Sample> = all.iter().collect();
    let batch = training_batch(&refs, &cfg.input).expect("batch");
    let cpu = opgp::compute::Compute::cpu().burn_device().expect("cpu device");
    let ad = cpu.clone().autodiff();
    ad.seed(7);
    let model = Opgp::new(&cfg, &ad).expect("model");
    let (g1, v1) =
        batch_gradients(&model, &cfg, &batch, std::slice::from_ref(&ad), 0).expect("one device");
    let a = flat_grads(&model, &g1);
    assert!(a.len() > 10_000, "{} gradient values", a.len());
    let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    for n in [2, 3] {
        let (g2, v2) =
            batch_gradients(&model, &cfg, &batch, &vec![ad.clone(); n], 0).expect("replicas");
        let b = flat_grads(&model, &g2);
        assert_eq!(a.len(), b.len());
        let worst = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(scale > 0.0 && worst <= 1e-4 * scale, "{n}: max |Δgrad| {worst} vs {scale}");
        for (x, y) in v1.iter().zip(&v2) {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "{n}: losses {v1:?} vs {v2:?}");
        }
    }
    // `train_on` two devices: the same schedule, a falling loss, and deterministic even with
    // dropout. (Its curve is close to, not equal to, the one-device curve: dropout draws
    // other masks.)
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    write_cache(&cache, &samples(6));
    // Dropout on: its masks come from burn's one generator, reseeded per step and replica.
    let opts = |out: &str| TrainOptions {
        config: OpgpConfig {
            dropout: 0.1,
            train: TrainConfig { epochs: 2, seed: 3, ..tiny().train },
            ..tiny()
        },
        cache: cache.clone(),
        features: FeatureConfig::opgp(),
        val_cache: None,
        out: dir.path().join(out),
        resume: false,
        init: None,
        progress: false,
    };
    let one = train(&opts("one"), &cpu).expect("one device");
    let two = train_on(&opts("two"), &[cpu.clone(), cpu.clone()]).expect("two devices");
    let again = train_on(&opts("again"), &[cpu.clone(), cpu.clone()]).expect("two devices again");
    assert_eq!(
        two.iter().map(|m| m.step).collect::<Vec<_>>(),
        one.iter().map(|m| m.step).collect::<Vec<_>>()
    );
    assert!(
        two[1].train_loss < two[0].train_loss,
        "{} then {}",
        two[0].train_loss,
        two[1].train_loss
    );
    assert_eq!(
        two.iter().map(|m| m.train_loss).collect::<Vec<_>>(),
        again.iter().map(|m| m.train_loss).collect::<Vec<_>>()
    );
}

/// The bundled model (`BUNDLED_MODEL`, trained on `opgp synth --seed 1` scenes) against
/// simple baselines on the bundled validation shard (`--seed 20230505`, never trained on):
/// Waymo's vehicle occupancy PR-AUC above "current occupancy stays where it is", and the
/// top-scoring plan's error below a constant-velocity extrapolation of the ego.
#[test]
fn bundled_model_beats_the_constant_velocity_baseline() {
    let _rng = rng_lock();
    use opgp::eval::{
        ConstantVelocity, EvalConfig, EvalInput, EvalOptions, EvalReport, NetworkStage1, ShardSpec,
        evaluate,
    };
    use opgp::refine::{Refiner, RefinerConfig};
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let device = burn::tensor::Device::ndarray();
    let net = NetworkStage1::load(&root.join(opgp::eval::BUNDLED_MODEL), device)
        .expect("the shipped model loads");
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
        closed_loop: None,
    };
    let report = |s: &dyn opgp::eval::Stage1| {
        let out = evaluate(&input, s, &refiner, &opts).expect("evaluate");
        let json = EvalReport::new(&out.partial.accumulator, "cpu", &s.name()).to_json();
        serde_json::from_str::<serde_json::Value>(&json).expect("json")
    };
    let (n, cv) = (report(&net), report(&ConstantVelocity));
    let auc =
        |r: &serde_json::Value| r["occupancy"]["vehicle"]["auc"].as_f64().expect("vehicle auc");
    let l2 = |r: &serde_json::Value, k: &str| r["planning"]["vanilla_il"][k].as_f64().expect("l2");
    eprintln!(
        "vehicle AUC {:.3} vs {:.3}; L2 3 s {:.2} vs {:.2}, 5 s {:.2} vs {:.2}",
        auc(&n),
        auc(&cv),
        l2(&n, "l2_3s"),
        l2(&cv, "l2_3s"),
        l2(&n, "l2_5s"),
        l2(&cv, "l2_5s")
    );
    assert!(auc(&n) > auc(&cv), "vehicle occupancy PR-AUC {} <= persistence {}", auc(&n), auc(&cv));
    assert!(l2(&n, "l2_3s") < l2(&cv, "l2_3s") && l2(&n, "l2_5s") < l2(&cv, "l2_5s"));
}

/// torch's `clip_grad_norm_` by hand: gradients (3, 4) and (12) have the global norm 13; with
/// max norm 6.5 every gradient is scaled by 6.5 / (13 + 1e-6), the direction kept. (burn's
/// per-parameter clip would leave (3, 4), norm 5, alone and cut (12) to 6.5.)
#[test]
fn global_norm_clipping_matches_torch_by_hand() {
    use burn::nn::{Linear, LinearConfig};
    use opgp::train::clip::{clip_grad_norm, global_grad_norm};
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let device = burn::tensor::Device::ndarray();
    // Linear 2 → 1: weight [2, 1], bias [1].
    let layer: Linear = LinearConfig::new(2, 1).init(&device);
    let bias = layer.bias.as_ref().expect("bias");
    let grads = || {
        let mut g = GradientsParams::new();
        g.register::<2>(
            layer.weight.id,
            Tensor::from_data(burn::tensor::TensorData::new(vec![3.0f32, 4.0], [2, 1]), &device),
        );
        g.register::<1>(
            bias.id,
            Tensor::from_data(burn::tensor::TensorData::new(vec![12.0f32], [1]), &device),
        );
        g
    };
    let read = |g: &GradientsParams| {
        let w = g.get::<2>(layer.weight.id).expect("weight grad").into_data();
        let b = g.get::<1>(bias.id).expect("bias grad").into_data();
        (w.try_to_vec::<f32>().expect("f32"), b.try_to_vec::<f32>().expect("f32"))
    };
    let mut g = grads();
    assert!((global_grad_norm(&layer, &g) - 13.0).abs() < 1e-12);
    let norm = clip_grad_norm(&layer, &mut g, 6.5);
    assert!((norm - 13.0).abs() < 1e-12, "the norm before clipping: {norm}");
    let f = (6.5 / (13.0 + 1e-6)) as f32;
    let (w, b) = read(&g);
    assert_eq!(w, vec![3.0 * f, 4.0 * f]);
    assert_eq!(b, vec![12.0 * f]);
    assert!((global_grad_norm(&layer, &g) - 6.5).abs() < 1e-5);
    // Below the limit (and with clipping off) nothing changes.
    for max in [13.5, 0.0] {
        let mut g = grads();
        clip_grad_norm(&layer, &mut g, max);
        assert_eq!(read(&g), (vec![3.0, 4.0], vec![12.0]), "max norm {max}");
    }
}

/// The streaming loader gives batch i = samples order[i·B..], decoded by several threads with
/// a shallow prefetch, exactly as building the batches in one thread does.
#[test]
fn streaming_loader_keeps_the_order_of_the_samples() {
    use opgp::cache::CacheReader;
    use opgp::train::loader::{Batches, LoaderOptions};
    let dir = tempfile::tempdir().expect("tempdir");
    let all = samples(7);
    write_cache(&dir.path().join("cache"), &all);
    let reader = std::sync::Arc::new(
        CacheReader::open(&dir.path().join("cache"), &FeatureConfig::opgp()).expect("open"),
    );
    let cfg = tiny();
    let order = vec![5usize, 0, 3, 6, 1, 2, 4];
    for (threads, prefetch) in [(1, 1), (3, 1), (2, 4)] {
        let opts = LoaderOptions { batch_size: 2, threads, prefetch };
        let got: Vec<_> = Batches::new(reader.clone(), order.clone(), &cfg.input, &opts)
            .map(|b| b.expect("batch"))
            .collect();
        assert_eq!(got.len(), 4, "7 samples in batches of 2");
        for (b, chunk) in got.iter().zip(order.chunks(2)) {
            let refs: Vec<&Sample> = chunk.iter().map(|&i| &all[i]).collect();
            assert_eq!(b, &training_batch(&refs, &cfg.input).expect("batch"));
        }
    }
    // A bad index is an error from the stream, not a panic or a hang.
    let opts = LoaderOptions { batch_size: 2, threads: 2, prefetch: 1 };
    let mut it = Batches::new(reader, vec![0, 1, 99, 2], &cfg.input, &opts);
    assert!(it.next().expect("first batch").is_ok());
    assert!(it.next().expect("second batch").is_err());
}

/// A crash between the two renames of a checkpoint save leaves only `checkpoint.old/`:
/// `--resume` takes it (and says so), reruns the lost epoch and ends on the uninterrupted
/// curve. A half-written `checkpoint.tmp/` is ignored.
#[test]
fn resume_falls_back_to_the_previous_checkpoint() {
    use opgp::train::checkpoint::{Slot, latest};
    let _rng = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    write_cache(&cache, &samples(6));
    let opts = |out: &str, epochs: usize, resume: bool| {
        tiny_options(&cache, &dir.path().join(out), epochs, 5, resume)
    };
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let device = burn::tensor::Device::ndarray();
    let losses =
        |h: &[opgp::train::EpochMetrics]| h.iter().map(|m| m.train_loss).collect::<Vec<_>>();
    let whole = train(&opts("whole", 3, false), &device).expect("uninterrupted");
    let run = dir.path().join("crashed");
    train(&opts("crashed", 2, false), &device).expect("two epochs");
    assert_eq!(latest(&run).expect("read").expect("a checkpoint").slot, Slot::Current);
    // The state of a crash after `checkpoint/ → checkpoint.old/` of epoch 3's save, with a
    // stale staging folder beside it.
    std::fs::rename(run.join("checkpoint"), run.join("checkpoint.old")).expect("rename");
    std::fs::create_dir_all(run.join("checkpoint.tmp")).expect("staging");
    std::fs::write(run.join("checkpoint.tmp/model.bpk"), b"half").expect("half a file");
    let point = latest(&run).expect("read").expect("the previous checkpoint");
    assert_eq!((point.slot, point.state.epochs_done), (Slot::Previous, 2));
    // The weights of a run folder load from it too.
    load_run(&run, &device).expect("load from checkpoint.old");
    let resumed = train(&opts("crashed", 3, true), &device).expect("resume");
    assert_eq!(losses(&resumed), losses(&whole));
    let point = latest(&run).expect("read").expect("checkpoint");
    assert_eq!((point.slot, point.state.epochs_done), (Slot::Current, 3));
    assert!(!run.join("checkpoint.old").exists() && !run.join("checkpoint.tmp").exists());
    // Nothing to resume from: a fresh start (reported), not an error.
    assert!(latest(&dir.path().join("none")).expect("read").is_none());
}

/// The validation metrics of a run recounted from the network's outputs on the same samples:
/// top-1 = the first maximal score, min-FDE mode = the first minimal final error, flow EPE
/// over the cells with true flow.
#[test]
fn validation_metrics_match_a_recount_from_the_outputs() {
    use opgp::train::validate_run;
    let _rng = rng_lock();
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    let all = samples(5);
    write_cache(&cache, &all);
    let mut config = tiny();
    config.train.epochs = 1;
    let opts = TrainOptions {
        config,
        cache: cache.clone(),
        features: FeatureConfig::opgp(),
        val_cache: None,
        out: dir.path().join("run"),
        resume: false,
        init: None,
        progress: false,
    };
    #[allow(
        deprecated,
        reason = "burn 0.22 marks ndarray deprecated in favour of flex; these tests keep running on it"
    )]
    let device = burn::tensor::Device::ndarray();
    train(&opts, &device).expect("train");
    let m = validate_run(&dir.path().join("run"), &cache, &FeatureConfig::opgp(), &device)
        .expect("validate");
    let (model, cfg) = load_run(&dir.path().join("run"), &device).expect("load");
    let refs: Vec<&Sample> = all.iter().collect();
    let (hi, ht) = host_batch(&refs, &cfg.input).expect("batch");
    let out = model.forward(&hi.to_tensors(&cfg, &device).expect("tensors"));
    let f = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().expect("f32");
    let (plans, scores) = (
        f(out.plans().expect("planning head")),
        out.scores().expect("planning head").into_data().try_to_vec::<f32>().expect("f32"),
    );
    let flow = out.flow.expect("flow head").into_data().try_to_vec::<f32>().expect("f32");
    let (k, steps) = (cfg.plan.modes, cfg.input.future_steps);
    let (mut top1_fde, mut hits, mut min_ade) = (0.0f64, 0usize, 0.0f64);
    for (b, s) in all.iter().enumerate() {
        let err = |mode: usize, t: usize| {
            let p = &plans[((b * k + mode) * steps + t) * 3..];
            f64::from(p[0] - s.ego_future[t * 5]).hypot(f64::from(p[1] - s.ego_future[t * 5 + 1]))
        };
        let last = (0..steps).rev().find(|&t| s.ego_future_valid[t] != 0).expect("a valid step");
        let sc = &scores[b * k..(b + 1) * k];
        let top = (0..k).fold(0, |m, i| if sc[i] > sc[m] { i } else { m });
        let best = (0..k).fold(0, |m, i| if err(i, last) < err(m, last) { i } else { m });
        top1_fde += err(top, last);
        hits += usize::from(top == best);
        let valid: Vec<usize> = (0..steps).filter(|&t| s.ego_future_valid[t] != 0).collect();
        min_ade += (0..k)
            .map(|i| valid.iter().map(|&t| err(i, t)).sum::<f64>() / valid.len() as f64)
            .fold(f64::INFINITY, f64::min);
    }
    let n = all.len() as f64;
    // Validation runs in batches of 3, the recount in one batch of 5: equal up to f32 rounding.
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1.0);
    assert!(close(m.val_top1_fde, top1_fde / n), "{} vs {}", m.val_top1_fde, top1_fde / n);
    assert!(close(m.val_min_ade, min_ade / n), "{} vs {}", m.val_min_ade, min_ade / n);
    assert_eq!(m.val_score_accuracy, hits as f64 / n);
    let (mut epe, mut cells) = (0.0f64, 0usize);
    let half = ht.flow.len() / all.len() / 2;
    for b in 0..all.len() {
        for i in 0..half {
            let o = b * 2 * half;
            let (tx, ty) = (ht.flow[o + i], ht.flow[o + half + i]);
            if tx != 0.0 || ty != 0.0 {
                epe += f64::from(flow[o + i] - tx).hypot(f64::from(flow[o + half + i] - ty));
                cells += 1;
            }
        }
    }
    assert!(cells > 0);
    assert!(
        close(m.val_flow_epe, epe / cells as f64),
        "{} vs {}",
        m.val_flow_epe,
        epe / cells as f64
    );
}
