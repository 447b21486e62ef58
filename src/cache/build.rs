//! Building cache shards from TFRecord files: one shard per input file, resumable.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use super::{CacheError, ShardWriter, shard_header};
use crate::features::{FeatureConfig, anchor_steps, build_sample};
use crate::womd::tfrecord::{ReaderOptions, RecordReader};

/// A scenario (anchor) that could not be turned into a sample.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Failure {
    /// Scenario id.
    pub scenario_id: String,
    /// Anchor step.
    pub anchor_step: usize,
    /// Stable reason label (`FeatureError::reason`).
    pub reason: String,
    /// The full message.
    pub error: String,
}

/// What building one shard did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ShardReport {
    /// The shard already existed with this config and was kept.
    pub resumed: bool,
    /// Scenarios read.
    pub scenarios: usize,
    /// Samples in the shard.
    pub samples: usize,
    /// Shard size, bytes (0 when resumed).
    pub bytes: u64,
    /// Failed anchors.
    pub failures: Vec<Failure>,
    /// Corrupt records skipped (with `skip_corrupt`).
    pub corrupt_records: usize,
}

impl ShardReport {
    /// Failures counted by reason.
    pub fn failure_counts(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for f in &self.failures {
            *m.entry(f.reason.clone()).or_default() += 1;
        }
        if self.corrupt_records > 0 {
            m.insert("corrupt_record".into(), self.corrupt_records);
        }
        m
    }
}

/// The shard path of an input file inside `out`: `<file name>.opgc`.
pub fn shard_path(out: &Path, input: &Path) -> PathBuf {
    let name = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "input".into());
    out.join(format!("{name}.{}", super::EXTENSION))
}

/// Builds (or keeps) the shard of `input` at `dest`. An existing complete shard with the same
/// config is kept (resume); one with another config is refused; a damaged one is rebuilt.
/// Scenarios are decoded in order and featurised in parallel batches on the current rayon
/// pool; `progress` is called with the scenarios done so far.
pub fn build_shard(
    input: &Path,
    dest: &Path,
    cfg: &FeatureConfig,
    options: ReaderOptions,
    mut progress: impl FnMut(usize),
) -> Result<ShardReport, CacheError> {
    let hash = cfg.hash();
    if dest.exists() {
        match shard_header(dest) {
            Ok((h, n)) if h == hash => {
                return Ok(ShardReport {
                    resumed: true,
                    samples: n as usize,
                    ..Default::default()
                });
            }
            Ok((h, _)) => {
                return Err(CacheError::ConfigMismatch {
                    path: dest.to_path_buf(),
                    found: h,
                    expected: hash,
                });
            }
            Err(_) => {} // damaged or old: rebuilt below
        }
    }
    let mut reader = RecordReader::open(input, options)?;
    let mut writer = ShardWriter::create(dest, cfg)?;
    let mut report = ShardReport::default();
    loop {
        let mut batch = Vec::new();
        while batch.len() < 64 {
            match reader.next_scenario() {
                Some(r) => batch.push(r?.1),
                None => break,
            }
        }
        if batch.is_empty() {
            break;
        }
        let results: Vec<_> = batch
            .par_iter()
            .map(|s| {
                anchor_steps(s, cfg)
                    .into_iter()
                    .map(|a| (s.scenario_id().to_string(), a, build_sample(s, cfg, a)))
                    .collect::<Vec<_>>()
            })
            .collect();
        report.scenarios += batch.len();
        for (scenario_id, anchor_step, r) in results.into_iter().flatten() {
            match r {
                Ok(sample) => writer.push(&sample)?,
                Err(e) => report.failures.push(Failure {
                    scenario_id,
                    anchor_step,
                    reason: e.reason().to_string(),
                    error: e.to_string(),
                }),
            }
        }
        progress(report.scenarios);
    }
    report.corrupt_records = reader.skipped().len();
    report.samples = writer.len();
    report.bytes = writer.finish()?;
    Ok(report)
}
