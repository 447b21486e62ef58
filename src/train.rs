//! `opgp train`: AdamW with cosine warm restarts and gradient clipping on cached samples,
//! validation each epoch, atomic checkpoints and resume.
//!
//! A run folder holds `config.toml` (the network and schedule), `metrics.csv` and
//! `metrics.jsonl` (one row per epoch), and `checkpoint/` (`model.bpk`, `optimizer.bpk`,
//! `state.json`), replaced atomically after every epoch (written to `checkpoint.tmp/`, then
//! renamed), so an interrupted run resumes from its last finished epoch.
//!
//! Determinism: the weights come from `seed`; epoch `e` shuffles with a ChaCha stream of
//! (`seed`, `e`) and reseeds burn's generator (dropout) with `seed + e`, so the same seed on
//! the same CPU backend gives the same loss curve, also across a resume.
//!
//! Several devices ([`train_on`]): data parallelism with the optimiser on the first device,
//! the strategy burn-train calls `MultiDevice(OptimMainDevice)`, built here from the same
//! burn-optim pieces ([`GradientsParams::to_device`], [`GradientsAccumulator`]) because this
//! loop, not burn-train's `Learner`, owns checkpoints, resume and validation: each step forks
//! the model onto every device, each replica runs forward and backward on its share of the
//! batch in its own thread, and the gradients are summed on the first device, which steps
//! the optimiser and validates. burn's generator is reseeded per step and replica before
//! each forward pass, so such runs are as reproducible as one-device runs. See
//! [`batch_gradients`].

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::cache::{CacheError, CacheReader};
use crate::features::{FeatureConfig, Sample};
use crate::metrics::occupancy::{PrAuc, SoftIou};
use crate::model::batching::host_batch;
use crate::model::{ModelError, Opgp, OpgpConfig, TrainConfig, opgp_loss};

/// Why training stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The network or a batch.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The sample cache.
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// A file of the run folder.
    #[error("{}", path.display())]
    Io {
        /// File.
        path: PathBuf,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file of the run folder (state, metrics) could not be written or read.
    #[error("{}", path.display())]
    Json {
        /// File.
        path: PathBuf,
        /// serde's error.
        #[source]
        source: serde_json::Error,
    },
    /// Something about the inputs makes training impossible.
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io { path: path.to_path_buf(), source }
}

/// Learning rate at fractional epoch `epoch`: cosine from `lr` to `lr_min` over
/// `restart_epochs`, then a warm restart (PyTorch's `CosineAnnealingWarmRestarts`, T_mult 1).
pub fn learning_rate(cfg: &TrainConfig, epoch: f64) -> f64 {
    let t = epoch.rem_euclid(cfg.restart_epochs.max(1e-9)) / cfg.restart_epochs.max(1e-9);
    cfg.lr_min + (cfg.lr - cfg.lr_min) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// True when a sample belongs to the validation split (a stable hash of its scenario id).
pub fn is_validation(scenario_id: &str, fraction: f64) -> bool {
    // Synthetic ids carry their family as a prefix (`synth-<family>-<hex>`); the split hashes
    // the hex part only, so it is the same as for the bare 16-digit ids of older data.
    let key = match crate::synth::family_of(scenario_id) {
        Some(_) => scenario_id.rsplit('-').next().unwrap_or(scenario_id),
        None => scenario_id,
    };
    // FNV-1a: stable across platforms and Rust versions, unlike `DefaultHasher`.
    let h = key
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
    (h % 10_000) as f64 / 10_000.0 < fraction
}

/// Non-finite metrics (no validation samples) as JSON `null`, read back as NaN.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_some(v) } else { s.serialize_none() }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// One row of the metrics log.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Optimiser steps so far.
    pub step: u64,
    /// Learning rate at the end of the epoch.
    pub lr: f64,
    /// Mean training loss (total) over the epoch's steps.
    pub train_loss: f64,
    /// Mean training occupancy loss.
    pub train_occupancy: f64,
    /// Mean training flow loss.
    pub train_flow: f64,
    /// Mean training plan loss.
    pub train_plan: f64,
    /// Mean training mode-score loss.
    pub train_score: f64,
    /// Mean validation loss (total); NaN without validation samples.
    #[serde(with = "nan_as_null")]
    pub val_loss: f64,
    /// Validation PR-AUC per class: vehicle, pedestrian, cyclist, occluded.
    pub val_auc: [f64; 4],
    /// Validation soft-IoU per class.
    pub val_iou: [f64; 4],
    /// Validation minADE over the k modes, m.
    #[serde(with = "nan_as_null")]
    pub val_min_ade: f64,
    /// Validation minFDE over the k modes, m.
    #[serde(with = "nan_as_null")]
    pub val_min_fde: f64,
    /// Training samples per second.
    pub train_samples_per_s: f64,
    /// Wall seconds of the epoch (training + validation).
    pub seconds: f64,
}

impl EpochMetrics {
    const CSV_HEADER: &'static str = "epoch,step,lr,train_loss,train_occupancy,train_flow,train_plan,train_score,val_loss,\
val_auc_vehicle,val_auc_pedestrian,val_auc_cyclist,val_auc_occluded,val_iou_vehicle,val_iou_pedestrian,val_iou_cyclist,\
val_iou_occluded,val_min_ade,val_min_fde,train_samples_per_s,seconds";

    fn csv_row(&self) -> String {
        let mut v = vec![self.epoch.to_string(), self.step.to_string()];
        let f = [
            self.lr,
            self.train_loss,
            self.train_occupancy,
            self.train_flow,
            self.train_plan,
            self.train_score,
            self.val_loss,
        ];
        v.extend(f.iter().map(|x| format!("{x}")));
        v.extend(self.val_auc.iter().chain(&self.val_iou).map(|x| format!("{x}")));
        v.extend(
            [self.val_min_ade, self.val_min_fde, self.train_samples_per_s, self.seconds]
                .iter()
                .map(|x| format!("{x}")),
        );
        v.join(",")
    }
}

/// What a checkpoint remembers besides the weights and optimiser moments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs finished.
    pub epochs_done: usize,
    /// Optimiser steps so far.
    pub step: u64,
    /// Seed of the run.
    pub seed: u64,
    /// Every finished epoch's metrics.
    pub history: Vec<EpochMetrics>,
}

/// Options of one training run.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Network and schedule (with `--epochs` / `--seed` already applied).
    pub config: OpgpConfig,
    /// Training cache folder.
    pub cache: PathBuf,
    /// Feature config the cache was built with.
    pub features: FeatureConfig,
    /// Separate validation cache; without it `val_fraction` of `cache` is held out.
    pub val_cache: Option<PathBuf>,
    /// Run folder.
    pub out: PathBuf,
    /// Continue from `out/checkpoint`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
}

/// Loads every sample of a cache, split into (train, validation).
fn load_samples(opts: &TrainOptions) -> Result<(Vec<Sample>, Vec<Sample>), TrainError> {
    let read = |dir: &Path| -> Result<Vec<Sample>, TrainError> {
        let r = CacheReader::open(dir, &opts.features)?;
        (0..r.len()).map(|i| r.get(i).map_err(TrainError::from)).collect()
    };
    let all = read(&opts.cache)?;
    let (train, val) = match &opts.val_cache {
        Some(v) => (all, read(v)?),
        None => all
            .into_iter()
            .partition(|s| !is_validation(&s.scenario_id, opts.config.train.val_fraction)),
    };
    if train.is_empty() {
        return Err(TrainError::Invalid(format!(
            "no training samples in {}",
            opts.cache.display()
        )));
    }
    Ok((train, val))
}

fn write_atomic(path: &Path, text: &str) -> Result<(), TrainError> {
    crate::atomic_file::write(path, text.as_bytes()).map_err(io(path))
}

/// Writes `checkpoint.tmp/` and renames it over `checkpoint/`.
fn save_checkpoint(
    out: &Path,
    model: &Opgp,
    opt: &ModuleOptimizer,
    state: &TrainState,
) -> Result<(), TrainError> {
    let tmp = out.join("checkpoint.tmp");
    let dst = out.join("checkpoint");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    model.save(tmp.join("model.bpk"))?;
    opt.save(tmp.join("optimizer.bpk"))
        .map_err(|e| TrainError::Invalid(format!("saving the optimiser state: {e}")))?;
    let json = serde_json::to_string_pretty(state)
        .map_err(|source| TrainError::Json { path: tmp.join("state.json"), source })?;
    fs::write(tmp.join("state.json"), json).map_err(io(&tmp))?;
    if dst.exists() {
        let old = out.join("checkpoint.old");
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        fs::rename(&dst, &old).map_err(io(&dst))?;
        fs::rename(&tmp, &dst).map_err(io(&dst))?;
        fs::remove_dir_all(&old).map_err(io(&old))?;
    } else {
        fs::rename(&tmp, &dst).map_err(io(&dst))?;
    }
    Ok(())
}

fn write_logs(out: &Path, history: &[EpochMetrics]) -> Result<(), TrainError> {
    let mut csv = String::from(EpochMetrics::CSV_HEADER);
    let mut jsonl = String::new();
    for m in history {
        csv.push('\n');
        csv.push_str(&m.csv_row());
        jsonl.push_str(
            &serde_json::to_string(m)
                .map_err(|source| TrainError::Json { path: out.join("metrics.jsonl"), source })?,
        );
        jsonl.push('\n');
    }
    csv.push('\n');
    write_atomic(&out.join("metrics.csv"), &csv)?;
    write_atomic(&out.join("metrics.jsonl"), &jsonl)
}

/// Losses, occupancy PR-AUC / soft-IoU per class and minADE / minFDE on `samples`.
fn validate(
    model: &Opgp,
    cfg: &OpgpConfig,
    samples: &[Sample],
    device: &Device,
    m: &mut EpochMetrics,
) -> Result<(), TrainError> {
    if samples.is_empty() {
        m.val_loss = f64::NAN;
        return Ok(());
    }
    let mut auc: [PrAuc; 4] = Default::default();
    let mut iou: [SoftIou; 4] = Default::default();
    let (mut loss_sum, mut batches) = (0.0f64, 0usize);
    let (mut ade_sum, mut fde_sum, mut n) = (0.0f64, 0.0f64, 0usize);
    let frames = cfg.input.occupancy_frames;
    let cells = cfg.input.output_grid * cfg.input.output_grid;
    for chunk in samples.chunks(cfg.train.batch_size.max(1)) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let (hi, ht) = host_batch(&refs, &cfg.input)?;
        let input = hi.to_tensors(cfg, device)?;
        let targets = ht.to_tensors(cfg, device)?;
        let out = model.forward(&input);
        loss_sum += f64::from(opgp_loss(&out, &targets, &cfg.loss).total.into_scalar::<f32>());
        batches += 1;
        let probs = burn::tensor::activation::sigmoid(out.occupancy)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| TrainError::Invalid(format!("reading predictions: {e:?}")))?;
        for (b, _) in chunk.iter().enumerate() {
            for c in 0..4 {
                let o = ((b * 4 + c) * frames) * cells;
                let (t, p) = (&ht.occupancy[o..o + frames * cells], &probs[o..o + frames * cells]);
                auc[c].add(t, p);
                iou[c].add(t, p);
            }
        }
        let plans = out
            .plans
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| TrainError::Invalid(format!("reading plans: {e:?}")))?;
        let k = cfg.plan.modes;
        let steps = cfg.input.future_steps;
        for (b, s) in chunk.iter().enumerate() {
            let (mut best_ade, mut best_fde) = (f64::INFINITY, f64::INFINITY);
            for mode in 0..k {
                let (mut sum, mut cnt, mut last) = (0.0f64, 0usize, None);
                for t in 0..steps {
                    if s.ego_future_valid[t] == 0 {
                        continue;
                    }
                    let p = &plans[((b * k + mode) * steps + t) * 3..];
                    let g = &s.ego_future[t * 5..];
                    let d = f64::from(p[0] - g[0]).hypot(f64::from(p[1] - g[1]));
                    sum += d;
                    cnt += 1;
                    last = Some(d);
                }
                if let Some(fde) = last {
                    best_ade = best_ade.min(sum / cnt as f64);
                    best_fde = best_fde.min(fde);
                }
            }
            if best_ade.is_finite() {
                ade_sum += best_ade;
                fde_sum += best_fde;
                n += 1;
            }
        }
    }
    m.val_loss = loss_sum / batches as f64;
    for c in 0..4 {
        m.val_auc[c] = auc[c].value();
        m.val_iou[c] = iou[c].value();
    }
    m.val_min_ade = if n > 0 { ade_sum / n as f64 } else { f64::NAN };
    m.val_min_fde = if n > 0 { fde_sum / n as f64 } else { f64::NAN };
    Ok(())
}

/// Gradients (on the first device) and loss values (total, occupancy, flow, plan, score) of
/// one training batch, data-parallel over `devices` (autodiff devices; `model` lives on the
/// first). The batch is cut into contiguous parts, one per device (fewer devices are used
/// for a smaller batch); replica d runs on its part with its loss scaled by its share
/// n_d / n, so the summed gradient is Σ_d (n_d / n)·∇L_d. That is exactly the whole batch's
/// gradient for the terms normalised per sample (focal occupancy over every cell, mode
/// score) and for the plan term when every sample has the same number of valid future steps
/// (its normaliser); the flow term, normalised by the flow cells of each part, gets a close
/// one. With one device this is plain forward and backward on `model`, in this thread.
///
/// burn keeps one random generator per process, so replicas take turns for the forward
/// pass (where dropout draws), each reseeding it with `step_seed` and its index first:
/// the masks do not depend on thread timing. The backward passes run in parallel.
pub fn batch_gradients(
    model: &Opgp,
    cfg: &OpgpConfig,
    batch: &[&Sample],
    devices: &[Device],
    step_seed: u64,
) -> Result<(GradientsParams, [f32; 5]), TrainError> {
    let Some(main) = devices.first() else {
        return Err(TrainError::Invalid("no training device".into()));
    };
    let forward_turn = std::sync::Mutex::new(());
    let step = |replica: &Opgp,
                part: &[&Sample],
                device: &Device,
                share: f32,
                reseed: Option<u64>|
     -> Result<(GradientsParams, [f32; 5]), TrainError> {
        let (hi, ht) = host_batch(part, &cfg.input)?;
        let input = hi.to_tensors(cfg, device)?;
        let targets = ht.to_tensors(cfg, device)?;
        let terms = {
            let _turn = forward_turn.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(seed) = reseed {
                device.seed(seed);
            }
            opgp_loss(&replica.forward(&input), &targets, &cfg.loss)
        };
        let values = terms.values().map(|v| v * share);
        let total = if share == 1.0 { terms.total } else { terms.total.mul_scalar(share) };
        Ok((GradientsParams::from_grads(total.backward(), replica), values))
    };
    let parts = devices.len().min(batch.len()).max(1);
    if parts == 1 {
        return step(model, batch, main, 1.0, None);
    }
    let per = batch.len().div_ceil(parts);
    let results: Vec<Result<(GradientsParams, [f32; 5]), TrainError>> =
        std::thread::scope(|scope| {
            let handles: Vec<_> = batch
                .chunks(per)
                .zip(devices)
                .enumerate()
                .map(|(d, (part, device))| {
                    let replica = model.clone().fork(device);
                    let share = part.len() as f32 / batch.len() as f32;
                    let seed = step_seed.wrapping_add((d as u64) << 32);
                    scope.spawn(move || step(&replica, part, device, share, Some(seed)))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(TrainError::Invalid("a training replica panicked".into()))
                    })
                })
                .collect()
        });
    let mut sum = GradientsAccumulator::<Opgp>::new();
    let mut values = [0.0f32; 5];
    for r in results {
        let (grads, v) = r?;
        sum.accumulate(model, grads.to_device(main, model));
        for (a, b) in values.iter_mut().zip(v) {
            *a += b;
        }
    }
    Ok((sum.grads(), values))
}

/// Trains as the module docs describe on one device; returns every epoch's metrics
/// (including those of the epochs before a resume).
pub fn train(opts: &TrainOptions, device: &Device) -> Result<Vec<EpochMetrics>, TrainError> {
    train_on(opts, std::slice::from_ref(device))
}

/// [`train`], data-parallel over `devices` (see the module docs); the first holds the
/// optimiser and runs validation. One device is exactly [`train`].
pub fn train_on(opts: &TrainOptions, devices: &[Device]) -> Result<Vec<EpochMetrics>, TrainError> {
    let Some(device) = devices.first() else {
        return Err(TrainError::Invalid("no training device".into()));
    };
    let cfg = &opts.config;
    cfg.validate()?;
    let tc = &cfg.train;
    fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let config_path = opts.out.join("config.toml");
    let ckpt = opts.out.join("checkpoint");
    let replicas: Vec<Device> = devices.iter().map(|d| d.clone().autodiff()).collect();
    let ad = replicas[0].clone();

    let (train_set, val_set) = load_samples(opts)?;
    let mut model;
    let mut opt = AdamWConfig::new()
        .with_weight_decay(tc.weight_decay as f32)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(tc.grad_clip_norm)))
        .init();
    let mut state;
    if opts.resume && ckpt.join("state.json").is_file() {
        let text = fs::read_to_string(ckpt.join("state.json")).map_err(io(&ckpt))?;
        state = serde_json::from_str::<TrainState>(&text)
            .map_err(|source| TrainError::Json { path: ckpt.join("state.json"), source })?;
        if state.seed != tc.seed {
            return Err(TrainError::Invalid(format!(
                "--resume with seed {} but the run was started with seed {}",
                tc.seed, state.seed
            )));
        }
        ad.seed(tc.seed);
        model = Opgp::new(cfg, &ad)?.load(ckpt.join("model.bpk"))?;
        opt = opt
            .load(ckpt.join("optimizer.bpk"))
            .map_err(|e| TrainError::Invalid(format!("loading the optimiser state: {e}")))?;
    } else {
        if opts.resume {
            log::warn!("--resume: no checkpoint in {}, starting fresh", opts.out.display());
        }
        ad.seed(tc.seed);
        model = Opgp::new(cfg, &ad)?;
        state = TrainState { epochs_done: 0, step: 0, seed: tc.seed, history: Vec::new() };
        write_atomic(&config_path, &cfg.to_toml_string()?)?;
    }

    let steps_per_epoch = train_set.len().div_ceil(tc.batch_size.max(1));
    for epoch in state.epochs_done..tc.epochs {
        let started = Instant::now();
        ad.seed(tc.seed.wrapping_add(epoch as u64 + 1));
        let mut order: Vec<usize> = (0..train_set.len()).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(tc.seed);
        rng.set_stream(epoch as u64 + 1);
        order.shuffle(&mut rng);
        let bar = progress_bar(opts.progress, steps_per_epoch as u64, epoch + 1, tc.epochs);
        let mut sums = [0.0f64; 5];
        let mut lr = tc.lr;
        for (i, idx) in order.chunks(tc.batch_size.max(1)).enumerate() {
            let refs: Vec<&Sample> = idx.iter().map(|&j| &train_set[j]).collect();
            // Several devices reseed burn's generator per step and replica (see batch_gradients).
            let step_seed = tc
                .seed
                .wrapping_add(epoch as u64 + 1)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(state.step);
            let (grads, values) = batch_gradients(&model, cfg, &refs, &replicas, step_seed)?;
            if !values[0].is_finite() {
                return Err(TrainError::Invalid(format!(
                    "training loss is {} at epoch {} step {}; lower the learning rate",
                    values[0],
                    epoch + 1,
                    i
                )));
            }
            for (s, v) in sums.iter_mut().zip(values) {
                *s += f64::from(v);
            }
            lr = learning_rate(tc, epoch as f64 + i as f64 / steps_per_epoch as f64);
            model = opt.step(lr, model, grads);
            state.step += 1;
            bar.set_message(format!("loss {:.4}", values[0]));
            bar.inc(1);
        }
        bar.finish_and_clear();
        let train_seconds = started.elapsed().as_secs_f64();
        let n = steps_per_epoch as f64;
        let mut m = EpochMetrics {
            epoch: epoch + 1,
            step: state.step,
            lr,
            train_loss: sums[0] / n,
            train_occupancy: sums[1] / n,
            train_flow: sums[2] / n,
            train_plan: sums[3] / n,
            train_score: sums[4] / n,
            train_samples_per_s: train_set.len() as f64 / train_seconds,
            ..EpochMetrics::default()
        };
        validate(&model.valid(), cfg, &val_set, device, &mut m)?;
        m.seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "epoch {}/{}: train loss {:.4}, val loss {:.4}, val AUC veh/ped/cyc/occ {:.3}/{:.3}/{:.3}/{:.3}, minADE {:.2} m, {:.2} samples/s",
            m.epoch,
            tc.epochs,
            m.train_loss,
            m.val_loss,
            m.val_auc[0],
            m.val_auc[1],
            m.val_auc[2],
            m.val_auc[3],
            m.val_min_ade,
            m.train_samples_per_s
        );
        state.history.push(m);
        state.epochs_done = epoch + 1;
        save_checkpoint(&opts.out, &model, &opt, &state)?;
        write_logs(&opts.out, &state.history)?;
    }
    Ok(state.history)
}

fn progress_bar(show: bool, len: u64, epoch: usize, epochs: usize) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    let style = indicatif::ProgressStyle::with_template(
        "epoch {prefix} [{bar:30}] {pos}/{len} steps {per_sec} eta {eta} {msg}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix(format!("{epoch}/{epochs}"));
    bar
}

/// Loads a trained network: `run` is a run folder (its `config.toml` and
/// `checkpoint/model.bpk`).
pub fn load_run(run: &Path, device: &Device) -> Result<(Opgp, OpgpConfig), TrainError> {
    let cfg = OpgpConfig::from_file(run.join("config.toml"))?;
    let model = Opgp::new(&cfg, device)?.load(run.join("checkpoint").join("model.bpk"))?;
    Ok((model, cfg))
}
