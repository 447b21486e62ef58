//! Building cache shards from TFRecord files: one shard per input file, resumable.
//!
//! Beside each shard, `<shard>.failures.json` ([`FailuresFile`]) lists the anchors that were
//! skipped (with their reason) and the repairs validation made, per scenario. It is written
//! atomically before the shard is renamed into place, so a complete shard always has its
//! complete failures file (none when nothing was skipped or repaired).
//!
//! Beside it too, `<shard>.source.json` ([`ShardSource`]) records the input it was built from
//! (file name, length and CRC-32C of the whole file), written once the shard is in place (and
//! removed before a rebuild starts), so only a finished shard has one. A rerun keeps a finished
//! shard only when its input is still that file, which costs one read of each input (about a
//! second per GB, against minutes of featurising): one regenerated under the same name (a new
//! `opgp synth` into the same folder) is refused instead of silently kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{CacheError, ShardWriter, shard_header};
use crate::features::{FeatureConfig, anchor_steps, scenario_samples};
use crate::womd::tfrecord::{ReaderOptions, RecordReader};

/// A scenario (anchor) that could not be turned into a sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

/// Repairs validation made to one scenario, for one reason.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RepairRecord {
    /// Scenario id.
    pub scenario_id: String,
    /// Stable reason label (`Repair::reason`).
    pub reason: String,
    /// How many items (agents, points, states, limits) were repaired.
    pub count: u64,
}

/// The contents of `<shard>.failures.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FailuresFile {
    /// Anchors not turned into samples.
    pub skipped: Vec<Failure>,
    /// Repairs, per scenario and reason.
    pub repaired: Vec<RepairRecord>,
}

impl FailuresFile {
    /// Reads one; `None` when absent. An older build wrote a bare list of failures: read too.
    pub fn read(path: &Path) -> Result<Option<Self>, CacheError> {
        let Some(bytes) = read_if_present(path)? else { return Ok(None) };
        let corrupt = |e: serde_json::Error| CacheError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("not a failures file: {e}"),
        };
        match serde_json::from_slice::<Self>(&bytes) {
            Ok(f) => Ok(Some(f)),
            Err(e) => serde_json::from_slice::<Vec<Failure>>(&bytes)
                .map(|skipped| Some(Self { skipped, repaired: Vec::new() }))
                .map_err(|_| corrupt(e)),
        }
    }
}

/// The input a shard was built from: the contents of `<shard>.source.json`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSource {
    /// The input's file name (not its folder: moving the inputs does not invalidate the cache).
    pub file_name: String,
    /// The input's length, bytes.
    pub bytes: u64,
    /// CRC-32C (Castagnoli, TFRecord's checksum) of the whole input file.
    pub crc32c: u32,
}

impl ShardSource {
    /// Fingerprints `input` (one streaming read of the whole file).
    pub fn of(input: &Path) -> Result<Self, CacheError> {
        use std::io::Read;
        let err = |source| CacheError::Io { path: input.to_path_buf(), source };
        let mut file = std::fs::File::open(input).map_err(err)?;
        let mut buf = vec![0u8; 1 << 20];
        let (mut bytes, mut crc) = (0u64, 0u32);
        loop {
            let n = file.read(&mut buf).map_err(err)?;
            if n == 0 {
                break;
            }
            crc = crc32c::crc32c_append(crc, &buf[..n]);
            bytes += n as u64;
        }
        let file_name =
            input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(Self { file_name, bytes, crc32c: crc })
    }

    /// Reads `<shard>.source.json`; `None` when absent (a shard built before it existed).
    pub fn read(path: &Path) -> Result<Option<Self>, CacheError> {
        let Some(bytes) = read_if_present(path)? else { return Ok(None) };
        serde_json::from_slice(&bytes).map(Some).map_err(|e| CacheError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("not a shard source file: {e}"),
        })
    }
}

/// The bytes of `path`, `None` when it does not exist.
fn read_if_present(path: &Path) -> Result<Option<Vec<u8>>, CacheError> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(CacheError::Io { path: path.to_path_buf(), source }),
    }
}

/// Writes `value` as pretty JSON to `path` atomically; `what` names it in an encoding error.
fn write_json(path: &Path, value: &impl Serialize, what: &str) -> Result<(), CacheError> {
    let json = serde_json::to_vec_pretty(value).map_err(|e| CacheError::Corrupt {
        path: path.to_path_buf(),
        reason: format!("encoding {what}: {e}"),
    })?;
    crate::atomic_file::write(path, &json)
        .map_err(|source| CacheError::Io { path: path.to_path_buf(), source })
}

/// `<shard>.source.json` beside `shard`.
pub fn source_path(shard: &Path) -> PathBuf {
    let mut p = shard.as_os_str().to_owned();
    p.push(".source.json");
    PathBuf::from(p)
}

/// `<shard>.failures.json` beside `shard`.
pub fn failures_path(shard: &Path) -> PathBuf {
    let mut p = shard.as_os_str().to_owned();
    p.push(".failures.json");
    PathBuf::from(p)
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
    /// Repairs made by validation, per scenario and reason.
    pub repairs: Vec<RepairRecord>,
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

    /// Repairs counted by reason.
    pub fn repair_counts(&self) -> BTreeMap<String, u64> {
        let mut m = BTreeMap::new();
        for r in &self.repairs {
            *m.entry(r.reason.clone()).or_default() += r.count;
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

/// The shard path of every input inside `out` ([`shard_path`]), in input order; an error when
/// two inputs share a file name (say `synth-00000-of-00002.tfrecord` of two `opgp synth`
/// runs), which would otherwise leave the second one out of the cache as "already done".
pub fn shard_paths(out: &Path, inputs: &[PathBuf]) -> Result<Vec<PathBuf>, CacheError> {
    let mut seen: BTreeMap<PathBuf, &PathBuf> = BTreeMap::new();
    let mut paths = Vec::with_capacity(inputs.len());
    for input in inputs {
        let shard = shard_path(out, input);
        if let Some(first) = seen.insert(shard.clone(), input) {
            return Err(CacheError::ShardNameClash {
                first: first.clone(),
                second: input.clone(),
                shard,
            });
        }
        paths.push(shard);
    }
    Ok(paths)
}

/// Builds (or keeps) the shard of `input` at `dest`. An existing complete shard with the same
/// config and the same input ([`ShardSource`]) is kept (resume); one with another config or
/// built from another file of that name is refused; a damaged one, or one without its source
/// file (built before there were any, or a rebuild that died before writing it), is rebuilt.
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
    let spath = source_path(dest);
    if dest.exists() {
        match shard_header(dest) {
            Ok((h, n)) if h == hash => {
                // Only a finished shard has a source file (written after its rename), so one
                // without it is rebuilt; one with it is kept only for the same input.
                if let Some(built) = ShardSource::read(&spath)? {
                    let now = ShardSource::of(input)?;
                    if built != now {
                        return Err(CacheError::SourceChanged {
                            shard: dest.to_path_buf(),
                            input: input.to_path_buf(),
                            built: Box::new(built),
                            now: Box::new(now),
                        });
                    }
                    return Ok(ShardReport {
                        resumed: true,
                        samples: n as usize,
                        ..Default::default()
                    });
                }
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
    // Rebuilding: a stale source file must not vouch for the old shard if this run dies
    // before the new one is renamed into place.
    remove_if_present(&spath)?;
    let source = ShardSource::of(input)?;
    let mut reader = RecordReader::open(input, options)?;
    let mut writer = ShardWriter::create(dest, cfg)?;
    let mut report = ShardReport::default();
    loop {
        // Between batches: dropping the writer removes its temp file, finished shards stay.
        crate::interrupt::check()?;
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
        let results: Vec<_> = batch.par_iter().map(|s| scenario_samples(s, cfg)).collect();
        report.scenarios += batch.len();
        for (s, r) in batch.iter().zip(results) {
            let scenario_id = s.scenario_id().to_string();
            let samples = match r {
                Ok(r) => {
                    report.repairs.extend(r.repairs.iter().map(|(reason, count)| RepairRecord {
                        scenario_id: scenario_id.clone(),
                        reason: reason.to_string(),
                        count,
                    }));
                    r.samples
                }
                // A skip of the whole scenario counts at each of its anchors.
                Err(e) => anchor_steps(s, cfg).into_iter().map(|a| (a, Err(e.clone()))).collect(),
            };
            for (anchor_step, r) in samples {
                match r {
                    Ok(sample) => writer.push(&sample)?,
                    Err(e) => report.failures.push(Failure {
                        scenario_id: scenario_id.clone(),
                        anchor_step,
                        reason: e.reason().to_string(),
                        error: e.to_string(),
                    }),
                }
            }
        }
        progress(report.scenarios);
    }
    report.corrupt_records = reader.skipped().len();
    report.samples = writer.len();
    // The failures file before the shard, the source file after it: a complete shard has its
    // failures file, and a shard with a source file is complete.
    let fpath = failures_path(dest);
    if report.failures.is_empty() && report.repairs.is_empty() {
        remove_if_present(&fpath)?;
    } else {
        let file =
            FailuresFile { skipped: report.failures.clone(), repaired: report.repairs.clone() };
        write_json(&fpath, &file, "the failures")?;
    }
    report.bytes = writer.finish()?;
    write_json(&spath, &source, "the shard source")?;
    Ok(report)
}

fn remove_if_present(path: &Path) -> Result<(), CacheError> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(CacheError::Io { path: path.to_path_buf(), source }),
    }
}
