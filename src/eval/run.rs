//! [`evaluate`]: stream a dataset through stage 1 and stage 2 in batches and accumulate both
//! tables, one shard at a time, with partial results that survive interruption.
//!
//! - Input: TFRecord files (scenario → [`scenario_samples`]: validation, then a sample at
//!   every anchor step) or a sample
//!   cache ([`CacheReader`]). The unit of sharding is a stream item: a good scenario record in
//!   file order, or a cached sample; shard I of N owns items i ≡ I (mod N). The j-th corrupt
//!   record of the stream is counted by shard j mod N, so merged skip counts are exact too.
//! - Skips, counted by reason, never errors: corrupt records (`corrupt_record`), scenarios
//!   that fail validation or cannot be featurised (`FeatureError::reason`, e.g.
//!   `bad_timestamps`, `no_route`), samples whose route is unusable (`no_route`), cached
//!   records that do not fit the config (`bad_record`). Repairs validation made are counted
//!   in `repaired` (for a cache, from `preprocess`'s failures files).
//! - Partial results: after every batch the shard's [`Partial`] is written to
//!   `OUT/part-IIIII-of-NNNNN.json` (temp file + rename, so a crash leaves the previous
//!   complete file). A rerun with `resume` continues after the items already counted; results
//!   do not depend on where batches start, so the resumed total equals an uninterrupted run.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use crate::cache::{CacheError, CacheReader, FailuresFile, failures_path, shard_files};
use crate::features::{FeatureConfig, Sample, anchor_steps, scenario_samples};
use crate::refine::Refiner;
use crate::womd::Scenario;
use crate::womd::tfrecord::{ReaderOptions, ScenarioStream};

use super::accumulate::SceneCollisions;
use super::closed_loop::{ClosedLoopConfig, ClosedLoopPart, evaluate_scenarios};
pub use super::partial::{PARTIAL_FORMAT, Partial, Timings, Transfers, merge_partials};
pub use super::shard::ShardSpec;
use super::stage1::Stage1Output;
use super::stage1::predict_checked;
use super::stage2::{Stage2Run, run_stage2};
use super::{EvalAccumulator, EvalConfig, EvalError, Stage1};

/// What to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub enum EvalInput {
    /// WOMD TFRecord files, featurised with `features`.
    TfRecord {
        /// Files in stream order.
        files: Vec<PathBuf>,
        /// Feature config (the network's).
        features: FeatureConfig,
    },
    /// A sample cache folder (or one shard file) built with `features`.
    Cache {
        /// Folder or `.opgc` file.
        path: PathBuf,
        /// The config it was built with.
        features: FeatureConfig,
    },
}

impl EvalInput {
    /// The feature config.
    pub fn features(&self) -> &FeatureConfig {
        match self {
            Self::TfRecord { features, .. } | Self::Cache { features, .. } => features,
        }
    }

    /// File names of the input (labels partial results; shards must agree on them).
    pub fn names(&self) -> Result<Vec<String>, EvalError> {
        let name = |p: &Path| {
            p.file_name()
                .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned())
        };
        Ok(match self {
            Self::TfRecord { files, .. } => files.iter().map(|p| name(p)).collect(),
            Self::Cache { path, .. } => shard_files(path)?.iter().map(|p| name(p)).collect(),
        })
    }
}

/// How to run (nothing here changes the numbers, except which shard is evaluated).
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOptions {
    /// Which shard.
    pub shard: ShardSpec,
    /// Stream items (scenarios or cached samples) per batch. Default 8.
    pub batch_items: usize,
    /// Folder for the partial results (none: keep them in memory only).
    pub out_dir: Option<PathBuf>,
    /// Continue from this shard's partial in `out_dir` when it exists with the same settings.
    pub resume: bool,
    /// Skip and count corrupt TFRecord records instead of failing. Default true.
    pub skip_corrupt: bool,
    /// Label of the device(s) that run the stages, for the report.
    pub device: String,
    /// The protocol.
    pub config: EvalConfig,
    /// Also evaluate in closed loop ([`super::closed_loop`]) with this protocol (TFRecord
    /// input only: the simulation needs the scenarios). Default none.
    pub closed_loop: Option<ClosedLoopConfig>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            shard: ShardSpec::default(),
            batch_items: 8,
            out_dir: None,
            resume: true,
            skip_corrupt: true,
            device: "cpu".into(),
            config: EvalConfig::default(),
            closed_loop: None,
        }
    }
}

/// What [`evaluate`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOutcome {
    /// The shard's partial result (complete).
    pub partial: Partial,
    /// Where it was written, if anywhere.
    pub path: Option<PathBuf>,
    /// Items that were already counted by a previous, interrupted run.
    pub resumed_items: u64,
}

/// Evaluates one shard of `input`; see the module docs. `progress` is called after every
/// batch with the shard's items done so far.
pub fn evaluate(
    input: &EvalInput,
    stage1: &dyn Stage1,
    refiner: &Refiner,
    options: &EvalOptions,
) -> Result<EvalOutcome, EvalError> {
    evaluate_with_progress(input, stage1, refiner, options, &mut |_| {})
}

/// [`evaluate`] with a progress callback.
pub fn evaluate_with_progress(
    input: &EvalInput,
    stage1: &dyn Stage1,
    refiner: &Refiner,
    options: &EvalOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<EvalOutcome, EvalError> {
    options.config.validate()?;
    if options.batch_items == 0 {
        return Err(EvalError::Config("batch_items must be positive".into()));
    }
    let features = input.features();
    features.validate().map_err(EvalError::Features)?;
    if let Some(c) = &options.closed_loop {
        c.validate()?;
        if matches!(input, EvalInput::Cache { .. }) {
            return Err(EvalError::Config(
                "closed-loop evaluation simulates scenarios: give TFRecord files, not a sample cache".into(),
            ));
        }
    }
    let fresh = Partial {
        format: PARTIAL_FORMAT,
        shard: options.shard,
        complete: false,
        items_done: 0,
        stream_errors_seen: 0,
        stage1: stage1.name(),
        device: options.device.clone(),
        inputs: input.names()?,
        features_hash: format!("{:016x}", features.hash()),
        eval_config: options.config.clone(),
        refiner_config: refiner.config().clone(),
        timings: Timings::default(),
        transfers: refiner.gpu().map(|_| Transfers::default()),
        accumulator: EvalAccumulator::new(&options.config),
        closed_loop: options.closed_loop.as_ref().map(ClosedLoopPart::new),
    };
    let path = match &options.out_dir {
        Some(dir) => {
            fs::create_dir_all(dir)
                .map_err(|source| EvalError::PartialIo { path: dir.clone(), source })?;
            Some(dir.join(options.shard.file_name()))
        }
        None => None,
    };
    let mut state = match path.as_deref().filter(|p| options.resume && p.exists()) {
        Some(p) => {
            let old = Partial::read(p)?;
            if !old.same_settings(&fresh) || old.shard != fresh.shard {
                return Err(EvalError::Partial {
                    path: p.to_path_buf(),
                    reason: "holds results made with other settings (model, data, configs); rerun with --fresh or another --out".into(),
                });
            }
            old
        }
        None => fresh,
    };
    let resumed_items = state.items_done;
    if !state.complete {
        let mut run = Run {
            stage1,
            refiner,
            options,
            state: &mut state,
            path: path.as_deref(),
            mark: Instant::now(),
        };
        match input {
            EvalInput::TfRecord { files, features } => run.tfrecords(files, features, progress)?,
            EvalInput::Cache { path: cache, features } => run.cache(cache, features, progress)?,
        }
        state.complete = true;
        if let Some(p) = &path {
            state.write(p)?;
        }
    }
    Ok(EvalOutcome { partial: state, path, resumed_items })
}

/// One shard's run in progress.
struct Run<'a> {
    stage1: &'a dyn Stage1,
    refiner: &'a Refiner<'a>,
    options: &'a EvalOptions,
    state: &'a mut Partial,
    path: Option<&'a Path>,
    /// When the time up to the last saved batch was added to `timings.total_s`.
    mark: Instant,
}

impl Run<'_> {
    fn tfrecords(
        &mut self,
        files: &[PathBuf],
        features: &FeatureConfig,
        progress: &mut dyn FnMut(u64),
    ) -> Result<(), EvalError> {
        let reader =
            ReaderOptions { skip_corrupt: self.options.skip_corrupt, ..ReaderOptions::default() };
        let mut stream = ScenarioStream::new(files.to_vec(), reader);
        let shard = self.options.shard;
        let (mut item, mut owned_seen) = (0u64, 0u64);
        let mut pending: Vec<Scenario> = Vec::new();
        loop {
            let t_read = Instant::now();
            let next = stream.next().transpose()?;
            self.state.timings.features_s += t_read.elapsed().as_secs_f64();
            let errors = stream.skipped_count() as u64;
            // Corrupt records met since the last count; record j belongs to shard j mod N.
            let mut corrupt = 0;
            for j in self.state.stream_errors_seen..errors {
                corrupt += u64::from(shard.owns(j));
            }
            self.state.stream_errors_seen = self.state.stream_errors_seen.max(errors);
            self.state.accumulator.skip("corrupt_record", corrupt);
            let Some((_, scenario)) = next else { break };
            let mine = shard.owns(item);
            item += 1;
            if !mine {
                continue;
            }
            owned_seen += 1;
            if owned_seen <= self.state.items_done {
                continue; // counted by the interrupted run
            }
            pending.push(scenario);
            if pending.len() == self.options.batch_items {
                self.tfrecord_batch(&std::mem::take(&mut pending), features)?;
                progress(self.state.items_done);
            }
        }
        if !pending.is_empty() {
            self.tfrecord_batch(&pending, features)?;
            progress(self.state.items_done);
        }
        Ok(())
    }

    fn tfrecord_batch(
        &mut self,
        scenarios: &[Scenario],
        features: &FeatureConfig,
    ) -> Result<(), EvalError> {
        let t0 = Instant::now();
        let samples = featurise(scenarios, features, &mut self.state.accumulator);
        self.state.timings.features_s += t0.elapsed().as_secs_f64();
        if let Some(part) = &mut self.state.closed_loop {
            evaluate_scenarios(
                scenarios,
                features,
                self.stage1,
                self.refiner,
                &self.options.config,
                part,
            )?;
        }
        self.samples_batch(&samples, scenarios.len() as u64)
    }

    fn cache(
        &mut self,
        path: &Path,
        features: &FeatureConfig,
        progress: &mut dyn FnMut(u64),
    ) -> Result<(), EvalError> {
        let reader = CacheReader::open(path, features)?;
        let shard = self.options.shard;
        if self.state.items_done == 0
            && shard.index == 0
            && self.state.accumulator.skipped.is_empty()
        {
            // Scenarios `opgp preprocess` could not turn into samples, and its repairs, listed
            // beside each shard.
            let (skipped, repaired) = preprocess_failures(path)?;
            for (reason, n) in skipped {
                self.state.accumulator.skip(&reason, n);
            }
            for (reason, n) in repaired {
                self.state.accumulator.repair(&reason, n);
            }
        }
        let mine: Vec<usize> = (0..reader.len())
            .filter(|&i| shard.owns(i as u64))
            .skip(self.state.items_done as usize)
            .collect();
        for chunk in mine.chunks(self.options.batch_items) {
            let t0 = Instant::now();
            let samples = read_cached(&reader, chunk, &mut self.state.accumulator);
            self.state.timings.features_s += t0.elapsed().as_secs_f64();
            self.samples_batch(&samples, chunk.len() as u64)?;
            progress(self.state.items_done);
        }
        Ok(())
    }

    /// Stage 1, stage 2 and metrics of one batch, then the partial is saved.
    fn samples_batch(&mut self, samples: &[Sample], items: u64) -> Result<(), EvalError> {
        let cfg = &self.options.config;
        if !samples.is_empty() {
            let counter = self.refiner.gpu().map(|g| g.transfers.clone());
            let snap = || counter.as_ref().map(|c| c.snapshot()).unwrap_or_default();
            let (t0, b0) = (Instant::now(), snap());
            let out = predict_checked(self.stage1, samples)?;
            let (t1, b1) = (Instant::now(), snap());
            let scored =
                refine_and_score(samples, &out, cfg, self.refiner, &mut self.state.accumulator)?;
            let (t2, b2) = (Instant::now(), snap());
            if let Some(tr) = &mut self.state.transfers {
                tr.stage1.add(b1.since(b0));
                tr.stage2.add(b2.since(b1));
                if scored.on_device {
                    tr.stage2_device_batches += 1;
                } else {
                    tr.stage2_host_batches += 1;
                }
            }
            let tm = &mut self.state.timings;
            tm.stage1_s += (t1 - t0).as_secs_f64();
            tm.stage2_s += (t2 - t1).as_secs_f64() - scored.metrics_s;
            tm.metrics_s += scored.metrics_s;
            tm.stage1_samples += samples.len() as u64;
            tm.stage2_problems += scored.scenes.len() as u64;
        }
        self.state.items_done += items;
        let now = Instant::now();
        self.state.timings.total_s += (now - self.mark).as_secs_f64();
        self.mark = now;
        if let Some(p) = self.path {
            self.state.write(p)?;
        }
        // Ctrl-C / SIGTERM: stop here, with this batch (closed loop included) saved.
        crate::interrupt::check()?;
        Ok(())
    }
}

/// The samples of a batch of scenarios (validated, one per anchor step), featurised in
/// parallel; skips and repairs are counted on `acc`.
pub(crate) fn featurise(
    scenarios: &[Scenario],
    features: &FeatureConfig,
    acc: &mut EvalAccumulator,
) -> Vec<Sample> {
    let built: Vec<_> = scenarios.par_iter().map(|s| scenario_samples(s, features)).collect();
    let mut samples = Vec::with_capacity(built.len());
    for (s, b) in scenarios.iter().zip(built) {
        match b {
            Ok(r) => {
                for (reason, n) in r.repairs.iter() {
                    acc.repair(reason, n);
                }
                for (_, sample) in r.samples {
                    match sample {
                        Ok(x) => samples.push(x),
                        Err(e) => acc.skip(e.reason(), 1),
                    }
                }
            }
            // A skip of the whole scenario counts at each of its anchors.
            Err(e) => acc.skip(e.reason(), anchor_steps(s, features).len() as u64),
        }
    }
    samples
}

/// Cached samples `indices` of `reader`; records that cannot be read are counted on `acc`.
pub(crate) fn read_cached(
    reader: &CacheReader,
    indices: &[usize],
    acc: &mut EvalAccumulator,
) -> Vec<Sample> {
    let mut samples = Vec::with_capacity(indices.len());
    for &i in indices {
        match reader.get(i) {
            Ok(s) => samples.push(s),
            Err(CacheError::BadRecord { .. }) => acc.skip("bad_record", 1),
            Err(_) => acc.skip("corrupt_record", 1),
        }
    }
    samples
}

/// What [`refine_and_score`] did with one batch.
pub(crate) struct ScoredBatch {
    /// Each refined scene: (its sample's index in the batch, its collisions).
    pub scenes: Vec<(usize, SceneCollisions)>,
    /// Stage 2 ran on the device.
    pub on_device: bool,
    /// Seconds spent on the metrics (after stage 2).
    pub metrics_s: f64,
}

/// Stage 2 on a batch's stage-1 output, then every scene into `acc` (scenes stage 2 cannot
/// take are counted as skips).
pub(crate) fn refine_and_score(
    samples: &[Sample],
    out: &Stage1Output,
    cfg: &EvalConfig,
    refiner: &Refiner,
    acc: &mut EvalAccumulator,
) -> Result<ScoredBatch, EvalError> {
    let Stage2Run { scenes, skips, refined, on_device } = run_stage2(samples, out, cfg, refiner)?;
    let t_metrics = Instant::now();
    for (_, reason) in &skips {
        acc.skip(reason, 1);
    }
    let mut scored = Vec::with_capacity(scenes.len());
    if let Some(r) = &refined {
        // Scenes in parallel, each into its own accumulator; integer sums make the merge
        // order irrelevant.
        let parts: Vec<Result<(EvalAccumulator, SceneCollisions), EvalError>> = scenes
            .par_iter()
            .zip(&r.plans)
            .map(|(scene, plan)| {
                let mut a = EvalAccumulator::new(cfg);
                let c = a.add_scene(&samples[scene.sample], out, scene.sample, plan, cfg)?;
                Ok((a, c))
            })
            .collect();
        for (scene, part) in scenes.iter().zip(parts) {
            let (a, c) = part?;
            acc.merge(&a);
            scored.push((scene.sample, c));
        }
    }
    Ok(ScoredBatch { scenes: scored, on_device, metrics_s: t_metrics.elapsed().as_secs_f64() })
}

/// Skips and repairs recorded by `opgp preprocess` (`*.opgc.failures.json`), counted by
/// reason. An unreadable failures file is an error: its counts would be lost.
pub(crate) fn preprocess_failures(path: &Path) -> Result<(Counts, Counts), EvalError> {
    let (mut skipped, mut repaired) = (Counts::new(), Counts::new());
    for f in shard_files(path)? {
        let Some(file) = FailuresFile::read(&failures_path(&f))? else { continue };
        for x in file.skipped {
            *skipped.entry(x.reason).or_default() += 1;
        }
        for x in file.repaired {
            *repaired.entry(x.reason).or_default() += x.count;
        }
    }
    Ok((skipped, repaired))
}

/// Counts by reason.
pub(crate) type Counts = BTreeMap<String, u64>;
