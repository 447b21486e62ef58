//! Sample cache: compact shards of [`Sample`]s on disk, read back with mmap.
//!
//! A shard file (`*.opgc`) is
//! `header | config JSON | record 0 | record 1 | … | index`, little-endian:
//! - header (48 bytes): magic `OPGPCACH`, format version u32, reserved u32, config hash u64
//!   ([`FeatureConfig::hash`]), sample count u64, index offset u64, config JSON length u64;
//! - the [`FeatureConfig`] as JSON, so a cache describes itself;
//! - records: one encoded sample each (bit-packed grids with zero-byte elision, sparse i8
//!   flow, f32 vectors; see `codec`);
//! - index: per sample (offset u64, length u64, crc32c u32, reserved u32).
//!
//! Writes are atomic: a shard is written to `NAME.tmp` and renamed when complete, so an
//! interrupted run leaves no half shard and a rerun redoes only missing shards. A shard or a
//! cache folder built with another config is refused with a message naming both hashes.
//! [`build_shard`] turns one TFRecord file into one shard (what `opgp preprocess` runs).

use std::fs::{self, File};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use thiserror::Error;

use crate::features::{FeatureConfig, Sample};

pub mod build;
mod codec;
pub use build::{
    Failure, FailuresFile, RepairRecord, ShardReport, ShardSource, build_shard, failures_path,
    shard_path, shard_paths, source_path,
};
pub use codec::{decode_sample, decode_scenario_id, encode_sample};

/// File magic.
pub const MAGIC: &[u8; 8] = b"OPGPCACH";
/// Format version; bump on any layout or meaning change. 2: samples carry the other agents'
/// future boxes, and the red-light station follows the signals of the route's own lanes.
pub const VERSION: u32 = 2;
/// Shard file extension.
pub const EXTENSION: &str = "opgc";
const HEADER: usize = 48;
const INDEX_ENTRY: usize = 24;

/// Cache errors.
#[derive(Debug, Error)]
pub enum CacheError {
    /// Ctrl-C or SIGTERM: the shard in progress was dropped (its temp file removed); the
    /// finished shards stay and a rerun resumes after them.
    #[error(transparent)]
    Interrupted(#[from] crate::interrupt::Interrupted),
    /// File-system error.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not a cache shard, or a damaged one.
    #[error("{path}: not a valid opgp cache shard: {reason}")]
    Corrupt {
        /// File.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Built with another format version.
    #[error(
        "{path}: cache format version {found}, this build reads version {expected}; rebuild the cache with `opgp preprocess`"
    )]
    Version {
        /// File.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Version of this build.
        expected: u32,
    },
    /// Built with another feature config.
    #[error(
        "{path}: cache was built with feature config hash {found:016x}, this run uses {expected:016x}; use the config it was built with, or rebuild into another --out folder"
    )]
    ConfigMismatch {
        /// File.
        path: PathBuf,
        /// Hash in the file.
        found: u64,
        /// Hash of the requested config.
        expected: u64,
    },
    /// Two input files would write the same shard (`<file name>.opgc`): the second would be
    /// taken for a finished shard of the first and silently skipped.
    #[error(
        "{first} and {second} would both be cached as {shard}; give them distinct file names (e.g. symbolic links named per folder) or preprocess them into separate caches"
    )]
    ShardNameClash {
        /// The earlier input.
        first: PathBuf,
        /// The later input with the same file name.
        second: PathBuf,
        /// The shard both map to.
        shard: PathBuf,
    },
    /// A finished shard whose input file has changed since (same name, other contents): keeping
    /// it would train or evaluate on the old scenes.
    #[error(
        "{shard} was built from another {input} ({} bytes, CRC-32C {:08x}; now {} bytes, {:08x}); delete the shard (and its .source.json) to rebuild it, or preprocess into a new folder",
        built.bytes, built.crc32c, now.bytes, now.crc32c
    )]
    SourceChanged {
        /// The shard.
        shard: PathBuf,
        /// The input it maps to.
        input: PathBuf,
        /// What the shard was built from.
        built: Box<ShardSource>,
        /// What the input is now.
        now: Box<ShardSource>,
    },
    /// The input TFRecord could not be read.
    #[error(transparent)]
    Input(#[from] crate::womd::tfrecord::TfRecordError),
    /// A record whose CRC is right but whose contents do not fit the config: wrong shapes or
    /// lengths, or a non-finite vector value ([`Sample::check_shapes`]).
    #[error("{path}: record {record}: {reason}")]
    BadRecord {
        /// File.
        path: PathBuf,
        /// Record index in the shard.
        record: usize,
        /// What does not fit.
        reason: String,
    },
    /// Index beyond the cache.
    #[error("sample {index} requested, the cache holds {len}")]
    OutOfRange {
        /// Requested index.
        index: usize,
        /// Samples in the cache.
        len: usize,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io { path: path.to_path_buf(), source }
}

/// Writes one shard atomically (temp file + rename on [`ShardWriter::finish`]).
pub struct ShardWriter {
    path: PathBuf,
    tmp: PathBuf,
    /// Removes `tmp` if the writer is dropped unfinished (an error, an interrupt).
    guard: crate::atomic_file::TempFile,
    out: BufWriter<File>,
    index: Vec<(u64, u64, u32)>,
    pos: u64,
    hash: u64,
    json_len: u64,
}

impl ShardWriter {
    /// Starts `path` (written to `path.tmp` until finished).
    pub fn create(path: &Path, cfg: &FeatureConfig) -> Result<Self, CacheError> {
        let tmp = crate::atomic_file::temp_path(path);
        let guard = crate::atomic_file::TempFile::new(tmp.clone());
        let file = File::create(&tmp).map_err(io(&tmp))?;
        let mut out = BufWriter::new(file);
        let json = serde_json::to_vec(cfg).unwrap_or_default();
        out.write_all(&[0u8; HEADER]).map_err(io(&tmp))?;
        out.write_all(&json).map_err(io(&tmp))?;
        let pos = (HEADER + json.len()) as u64;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            guard,
            out,
            index: Vec::new(),
            pos,
            hash: cfg.hash(),
            json_len: json.len() as u64,
        })
    }

    /// Appends one sample.
    pub fn push(&mut self, sample: &Sample) -> Result<(), CacheError> {
        let bytes = encode_sample(sample);
        self.out.write_all(&bytes).map_err(io(&self.tmp))?;
        self.index.push((self.pos, bytes.len() as u64, crc32c::crc32c(&bytes)));
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Samples written so far.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// True when nothing was written.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Writes index and header, syncs, renames into place; returns the shard size in bytes.
    pub fn finish(mut self) -> Result<u64, CacheError> {
        let index_offset = self.pos;
        for (o, l, c) in &self.index {
            let mut e = [0u8; INDEX_ENTRY];
            e[..8].copy_from_slice(&o.to_le_bytes());
            e[8..16].copy_from_slice(&l.to_le_bytes());
            e[16..20].copy_from_slice(&c.to_le_bytes());
            self.out.write_all(&e).map_err(io(&self.tmp))?;
        }
        let mut h = [0u8; HEADER];
        h[..8].copy_from_slice(MAGIC);
        h[8..12].copy_from_slice(&VERSION.to_le_bytes());
        h[16..24].copy_from_slice(&self.hash.to_le_bytes());
        h[24..32].copy_from_slice(&(self.index.len() as u64).to_le_bytes());
        h[32..40].copy_from_slice(&index_offset.to_le_bytes());
        h[40..48].copy_from_slice(&self.json_len.to_le_bytes());
        self.out.seek(SeekFrom::Start(0)).map_err(io(&self.tmp))?;
        self.out.write_all(&h).map_err(io(&self.tmp))?;
        let file = self
            .out
            .into_inner()
            .map_err(|e| CacheError::Io { path: self.tmp.clone(), source: e.into_error() })?;
        file.sync_all().map_err(io(&self.tmp))?;
        drop(file);
        self.guard.persist(&self.path).map_err(io(&self.path))?;
        Ok(index_offset + (self.index.len() * INDEX_ENTRY) as u64)
    }
}

/// One mapped shard.
struct Shard {
    path: PathBuf,
    map: Mmap,
    index: Vec<(u64, u64, u32)>,
}

fn u64_at(b: &[u8], o: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[o..o + 8]);
    u64::from_le_bytes(a)
}

/// Reads a shard header: (config hash, samples). Errors on a bad magic or version.
pub fn shard_header(path: &Path) -> Result<(u64, u64), CacheError> {
    use std::io::Read;
    let mut b = [0u8; HEADER];
    let mut f = File::open(path).map_err(io(path))?;
    f.read_exact(&mut b).map_err(|_| CacheError::Corrupt {
        path: path.to_path_buf(),
        reason: "shorter than the header".into(),
    })?;
    parse_header(path, &b).map(|(h, n, _, _)| (h, n))
}

fn parse_header(path: &Path, b: &[u8]) -> Result<(u64, u64, u64, u64), CacheError> {
    let bad = |r: &str| CacheError::Corrupt { path: path.to_path_buf(), reason: r.to_string() };
    if b.len() < HEADER || &b[..8] != MAGIC {
        return Err(bad("bad magic (or file shorter than the header)"));
    }
    let version = u32::from_le_bytes([b[8], b[9], b[10], b[11]]);
    if version != VERSION {
        return Err(CacheError::Version {
            path: path.to_path_buf(),
            found: version,
            expected: VERSION,
        });
    }
    Ok((u64_at(b, 16), u64_at(b, 24), u64_at(b, 32), u64_at(b, 40)))
}

impl Shard {
    fn open(path: &Path, expected_hash: u64) -> Result<Self, CacheError> {
        let file = File::open(path).map_err(io(path))?;
        // SAFETY: shards are written once (temp + rename) and never modified in place; a
        // concurrent truncation by another process would be a misuse of the cache folder.
        let map = unsafe { Mmap::map(&file) }.map_err(io(path))?;
        let (hash, n, index_offset, _) = parse_header(path, &map)?;
        if hash != expected_hash {
            return Err(CacheError::ConfigMismatch {
                path: path.to_path_buf(),
                found: hash,
                expected: expected_hash,
            });
        }
        let bad = |r: &str| CacheError::Corrupt { path: path.to_path_buf(), reason: r.to_string() };
        let start = usize::try_from(index_offset).map_err(|_| bad("index offset"))?;
        let n = usize::try_from(n).map_err(|_| bad("sample count"))?;
        let end = n
            .checked_mul(INDEX_ENTRY)
            .and_then(|l| l.checked_add(start))
            .ok_or_else(|| bad("index size"))?;
        if end > map.len() {
            return Err(bad("index runs past the end of the file (truncated?)"));
        }
        let mut index = Vec::with_capacity(n);
        for i in 0..n {
            let o = start + i * INDEX_ENTRY;
            let (off, len) = (u64_at(&map, o), u64_at(&map, o + 8));
            let crc = u32::from_le_bytes([map[o + 16], map[o + 17], map[o + 18], map[o + 19]]);
            if off.checked_add(len).is_none_or(|e| e > index_offset) {
                return Err(bad("record outside the data area"));
            }
            index.push((off, len, crc));
        }
        Ok(Self { path: path.to_path_buf(), map, index })
    }
}

/// Random access to the samples of a cache folder (or one shard file), memory-mapped.
pub struct CacheReader {
    shards: Vec<Shard>,
    /// The config every record is checked against on read.
    cfg: FeatureConfig,
    /// (shard, record) of each global index.
    order: Vec<(usize, usize)>,
}

/// Shard files of a folder, sorted; a file path is taken as is.
pub fn shard_files(path: &Path) -> Result<Vec<PathBuf>, CacheError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = fs::read_dir(path)
        .map_err(io(path))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == EXTENSION))
        .collect();
    v.sort();
    Ok(v)
}

impl CacheReader {
    /// Opens every shard under `path`, refusing any built with a config other than `cfg`.
    pub fn open(path: &Path, cfg: &FeatureConfig) -> Result<Self, CacheError> {
        let hash = cfg.hash();
        let mut shards = Vec::new();
        let mut order = Vec::new();
        for (si, p) in shard_files(path)?.iter().enumerate() {
            let s = Shard::open(p, hash)?;
            order.extend((0..s.index.len()).map(|r| (si, r)));
            shards.push(s);
        }
        Ok(Self { shards, order, cfg: cfg.clone() })
    }

    /// Samples in the cache.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// True when the cache holds no sample.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// The mapped bytes of sample `index`, its shard and record number.
    fn record(&self, index: usize) -> Result<(&[u8], &Shard, usize), CacheError> {
        let &(si, r) =
            self.order.get(index).ok_or(CacheError::OutOfRange { index, len: self.order.len() })?;
        let s = &self.shards[si];
        let (off, len, _) = s.index[r];
        Ok((&s.map[off as usize..(off + len) as usize], s, r))
    }

    /// Decodes sample `index`: CRC-checked, then its shapes and lengths checked against the
    /// config ([`Sample::check_shapes`]), so every sample returned fits the batching code.
    pub fn get(&self, index: usize) -> Result<Sample, CacheError> {
        let (bytes, s, r) = self.record(index)?;
        let bad = |reason: String| CacheError::Corrupt { path: s.path.clone(), reason };
        if crc32c::crc32c(bytes) != s.index[r].2 {
            return Err(bad(format!("record {r}: CRC mismatch")));
        }
        let sample = decode_sample(bytes).map_err(|e| bad(format!("record {r}: {e}")))?;
        sample.check_shapes(&self.cfg).map_err(|reason| CacheError::BadRecord {
            path: s.path.clone(),
            record: r,
            reason,
        })?;
        Ok(sample)
    }

    /// The scenario id of sample `index`, read from the head of its record without decoding
    /// (or CRC-checking) the rest: what the training split needs for every sample up front.
    pub fn scenario_id(&self, index: usize) -> Result<String, CacheError> {
        let (bytes, s, r) = self.record(index)?;
        decode_scenario_id(bytes).map_err(|e| CacheError::Corrupt {
            path: s.path.clone(),
            reason: format!("record {r}: {e}"),
        })
    }
}

/// Name of the file beside a cache's shards recording the feature config it was built with.
pub const MANIFEST: &str = "features.json";

/// The feature config a cache folder was built with (its [`MANIFEST`]), or `None` where the
/// folder has none (a cache made by an older build; callers fall back to a preset).
pub fn folder_config(dir: &Path) -> Result<Option<FeatureConfig>, CacheError> {
    let path = dir.join(MANIFEST);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(CacheError::Io { path, source }),
    };
    let corrupt = |reason: String| CacheError::Corrupt { path: path.clone(), reason };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| corrupt(e.to_string()))?;
    serde_json::from_value(v["config"].clone())
        .map(Some)
        .map_err(|e| corrupt(format!("its feature config: {e}")))
}
