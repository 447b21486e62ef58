//! `opgp train`: AdamW with cosine warm restarts and global-norm gradient clipping
//! ([`clip`]) on cached samples streamed from the memory-mapped cache ([`loader`]),
//! validation each epoch, crash-safe checkpoints and resume ([`checkpoint`]).
//!
//! A run folder holds `config.toml` (the network and schedule), `metrics.csv` and
//! `metrics.jsonl` (one row per epoch), and `checkpoint/` (`model.bpk`, `optimizer.bpk`,
//! `state.json`), replaced after every epoch so that a crash at any point leaves a complete
//! checkpoint: an interrupted run resumes from its last finished epoch.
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

use std::sync::Arc;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::cache::{CacheError, CacheReader};
use crate::features::FeatureConfig;
use crate::metrics::occupancy::{PrAuc, SoftIou};
use crate::model::{
    HostBatch, LossDenominators, ModelError, Opgp, OpgpConfig, TrainConfig, Trainable, opgp_loss,
    opgp_loss_with,
};

pub mod checkpoint;
pub mod clip;
pub mod loader;

use checkpoint::{ResumePoint, Slot};
use loader::{Batches, LoaderOptions};

/// Why training stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Ctrl-C or SIGTERM between steps: the checkpoint of the last finished epoch is kept
    /// (saved atomically at its end); `--resume` redoes the interrupted epoch to the same
    /// numbers.
    #[error(transparent)]
    Interrupted(#[from] crate::interrupt::Interrupted),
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

/// One row of the metrics log. Rows written by older builds lack the newer fields; they
/// read back as 0.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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
    /// Mean global gradient norm before clipping.
    pub train_grad_norm: f64,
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
    /// Validation ADE of the top-scoring mode (the plan Vanilla-IL runs and stage 2 refines), m.
    #[serde(with = "nan_as_null")]
    pub val_top1_ade: f64,
    /// Validation FDE of the top-scoring mode, m.
    #[serde(with = "nan_as_null")]
    pub val_top1_fde: f64,
    /// Fraction of validation samples whose top-scoring mode is the min-FDE mode.
    #[serde(with = "nan_as_null")]
    pub val_score_accuracy: f64,
    /// Validation flow end-point error, cells: mean ‖pred − true‖ over cells with non-zero
    /// true flow (NaN without a flow head).
    #[serde(with = "nan_as_null")]
    pub val_flow_epe: f64,
    /// Training samples per second.
    pub train_samples_per_s: f64,
    /// Wall seconds of the epoch (training + validation).
    pub seconds: f64,
}

impl EpochMetrics {
    const CSV_HEADER: &'static str = "epoch,step,lr,train_loss,train_occupancy,train_flow,train_plan,train_score,\
train_grad_norm,val_loss,val_auc_vehicle,val_auc_pedestrian,val_auc_cyclist,val_auc_occluded,val_iou_vehicle,\
val_iou_pedestrian,val_iou_cyclist,val_iou_occluded,val_min_ade,val_min_fde,val_top1_ade,val_top1_fde,\
val_score_accuracy,val_flow_epe,train_samples_per_s,seconds";

    fn csv_row(&self) -> String {
        let mut v = vec![self.epoch.to_string(), self.step.to_string()];
        let f = [
            self.lr,
            self.train_loss,
            self.train_occupancy,
            self.train_flow,
            self.train_plan,
            self.train_score,
            self.train_grad_norm,
            self.val_loss,
        ];
        v.extend(f.iter().map(|x| format!("{x}")));
        v.extend(self.val_auc.iter().chain(&self.val_iou).map(|x| format!("{x}")));
        v.extend(
            [
                self.val_min_ade,
                self.val_min_fde,
                self.val_top1_ade,
                self.val_top1_fde,
                self.val_score_accuracy,
                self.val_flow_epe,
                self.train_samples_per_s,
                self.seconds,
            ]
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
    /// Start from this run folder's trained weights instead of a fresh network (same
    /// network config; a score-context head the run lacks starts fresh). Ignored on resume.
    pub init: Option<PathBuf>,
    /// Show a progress bar.
    pub progress: bool,
}

/// The samples a run trains and validates on: indices into the (memory-mapped) caches.
struct Split {
    train_reader: Arc<CacheReader>,
    train: Vec<usize>,
    val_reader: Arc<CacheReader>,
    val: Vec<usize>,
}

/// Opens the caches and splits them: all of `cache` and all of `val_cache` when one is given,
/// else `cache` by the hashed `val_fraction` of the scenario ids (every anchor of a scenario
/// on the same side).
fn open_split(opts: &TrainOptions) -> Result<Split, TrainError> {
    let train_reader = Arc::new(CacheReader::open(&opts.cache, &opts.features)?);
    let split = match &opts.val_cache {
        Some(v) => {
            // A validation cache may differ in what does not change a sample's layout (e.g.
            // one anchor per scene while training takes several): read it with its own config.
            let features = crate::cache::folder_config(v)?.unwrap_or_else(|| opts.features.clone());
            let val_reader = Arc::new(CacheReader::open(v, &features)?);
            let val = (0..val_reader.len()).collect();
            Split { train: (0..train_reader.len()).collect(), train_reader, val_reader, val }
        }
        None => {
            let (mut train, mut val) = (Vec::new(), Vec::new());
            for i in 0..train_reader.len() {
                let id = train_reader.scenario_id(i)?;
                if is_validation(&id, opts.config.train.val_fraction) {
                    val.push(i);
                } else {
                    train.push(i);
                }
            }
            Split { val_reader: train_reader.clone(), train_reader, train, val }
        }
    };
    if split.train.is_empty() {
        return Err(TrainError::Invalid(format!(
            "no training samples in {}",
            opts.cache.display()
        )));
    }
    Ok(split)
}

fn write_atomic(path: &Path, text: &str) -> Result<(), TrainError> {
    crate::atomic_file::write(path, text.as_bytes()).map_err(io(path))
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

/// Per-mode (ADE, FDE) of one sample's plans against its logged future, over the valid steps
/// (FDE at the last valid one); `None` when no step is valid.
fn mode_errors(plans: &[f32], gt: &[f32], valid: &[f32], k: usize) -> Option<Vec<(f64, f64)>> {
    let steps = valid.len();
    (0..k)
        .map(|mode| {
            let (mut sum, mut cnt, mut last) = (0.0f64, 0usize, None);
            for t in (0..steps).filter(|&t| valid[t] != 0.0) {
                let p = &plans[(mode * steps + t) * 3..];
                let g = &gt[t * 5..];
                let d = f64::from(p[0] - g[0]).hypot(f64::from(p[1] - g[1]));
                sum += d;
                cnt += 1;
                last = Some(d);
            }
            last.map(|fde| (sum / cnt as f64, fde))
        })
        .collect()
}

fn read_back<const D: usize>(
    t: burn::tensor::Tensor<D>,
    what: &str,
) -> Result<Vec<f32>, TrainError> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::Invalid(format!("reading {what}: {e:?}")))
}

/// The one readback of a training step: its loss terms (total, occupancy, flow, plan,
/// score) and the global norm of its gradients ([`clip::squared_grad_norm`]) in one tensor.
fn read_step(
    model: &Opgp,
    grads: &GradientsParams,
    terms: Tensor<1>,
) -> Result<([f32; 5], f64), TrainError> {
    // Gradients live on the inner (non-autodiff) device; the terms are detached.
    let terms = terms.without_autodiff();
    let squared = clip::squared_grad_norm(model, grads)
        .unwrap_or_else(|| Tensor::zeros([1], &terms.device()));
    let v = read_back(Tensor::cat(vec![terms, squared], 0), "the loss terms and gradient norm")?;
    if v.len() != 6 {
        return Err(TrainError::Invalid(format!("{} step values read back, want 6", v.len())));
    }
    Ok((std::array::from_fn(|i| v[i]), f64::from(v[5]).sqrt()))
}

/// Sums behind the validation metrics, filled batch by batch.
#[derive(Default)]
struct Validation {
    auc: [PrAuc; 4],
    iou: [SoftIou; 4],
    loss_sum: f64,
    batches: usize,
    /// Samples with a valid future; sums of minADE, minFDE, top-1 ADE, top-1 FDE; hits.
    plans: usize,
    min_ade: f64,
    min_fde: f64,
    top1_ade: f64,
    top1_fde: f64,
    is_min_fde: usize,
    epe_sum: f64,
    epe_cells: u64,
    has_flow: bool,
}

impl Validation {
    fn add(
        &mut self,
        model: &Opgp,
        cfg: &OpgpConfig,
        batch: &HostBatch,
        device: &Device,
    ) -> Result<(), TrainError> {
        let input = batch.input.to_tensors(cfg, device)?;
        let targets = batch.targets.to_tensors(cfg, device)?;
        let out = model.forward(&input);
        self.loss_sum += f64::from(opgp_loss(&out, &targets, &cfg.loss).total.into_scalar::<f32>());
        self.batches += 1;
        let ht = &batch.targets;
        let frames = cfg.input.occupancy_frames;
        let cells = cfg.input.output_grid * cfg.input.output_grid;
        let probs = read_back(burn::tensor::activation::sigmoid(out.occupancy), "predictions")?;
        for b in 0..batch.len() {
            for c in 0..4 {
                let o = ((b * 4 + c) * frames) * cells;
                let (t, p) = (&ht.occupancy[o..o + frames * cells], &probs[o..o + frames * cells]);
                self.auc[c].add(t, p);
                self.iou[c].add(t, p);
            }
        }
        if let Some(flow) = out.flow.filter(|_| !ht.flow.is_empty()) {
            self.has_flow = true;
            let pred = read_back(flow, "flow")?;
            // [B, 2, T, H, W]: dx and dy planes of sample b, frame t are n = T·H·W apart.
            let n = frames * cells;
            for b in 0..batch.len() {
                let o = b * 2 * n;
                for i in 0..n {
                    let (tx, ty) = (ht.flow[o + i], ht.flow[o + n + i]);
                    if tx != 0.0 || ty != 0.0 {
                        let dx = f64::from(pred[o + i] - tx);
                        let dy = f64::from(pred[o + n + i] - ty);
                        self.epe_sum += dx.hypot(dy);
                        self.epe_cells += 1;
                    }
                }
            }
        }
        // An occupancy-only network has no plans to score.
        let Some(plan) = out.plan else { return Ok(()) };
        let plans = read_back(plan.plans, "plans")?;
        let scores = read_back(plan.scores, "scores")?;
        let (k, steps) = (cfg.plan.modes, cfg.input.future_steps);
        for b in 0..batch.len() {
            let Some(err) = mode_errors(
                &plans[b * k * steps * 3..(b + 1) * k * steps * 3],
                &ht.ego_future[b * steps * 5..(b + 1) * steps * 5],
                &ht.ego_future_valid[b * steps..(b + 1) * steps],
                k,
            ) else {
                continue;
            };
            let top = crate::eval::selection::top_score(&scores[b * k..(b + 1) * k]);
            // First minimum, as argmin.
            let best_fde = (0..k).fold(0, |m, i| if err[i].1 < err[m].1 { i } else { m });
            self.plans += 1;
            self.min_ade += err.iter().map(|e| e.0).fold(f64::INFINITY, f64::min);
            self.min_fde += err[best_fde].1;
            self.top1_ade += err[top].0;
            self.top1_fde += err[top].1;
            self.is_min_fde += usize::from(top == best_fde);
        }
        Ok(())
    }

    fn finish(&self, m: &mut EpochMetrics) {
        let mean = |sum: f64, n: usize| if n > 0 { sum / n as f64 } else { f64::NAN };
        m.val_loss = mean(self.loss_sum, self.batches);
        for c in 0..4 {
            m.val_auc[c] = self.auc[c].value();
            m.val_iou[c] = self.iou[c].value();
        }
        m.val_min_ade = mean(self.min_ade, self.plans);
        m.val_min_fde = mean(self.min_fde, self.plans);
        m.val_top1_ade = mean(self.top1_ade, self.plans);
        m.val_top1_fde = mean(self.top1_fde, self.plans);
        m.val_score_accuracy = mean(self.is_min_fde as f64, self.plans);
        m.val_flow_epe =
            if self.has_flow { mean(self.epe_sum, self.epe_cells as usize) } else { f64::NAN };
    }
}

/// Losses, occupancy PR-AUC / soft-IoU per class, minADE / minFDE, top-1 ADE / FDE, score
/// accuracy and flow EPE of `model` on samples `indices` of `reader`.
fn validate(
    model: &Opgp,
    cfg: &OpgpConfig,
    reader: &Arc<CacheReader>,
    indices: &[usize],
    device: &Device,
    m: &mut EpochMetrics,
) -> Result<(), TrainError> {
    let mut v = Validation::default();
    let opts = loader_options(&cfg.train);
    for batch in Batches::new(reader.clone(), indices.to_vec(), &cfg.input, &opts) {
        v.add(model, cfg, &batch?, device)?;
    }
    v.finish(m);
    Ok(())
}

fn loader_options(tc: &TrainConfig) -> LoaderOptions {
    LoaderOptions {
        batch_size: tc.batch_size.max(1),
        threads: tc.loader_threads.max(1),
        prefetch: tc.prefetch_batches.max(1),
    }
}

/// The validation metrics (the `val_*` fields) of a trained run on every sample of `cache`
/// (`opgp train --validate-only`).
pub fn validate_run(
    run: &Path,
    cache: &Path,
    features: &FeatureConfig,
    device: &Device,
) -> Result<EpochMetrics, TrainError> {
    let (model, cfg) = load_run(run, device)?;
    let reader = Arc::new(CacheReader::open(cache, features)?);
    let indices: Vec<usize> = (0..reader.len()).collect();
    let mut m = EpochMetrics::default();
    let started = Instant::now();
    validate(&model, &cfg, &reader, &indices, device, &mut m)?;
    m.seconds = started.elapsed().as_secs_f64();
    Ok(m)
}

/// Gradients (on the first device) and loss values (total, occupancy, flow, plan, score) of
/// one training batch, data-parallel over `devices` (autodiff devices; `model` lives on the
/// first; the same device may appear several times, as on the CPU, where the replicas then
/// run on its cores in parallel). The batch is cut into contiguous parts, one per device
/// (fewer devices are used for a smaller batch); every part's loss divides by the whole
/// batch's denominators ([`LossDenominators`]: positive cells, flow cells, valid steps,
/// samples), so the parts' losses add up to the whole batch's loss and their summed
/// gradient is its gradient, up to float rounding. With one device this is plain forward
/// and backward on `model`, in this thread.
///
/// burn keeps one random generator per process, so with dropout the replicas take turns for
/// the forward pass (where dropout draws), each reseeding it with `step_seed` and its index
/// first: the masks do not depend on thread timing. The backward passes run in parallel, and
/// without dropout the forward passes too.
pub fn batch_gradients(
    model: &Opgp,
    cfg: &OpgpConfig,
    batch: &HostBatch,
    devices: &[Device],
    step_seed: u64,
) -> Result<(GradientsParams, [f32; 5]), TrainError> {
    let (grads, terms) = batch_gradients_on_device(model, cfg, batch, devices, step_seed)?;
    let v = read_back(terms, "the loss terms")?;
    Ok((grads, std::array::from_fn(|i| v.get(i).copied().unwrap_or(f32::NAN))))
}

/// [`batch_gradients`] with the loss terms (total, occupancy, flow, plan, score) left on the
/// first device as one `[5]` tensor (detached, not read back), so that the training step
/// reads them with the gradient norm in one transfer.
pub fn batch_gradients_on_device(
    model: &Opgp,
    cfg: &OpgpConfig,
    batch: &HostBatch,
    devices: &[Device],
    step_seed: u64,
) -> Result<(GradientsParams, Tensor<1>), TrainError> {
    let Some(main) = devices.first() else {
        return Err(TrainError::Invalid("no training device".into()));
    };
    let forward_turn = std::sync::Mutex::new(());
    let step = |replica: &Opgp,
                part: &HostBatch,
                device: &Device,
                den: Option<&LossDenominators>,
                reseed: Option<u64>|
     -> Result<(GradientsParams, Tensor<1>), TrainError> {
        let input = part.input.to_tensors(cfg, device)?;
        let targets = part.targets.to_tensors(cfg, device)?;
        let terms = {
            // Dropout is the only draw from burn's generator in a forward pass: without it
            // the replicas need not take turns.
            let _turn =
                (cfg.dropout > 0.0).then(|| forward_turn.lock().unwrap_or_else(|e| e.into_inner()));
            if let Some(seed) = reseed {
                device.seed(seed);
            }
            let out = replica.forward(&input);
            match den {
                Some(den) => opgp_loss_with(&out, &targets, &cfg.loss, &den.to_device(device)),
                None => opgp_loss(&out, &targets, &cfg.loss),
            }
        };
        let values = terms.stacked();
        Ok((GradientsParams::from_grads(terms.total.backward(), replica), values))
    };
    let n = batch.len();
    let parts = devices.len().min(n).max(1);
    if parts == 1 {
        return step(model, batch, main, None, None);
    }
    // The whole batch's denominators, from its targets (no gradient flows through them).
    let den = LossDenominators::of(&batch.targets.to_tensors(cfg, main)?, &cfg.loss);
    let den = &den;
    let pieces: Vec<HostBatch> =
        crate::model::part_ranges(n, parts).into_iter().map(|r| batch.slice(r)).collect();
    let results: Vec<Result<(GradientsParams, Tensor<1>), TrainError>> =
        std::thread::scope(|scope| {
            let handles: Vec<_> = pieces
                .iter()
                .zip(devices)
                .enumerate()
                .map(|(d, (part, device))| {
                    let replica = model.clone().fork(device);
                    let seed = step_seed.wrapping_add((d as u64) << 32);
                    let step = &step;
                    scope.spawn(move || step(&replica, part, device, Some(den), Some(seed)))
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
    let mut values: Option<Tensor<1>> = None;
    for r in results {
        let (grads, v) = r?;
        sum.accumulate(model, grads.to_device(main, model));
        let v = v.to_device(main);
        values = Some(match values {
            Some(a) => a + v,
            None => v,
        });
    }
    let values = values.ok_or_else(|| TrainError::Invalid("an empty batch".into()))?;
    Ok((sum.grads(), values))
}

/// What [`train_step`] returns: the model after the step and what the step measured.
pub struct TrainStep {
    /// The model after the optimiser's update (unchanged where the loss was not finite).
    pub model: Opgp,
    /// Loss terms of the batch before the update: total, occupancy, flow, plan, score.
    pub terms: [f32; 5],
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
}

/// One training step, as `opgp train` takes it and `opgp bench train` times it: forward and
/// loss on each of `devices` (autodiff devices; [`batch_gradients_on_device`]), backward, one
/// readback of the loss terms and the gradient norm, global-norm clipping to the config's
/// `grad_clip_norm` and the optimiser's update at `lr`. Where the loss is not finite the
/// model is returned without an update, for the caller to stop on.
pub fn train_step(
    model: Opgp,
    opt: &mut burn::optim::ModuleOptimizer,
    cfg: &OpgpConfig,
    batch: &HostBatch,
    devices: &[Device],
    step_seed: u64,
    lr: f64,
) -> Result<TrainStep, TrainError> {
    let (mut grads, terms) = batch_gradients_on_device(&model, cfg, batch, devices, step_seed)?;
    let (terms, grad_norm) = read_step(&model, &grads, terms)?;
    if !terms[0].is_finite() {
        return Ok(TrainStep { model, terms, grad_norm });
    }
    clip::clip_to_norm(&model, &mut grads, grad_norm, cfg.train.grad_clip_norm);
    Ok(TrainStep { model: opt.step(lr, model, grads), terms, grad_norm })
}

/// Trains as the module docs describe on one device; returns every epoch's metrics
/// (including those of the epochs before a resume).
pub fn train(opts: &TrainOptions, device: &Device) -> Result<Vec<EpochMetrics>, TrainError> {
    train_on(opts, std::slice::from_ref(device))
}

/// Where a run starts: a fresh network, or a checkpoint (`--resume`), with the message that
/// says which.
fn start_point(opts: &TrainOptions) -> Result<Option<ResumePoint>, TrainError> {
    if !opts.resume {
        return Ok(None);
    }
    let found = checkpoint::latest(&opts.out)?;
    match &found {
        Some(p) if p.slot == Slot::Current => {
            eprintln!("resuming from {} (epoch {} done)", p.dir.display(), p.state.epochs_done)
        }
        Some(p) => eprintln!(
            "resuming from {} (epoch {} done): {} is missing, the last save was interrupted between its renames",
            p.dir.display(),
            p.state.epochs_done,
            opts.out.join(checkpoint::CURRENT).display()
        ),
        None => eprintln!(
            "--resume: no checkpoint in {} ({} or {}), starting fresh",
            opts.out.display(),
            checkpoint::CURRENT,
            checkpoint::PREVIOUS
        ),
    }
    Ok(found)
}

/// The network a fresh run starts from: new weights, or `opts.init`'s trained ones (the
/// network parts of its config must equal this run's, but for a score-context head this run
/// adds).
fn initial_model(opts: &TrainOptions, device: &Device) -> Result<Opgp, TrainError> {
    let cfg = &opts.config;
    let Some(init) = &opts.init else {
        if cfg.train.trainable != Trainable::All {
            return Err(TrainError::Invalid(format!(
                "train.trainable = \"{}\" trains part of a trained network: name it with --init RUN",
                cfg.train.trainable.name()
            )));
        }
        return Ok(Opgp::new(cfg, device)?);
    };
    let (model, init_cfg) = load_run(init, device)?;
    // This run may add a score-context head, not drop one the run it starts from has.
    let adds_head = cfg.plan.score_context && !init_cfg.plan.score_context;
    let mut plan = cfg.plan.clone();
    plan.score_context &= !adds_head;
    // The frame the actions are integrated in may change: the same action MLP learns to
    // read its second output as a lateral speed instead of a yaw rate.
    plan.frame = init_cfg.plan.frame;
    plan.max_lateral_speed = init_cfg.plan.max_lateral_speed;
    let same_network = cfg.input == init_cfg.input
        && cfg.visual == init_cfg.visual
        && cfg.vector == init_cfg.vector
        && cfg.occupancy == init_cfg.occupancy
        && plan == init_cfg.plan
        && cfg.dropout == init_cfg.dropout;
    if !same_network {
        return Err(TrainError::Invalid(format!(
            "--init {}: its network config differs from this run's (only plan.score_context may be added and plan.frame changed)",
            init.display()
        )));
    }
    eprintln!("starting from the weights of {}", init.display());
    if adds_head {
        return Ok(model.with_fresh_score_context(cfg, device)?);
    }
    Ok(model)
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
    let replicas: Vec<Device> = devices.iter().map(|d| d.clone().autodiff()).collect();
    let ad = replicas[0].clone();

    let split = open_split(opts)?;
    let mut model;
    // Clipping is ours (global norm, `clip`), not the optimiser's (per parameter).
    let mut opt = AdamWConfig::new().with_weight_decay(tc.weight_decay as f32).init();
    let mut state;
    if let Some(point) = start_point(opts)? {
        state = point.state;
        if state.seed != tc.seed {
            return Err(TrainError::Invalid(format!(
                "--resume with seed {} but the run was started with seed {}",
                tc.seed, state.seed
            )));
        }
        ad.seed(tc.seed);
        model = Opgp::new(cfg, &ad)?.load(point.dir.join("model.bpk"))?;
        opt = opt
            .load(point.dir.join("optimizer.bpk"))
            .map_err(|e| TrainError::Invalid(format!("loading the optimiser state: {e}")))?;
    } else {
        ad.seed(tc.seed);
        model = initial_model(opts, &ad)?;
        state = TrainState { epochs_done: 0, step: 0, seed: tc.seed, history: Vec::new() };
        write_atomic(&config_path, &cfg.to_toml_string()?)?;
    }

    model = match tc.trainable {
        Trainable::All => model,
        Trainable::ScoreContext => model.train_only_score_context()?,
        Trainable::PlanHead => model.train_only_plan_head()?,
    };

    let loader = loader_options(tc);
    let log_lines = opts.progress && !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let steps_per_epoch = split.train.len().div_ceil(loader.batch_size);
    for epoch in state.epochs_done..tc.epochs {
        let started = Instant::now();
        ad.seed(tc.seed.wrapping_add(epoch as u64 + 1));
        let mut order = split.train.clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(tc.seed);
        rng.set_stream(epoch as u64 + 1);
        order.shuffle(&mut rng);
        let bar = progress_bar(opts.progress, steps_per_epoch as u64, epoch + 1, tc.epochs);
        let mut sums = [0.0f64; 5];
        let mut norm_sum = 0.0f64;
        let mut lr = tc.lr;
        let batches = Batches::new(split.train_reader.clone(), order, &cfg.input, &loader);
        for (i, batch) in batches.enumerate() {
            crate::interrupt::check()?;
            let batch = batch?;
            // Several devices reseed burn's generator per step and replica (see batch_gradients).
            let step_seed = tc
                .seed
                .wrapping_add(epoch as u64 + 1)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(state.step);
            lr = learning_rate(tc, epoch as f64 + i as f64 / steps_per_epoch as f64);
            let step = train_step(model, &mut opt, cfg, &batch, &replicas, step_seed, lr)?;
            model = step.model;
            let (values, norm) = (step.terms, step.grad_norm);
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
            norm_sum += norm;
            state.step += 1;
            bar.set_message(format!("loss {:.4}", values[0]));
            bar.inc(1);
            // Without a terminal the bar is hidden: a line every tenth of an epoch instead.
            if log_lines && (i + 1) % (steps_per_epoch / 10).max(1) == 0 {
                eprintln!(
                    "epoch {}/{}: step {}/{steps_per_epoch}, mean loss {:.4}, {:.0} s",
                    epoch + 1,
                    tc.epochs,
                    i + 1,
                    sums[0] / (i + 1) as f64,
                    started.elapsed().as_secs_f64()
                );
            }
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
            train_grad_norm: norm_sum / n,
            train_samples_per_s: split.train.len() as f64 / train_seconds,
            ..EpochMetrics::default()
        };
        validate(&model.valid(), cfg, &split.val_reader, &split.val, device, &mut m)?;
        m.seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "epoch {}/{}: train loss {:.4}, val loss {:.4}, val AUC veh/ped/cyc/occ {:.3}/{:.3}/{:.3}/{:.3}, minADE {:.2} m, top-1 FDE {:.2} m, top-1 = min-FDE {:.3}, flow EPE {:.2}, {:.2} samples/s",
            m.epoch,
            tc.epochs,
            m.train_loss,
            m.val_loss,
            m.val_auc[0],
            m.val_auc[1],
            m.val_auc[2],
            m.val_auc[3],
            m.val_min_ade,
            m.val_top1_fde,
            m.val_score_accuracy,
            m.val_flow_epe,
            m.train_samples_per_s
        );
        state.history.push(m);
        state.epochs_done = epoch + 1;
        checkpoint::save(&opts.out, &model, &opt, &state)?;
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
/// `checkpoint/model.bpk`, or `checkpoint.old/model.bpk` where an interrupted save left only
/// that, [`checkpoint::model_file`]).
pub fn load_run(run: &Path, device: &Device) -> Result<(Opgp, OpgpConfig), TrainError> {
    let cfg = OpgpConfig::from_file(run.join("config.toml"))?;
    let model = Opgp::new(&cfg, device)?.load(checkpoint::model_file(run))?;
    Ok((model, cfg))
}
