//! [`Partial`]: one shard's result file (`OUT/part-IIIII-of-NNNNN.json`), written atomically,
//! and [`merge_partials`], which adds shards into the numbers of one unsharded run.

use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::closed_loop::ClosedLoopPart;
use super::{EvalAccumulator, EvalConfig, EvalError, ShardSpec};
use crate::gpu::TransferBytes;
use crate::refine::RefinerConfig;

/// Version of the partial-result file format.
pub const PARTIAL_FORMAT: u32 = 4;

/// Wall-clock seconds by stage (summed over batches; merged parts add up).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// The whole run (summed over resumed runs; files from before this field read as 0).
    #[serde(default)]
    pub total_s: f64,
    /// Reading and featurising (or decoding cached samples).
    pub features_s: f64,
    /// Stage 1.
    pub stage1_s: f64,
    /// Stage 2 (building the refine batch and refining).
    pub stage2_s: f64,
    /// Metrics.
    pub metrics_s: f64,
    /// Samples through stage 1.
    pub stage1_samples: u64,
    /// Problems through stage 2.
    pub stage2_problems: u64,
}

impl Timings {
    /// Adds another part's timings.
    pub fn merge(&mut self, o: &Self) {
        self.total_s += o.total_s;
        self.features_s += o.features_s;
        self.stage1_s += o.stage1_s;
        self.stage2_s += o.stage2_s;
        self.metrics_s += o.metrics_s;
        self.stage1_samples += o.stage1_samples;
        self.stage2_problems += o.stage2_problems;
    }
}

/// Bytes moved between host and device on a GPU run, counted where buffers are written and
/// read (`gpu::TransferCounter`), summed over the open-loop batches; merged parts add up.
/// Per-batch constants (uniforms, the solver's constant bands) make the totals depend a little
/// on how scenes are batched.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Transfers {
    /// Stage 1: the network's inputs handed to burn and the outputs read back (the
    /// probabilities for Table II, plans and scores; the flow only where the host path of
    /// stage 2 needed it).
    pub stage1: TransferBytes,
    /// Stage 2: what the refiner wrote (problems, reference-line samples, targets, uniforms;
    /// on the host path the u8 occupancy too) and read back (positions, summaries,
    /// timestamps).
    pub stage2: TransferBytes,
    /// Batches whose stage-2 occupancy was made on the device from the network's buffers.
    pub stage2_device_batches: u64,
    /// Batches whose stage-2 occupancy was made on the host and uploaded.
    pub stage2_host_batches: u64,
}

impl Transfers {
    /// Adds another part's counts.
    pub fn merge(&mut self, o: &Self) {
        self.stage1.add(o.stage1);
        self.stage2.add(o.stage2);
        self.stage2_device_batches += o.stage2_device_batches;
        self.stage2_host_batches += o.stage2_host_batches;
    }
}

/// A shard's partial result, as written to `OUT/part-IIIII-of-NNNNN.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Partial {
    /// [`PARTIAL_FORMAT`].
    pub format: u32,
    /// Which shard.
    pub shard: ShardSpec,
    /// The whole shard has been evaluated.
    pub complete: bool,
    /// Stream items of this shard already counted.
    pub items_done: u64,
    /// Corrupt records of the whole stream already seen (their counting is shared out).
    pub stream_errors_seen: u64,
    /// Stage 1's name.
    pub stage1: String,
    /// Device label.
    pub device: String,
    /// Input file names.
    pub inputs: Vec<String>,
    /// Feature config hash (hex).
    pub features_hash: String,
    /// The protocol.
    pub eval_config: EvalConfig,
    /// The refiner's config.
    pub refiner_config: RefinerConfig,
    /// Timings (not part of the report).
    pub timings: Timings,
    /// Host ↔ device bytes (GPU runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfers: Option<Transfers>,
    /// The sums.
    pub accumulator: EvalAccumulator,
    /// The closed-loop section (`--closed-loop` runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<ClosedLoopPart>,
}

impl Partial {
    /// Whether `other` was made with the same settings (all but shard, progress, timings).
    pub fn same_settings(&self, o: &Self) -> bool {
        self.format == o.format
            && self.stage1 == o.stage1
            && self.inputs == o.inputs
            && self.features_hash == o.features_hash
            && self.eval_config == o.eval_config
            && self.refiner_config == o.refiner_config
            && self.closed_loop.as_ref().map(|c| &c.config)
                == o.closed_loop.as_ref().map(|c| &c.config)
    }

    /// Reads a partial file.
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        let text = fs::read(path)
            .map_err(|source| EvalError::PartialIo { path: path.to_path_buf(), source })?;
        let p: Self = serde_json::from_slice(&text)
            .map_err(|source| EvalError::PartialJson { path: path.to_path_buf(), source })?;
        if p.format != PARTIAL_FORMAT {
            return Err(EvalError::Partial {
                path: path.to_path_buf(),
                reason: format!(
                    "format {}, this build reads {PARTIAL_FORMAT}: made by another opgp version, evaluate again (`opgp eval --fresh` replaces it)",
                    p.format
                ),
            });
        }
        Ok(p)
    }

    /// Writes atomically: `path.tmp`, sync, rename.
    pub fn write(&self, path: &Path) -> Result<(), EvalError> {
        let bytes = serde_json::to_vec(self)
            .map_err(|source| EvalError::PartialJson { path: path.to_path_buf(), source })?;
        crate::atomic_file::write(path, &bytes)
            .map_err(|source| EvalError::PartialIo { path: path.to_path_buf(), source })
    }
}

/// Merges complete or partial shard results (any order): the accumulator equals one run over
/// the union. Errors when parts disagree on settings or repeat a shard. Returns the merged
/// partial (shard = 0/N, `complete` only when all N shards are present and complete) and the
/// missing shard indices. GPU transfers are summed when every part has them (else `None`).
pub fn merge_partials(parts: &[Partial]) -> Result<(Partial, Vec<usize>), EvalError> {
    let first = parts.first().ok_or_else(|| EvalError::Merge("no partial results given".into()))?;
    let n = first.shard.count;
    let mut seen = vec![false; n];
    let mut merged = first.clone();
    merged.accumulator = EvalAccumulator::new(&first.eval_config);
    merged.closed_loop = first.closed_loop.as_ref().map(|c| ClosedLoopPart::new(&c.config));
    merged.timings = Timings::default();
    merged.items_done = 0;
    let mut devices: Vec<String> = Vec::new();
    let mut complete = true;
    for p in parts {
        if !p.same_settings(first) {
            return Err(EvalError::Merge(format!(
                "shard {}/{} was made with other settings (model, data or configs) than shard {}/{}",
                p.shard.index, p.shard.count, first.shard.index, n
            )));
        }
        if p.shard.count != n {
            return Err(EvalError::Merge(format!(
                "shard counts differ: {} and {n}",
                p.shard.count
            )));
        }
        if std::mem::replace(&mut seen[p.shard.index], true) {
            return Err(EvalError::Merge(format!("shard {}/{n} given twice", p.shard.index)));
        }
        merged.accumulator.merge(&p.accumulator);
        if let (Some(m), Some(c)) = (&mut merged.closed_loop, &p.closed_loop) {
            m.merge(c);
        }
        merged.timings.merge(&p.timings);
        merged.items_done += p.items_done;
        complete &= p.complete;
        if !devices.contains(&p.device) {
            devices.push(p.device.clone());
        }
    }
    // Per-scene figures need every part's bytes: with a CPU part among them there are none.
    merged.transfers = parts.iter().try_fold(Transfers::default(), |mut sum, p| {
        sum.merge(p.transfers.as_ref()?);
        Some(sum)
    });
    devices.sort();
    merged.device = devices.join(" + ");
    let missing: Vec<usize> = (0..n).filter(|&i| !seen[i]).collect();
    merged.complete = complete && missing.is_empty();
    merged.shard = ShardSpec { index: 0, count: n };
    Ok((merged, missing))
}
