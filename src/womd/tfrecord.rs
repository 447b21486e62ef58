//! Streaming TFRecord reader and writer.
//!
//! A TFRecord file is a sequence of records, each
//! `u64 length (LE) | u32 masked CRC-32C of those 8 bytes | payload | u32 masked CRC-32C of payload`
//! with `mask(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 (mod 2^32)`.
//!
//! Every error names the file and the byte offset of the record that failed. Reading never
//! allocates more than the bytes actually present: a record's claimed length is checked against
//! the file size (when known) and [`ReaderOptions::max_record_bytes`] before anything is
//! reserved, and the payload is read incrementally. With [`ReaderOptions::skip_corrupt`] the
//! reader counts bad records and resynchronises on the next valid record header.

use std::fs::File;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::Scenario;

const MASK_DELTA: u32 = 0xa282_ead8;
const HEADER_BYTES: u64 = 12;
const FOOTER_BYTES: u64 = 4;

/// The TFRecord CRC mask applied to a CRC-32C.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    (c.rotate_right(15)).wrapping_add(MASK_DELTA)
}

/// A failure while reading or writing TFRecords. Offsets are bytes from the start of the file
/// to the start of the record (its length field).
#[derive(Debug, thiserror::Error)]
pub enum TfRecordError {
    /// The file could not be opened or read.
    #[error("{}: I/O error at byte {offset}: {source}", path.display())]
    Io {
        /// File.
        path: PathBuf,
        /// Offset where it happened.
        offset: u64,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The file ends inside a record.
    #[error("{}: truncated record at byte {offset}: needs {needed} bytes, only {available} left", path.display())]
    Truncated {
        /// File.
        path: PathBuf,
        /// Record start.
        offset: u64,
        /// Bytes the record claims (header + payload + footer, or the part being read).
        needed: u64,
        /// Bytes that were there.
        available: u64,
    },
    /// The CRC of the length field does not match: the header is corrupt.
    #[error("{}: length CRC mismatch in record at byte {offset} (stored {stored:#010x}, computed {computed:#010x})", path.display())]
    LengthCrc {
        /// File.
        path: PathBuf,
        /// Record start.
        offset: u64,
        /// CRC in the file.
        stored: u32,
        /// CRC of the bytes read.
        computed: u32,
    },
    /// The CRC of the payload does not match: the data is corrupt.
    #[error("{}: payload CRC mismatch in record at byte {offset} (payload bytes {payload_start}..{payload_end}; stored {stored:#010x}, computed {computed:#010x})", path.display())]
    PayloadCrc {
        /// File.
        path: PathBuf,
        /// Record start.
        offset: u64,
        /// First payload byte.
        payload_start: u64,
        /// One past the last payload byte.
        payload_end: u64,
        /// CRC in the file.
        stored: u32,
        /// CRC of the bytes read.
        computed: u32,
    },
    /// The record claims a length above the configured limit.
    #[error("{}: record at byte {offset} claims {length} bytes, above the limit of {limit}", path.display())]
    TooLarge {
        /// File.
        path: PathBuf,
        /// Record start.
        offset: u64,
        /// Claimed payload length.
        length: u64,
        /// [`ReaderOptions::max_record_bytes`].
        limit: u64,
    },
    /// The payload's CRC is fine but it is not a `Scenario` protobuf.
    #[error("{}: record at byte {offset} is not a Scenario: {source}", path.display())]
    Decode {
        /// File.
        path: PathBuf,
        /// Record start.
        offset: u64,
        /// prost's error.
        #[source]
        source: prost::DecodeError,
    },
    /// A path pattern was malformed or matched nothing.
    #[error("{pattern}: {reason}")]
    Pattern {
        /// The pattern as given.
        pattern: String,
        /// What was wrong.
        reason: String,
    },
}

impl TfRecordError {
    /// True for errors confined to one record, after which reading can go on.
    pub fn is_record_local(&self) -> bool {
        !matches!(self, Self::Io { .. } | Self::Pattern { .. })
    }
}

/// Reader settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReaderOptions {
    /// Skip corrupt records (bad CRC, truncated, undecodable) and count them instead of stopping
    /// at the first one.
    pub skip_corrupt: bool,
    /// Largest payload accepted, bytes. WOMD scenarios are about 1 MB; the default is 256 MiB.
    pub max_record_bytes: u64,
}

impl Default for ReaderOptions {
    fn default() -> Self {
        Self { skip_corrupt: false, max_record_bytes: 256 << 20 }
    }
}

/// One raw record.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Record {
    /// Byte offset of the record's length field in its file.
    pub offset: u64,
    /// The payload.
    pub payload: Vec<u8>,
}

/// Streams raw records out of one TFRecord source.
///
/// It keeps its own read buffer (instead of a `BufReader`) so that after a corrupt header it
/// can slide forward byte by byte to the next valid header without re-reading the source.
pub struct RecordReader<R> {
    source: R,
    /// `buf[pos..]` holds bytes read from `source` but not consumed yet.
    buf: Vec<u8>,
    pos: usize,
    eof: bool,
    path: PathBuf,
    /// File offset of `buf[pos]`.
    offset: u64,
    /// Total bytes of the source, when known (files); bounds claimed lengths.
    total: Option<u64>,
    options: ReaderOptions,
    skipped: Vec<TfRecordError>,
    done: bool,
}

const CHUNK: usize = 1 << 16;

/// What a TFRecord file is read through: the file itself, or a gzip decoder over it
/// (TensorFlow's `compression_type="GZIP"`, `*.tfrecord.gz`), as [`RecordReader::open`] finds
/// from the file's first bytes.
pub enum FileSource {
    /// An uncompressed file.
    Plain(File),
    /// A gzip-compressed file, every member in turn (as `gunzip` reads them). Offsets in
    /// errors count decompressed bytes.
    Gzip(Box<flate2::read::MultiGzDecoder<io::BufReader<File>>>),
}

impl Read for FileSource {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Self::Plain(f) => f.read(buf),
            Self::Gzip(g) => g.read(buf),
        }
    }
}

/// Whether `head` (a file's first bytes) starts a gzip stream rather than a TFRecord: gzip's
/// magic and deflate method (1f 8b 08), and not a TFRecord header whose length CRC holds (a
/// first record of a length whose low bytes happen to spell the magic).
fn is_gzip(head: &[u8]) -> bool {
    if !head.starts_with(&[0x1f, 0x8b, 0x08]) {
        return false;
    }
    match (head.get(..8), head.get(8..12)) {
        (Some(len), Some(crc)) => {
            masked_crc(len) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]])
        }
        _ => true,
    }
}

impl RecordReader<FileSource> {
    /// Opens a file, uncompressed or gzip-compressed (told apart by its first bytes, not its
    /// name).
    pub fn open(path: impl AsRef<Path>, options: ReaderOptions) -> Result<Self, TfRecordError> {
        use std::io::{Seek, SeekFrom};
        let path = path.as_ref().to_path_buf();
        let io = |source| TfRecordError::Io { path: path.clone(), offset: 0, source };
        let mut file = File::open(&path).map_err(io)?;
        let total = file.metadata().map_err(io)?.len();
        let mut head = Vec::with_capacity(HEADER_BYTES as usize);
        (&mut file).take(HEADER_BYTES).read_to_end(&mut head).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        if is_gzip(&head) {
            let gz = flate2::read::MultiGzDecoder::new(io::BufReader::new(file));
            // The decompressed length is unknown: claimed lengths are bounded by
            // `max_record_bytes` and payloads read as they arrive.
            return Ok(Self::with_len(FileSource::Gzip(Box::new(gz)), path, None, options));
        }
        Ok(Self::with_len(FileSource::Plain(file), path, Some(total), options))
    }
}

impl<R: Read> RecordReader<R> {
    /// Reads from any source; `path` only labels errors. Without a known length, claimed
    /// lengths are bounded by [`ReaderOptions::max_record_bytes`] and the payload is read
    /// incrementally, so memory stays bounded by what is actually there.
    pub fn new(source: R, path: impl Into<PathBuf>, options: ReaderOptions) -> Self {
        Self::with_len(source, path.into(), None, options)
    }

    fn with_len(source: R, path: PathBuf, total: Option<u64>, options: ReaderOptions) -> Self {
        Self {
            source,
            buf: Vec::new(),
            pos: 0,
            eof: false,
            path,
            offset: 0,
            total,
            options,
            skipped: Vec::new(),
            done: false,
        }
    }

    /// The file name used in errors.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The corrupt records skipped so far (only with [`ReaderOptions::skip_corrupt`]).
    pub fn skipped(&self) -> &[TfRecordError] {
        &self.skipped
    }

    /// Makes at least `n` unconsumed bytes available unless the source ends first; returns how
    /// many are available. The buffer only grows by what the source actually delivers.
    fn ensure(&mut self, n: usize) -> Result<usize, TfRecordError> {
        while self.buf.len() - self.pos < n && !self.eof {
            if self.pos > 0 && self.pos * 2 >= self.buf.len() {
                self.buf.drain(..self.pos);
                self.pos = 0;
            }
            let old = self.buf.len();
            let want = (n - (old - self.pos)).clamp(CHUNK, 16 * CHUNK);
            self.buf.resize(old + want, 0);
            let got = loop {
                match self.source.read(&mut self.buf[old..]) {
                    Ok(k) => break k,
                    Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                    Err(source) => {
                        self.buf.truncate(old);
                        return Err(TfRecordError::Io {
                            path: self.path.clone(),
                            offset: self.offset,
                            source,
                        });
                    }
                }
            };
            self.buf.truncate(old + got);
            self.eof = got == 0;
        }
        Ok((self.buf.len() - self.pos).min(n))
    }

    fn consume(&mut self, n: usize) {
        self.pos += n;
        self.offset += n as u64;
    }

    /// Reads one record at the current offset. `Ok(None)` is a clean end of input. On error the
    /// reader has not consumed the record, except where [`Resync`] says how to go on.
    fn read_one(&mut self) -> Result<Option<Record>, (TfRecordError, Resync)> {
        let start = self.offset;
        let path = self.path.clone();
        let header_len = HEADER_BYTES as usize;
        let got = self.ensure(header_len).map_err(|e| (e, Resync::Stop))?;
        if got == 0 {
            return Ok(None);
        }
        if got < header_len {
            let e = TfRecordError::Truncated {
                path,
                offset: start,
                needed: HEADER_BYTES,
                available: got as u64,
            };
            return Err((e, Resync::Stop));
        }
        let header = &self.buf[self.pos..self.pos + header_len];
        let len_bytes: [u8; 8] = header[..8].try_into().expect("8-byte slice");
        let stored = u32::from_le_bytes(header[8..12].try_into().expect("4-byte slice"));
        let computed = masked_crc(&len_bytes);
        if stored != computed {
            return Err((
                TfRecordError::LengthCrc { path, offset: start, stored, computed },
                Resync::Scan,
            ));
        }
        let length = u64::from_le_bytes(len_bytes);
        let limit = self.options.max_record_bytes;
        if length > limit {
            return Err((
                TfRecordError::TooLarge { path, offset: start, length, limit },
                Resync::Scan,
            ));
        }
        let needed = HEADER_BYTES + length + FOOTER_BYTES;
        if let Some(total) = self.total {
            let available = total.saturating_sub(start);
            if needed > available {
                return Err((
                    TfRecordError::Truncated { path, offset: start, needed, available },
                    Resync::Scan,
                ));
            }
        }
        // `length <= max_record_bytes`, which fits in memory by construction.
        let whole = usize::try_from(needed).map_err(|_| {
            (
                TfRecordError::TooLarge { path: path.clone(), offset: start, length, limit },
                Resync::Scan,
            )
        })?;
        let got = self.ensure(whole).map_err(|e| (e, Resync::Stop))?;
        if got < whole {
            let e = TfRecordError::Truncated { path, offset: start, needed, available: got as u64 };
            return Err((e, Resync::Scan));
        }
        let body = &self.buf[self.pos + header_len..self.pos + whole];
        let (payload, footer) = body.split_at(body.len() - FOOTER_BYTES as usize);
        let stored = u32::from_le_bytes(footer.try_into().expect("4-byte slice"));
        let computed = masked_crc(payload);
        let payload = payload.to_vec();
        self.consume(whole);
        if stored != computed {
            let payload_start = start + HEADER_BYTES;
            let e = TfRecordError::PayloadCrc {
                path,
                offset: start,
                payload_start,
                payload_end: payload_start + length,
                stored,
                computed,
            };
            // The header was sound, so the next record starts right after this one.
            return Err((e, Resync::Next));
        }
        Ok(Some(Record { offset: start, payload }))
    }

    /// After a bad header at the current offset: slide a 12-byte window forward one byte at a
    /// time until it holds a length whose CRC matches (a false match has probability 2^-32 per
    /// position). Leaves the reader at that header, or at end of input.
    fn scan_for_header(&mut self) -> Result<(), TfRecordError> {
        let header_len = HEADER_BYTES as usize;
        self.consume(1);
        loop {
            if self.ensure(header_len)? < header_len {
                let rest = self.buf.len() - self.pos;
                self.consume(rest);
                return Ok(());
            }
            let h = &self.buf[self.pos..self.pos + header_len];
            let stored = u32::from_le_bytes(h[8..12].try_into().expect("4-byte slice"));
            if masked_crc(&h[..8]) == stored {
                return Ok(());
            }
            self.consume(1);
        }
    }

    /// The next record, or the next error. Without `skip_corrupt` the first error ends the
    /// stream; with it, record-local errors are counted in [`Self::skipped`] and reading goes on.
    pub fn next_record(&mut self) -> Option<Result<Record, TfRecordError>> {
        while !self.done {
            match self.read_one() {
                Ok(Some(r)) => return Some(Ok(r)),
                Ok(None) => self.done = true,
                Err((e, resync)) => {
                    if !self.options.skip_corrupt || !e.is_record_local() {
                        self.done = true;
                        return Some(Err(e));
                    }
                    self.skipped.push(e);
                    match resync {
                        Resync::Stop => self.done = true,
                        Resync::Next => {}
                        Resync::Scan => {
                            if let Err(e) = self.scan_for_header() {
                                self.done = true;
                                return Some(Err(e));
                            }
                        }
                    }
                }
            }
        }
        None
    }

    /// Decodes the next record as a [`Scenario`]. An undecodable payload is a
    /// [`TfRecordError::Decode`] (skipped and counted with `skip_corrupt`).
    pub fn next_scenario(&mut self) -> Option<Result<(u64, Scenario), TfRecordError>> {
        loop {
            let record = match self.next_record()? {
                Ok(r) => r,
                Err(e) => return Some(Err(e)),
            };
            match Scenario::decode(record.payload.as_slice()) {
                Ok(s) => return Some(Ok((record.offset, s))),
                Err(source) => {
                    let e = TfRecordError::Decode {
                        path: self.path.clone(),
                        offset: record.offset,
                        source,
                    };
                    if !self.options.skip_corrupt {
                        self.done = true;
                        return Some(Err(e));
                    }
                    self.skipped.push(e);
                }
            }
        }
    }
}

impl<R: Read> Iterator for RecordReader<R> {
    type Item = Result<Record, TfRecordError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record()
    }
}

/// How to go on after a record-local error.
enum Resync {
    /// Nothing sensible follows (end of input inside a record whose header was sound).
    Stop,
    /// The next record starts right after this one.
    Next,
    /// The header is untrustworthy: scan forward for the next valid header.
    Scan,
}

/// Where a scenario came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScenarioSource {
    /// Shard file.
    pub path: PathBuf,
    /// Byte offset of its record.
    pub offset: u64,
    /// Index of the record among the good ones of that file.
    pub index: usize,
}

/// Streams scenarios from many shards, opening one file at a time: memory holds one record,
/// never a whole shard set.
pub struct ScenarioStream {
    paths: std::vec::IntoIter<PathBuf>,
    current: Option<(RecordReader<FileSource>, usize)>,
    options: ReaderOptions,
    skipped: Vec<TfRecordError>,
    failed: bool,
}

impl ScenarioStream {
    /// Streams the given files in order.
    pub fn new(paths: Vec<PathBuf>, options: ReaderOptions) -> Self {
        Self {
            paths: paths.into_iter(),
            current: None,
            options,
            skipped: Vec::new(),
            failed: false,
        }
    }

    /// Expands `patterns` (paths or globs, see [`expand_paths`]) and streams them.
    pub fn open(
        patterns: &[impl AsRef<str>],
        options: ReaderOptions,
    ) -> Result<Self, TfRecordError> {
        Ok(Self::new(expand_paths(patterns)?, options))
    }

    /// Corrupt records skipped so far, over all files.
    pub fn skipped(&self) -> impl Iterator<Item = &TfRecordError> {
        self.skipped.iter().chain(self.current.iter().flat_map(|(r, _)| r.skipped().iter()))
    }

    /// How many corrupt records were skipped so far.
    pub fn skipped_count(&self) -> usize {
        self.skipped().count()
    }
}

impl Iterator for ScenarioStream {
    type Item = Result<(ScenarioSource, Scenario), TfRecordError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            if self.current.is_none() {
                let path = self.paths.next()?;
                match RecordReader::open(&path, self.options) {
                    Ok(r) => self.current = Some((r, 0)),
                    Err(e) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                }
            }
            let (reader, index) = self.current.as_mut().expect("set above");
            match reader.next_scenario() {
                Some(Ok((offset, s))) => {
                    let src =
                        ScenarioSource { path: reader.path().to_path_buf(), offset, index: *index };
                    *index += 1;
                    return Some(Ok((src, s)));
                }
                Some(Err(e)) => {
                    self.failed = true;
                    return Some(Err(e));
                }
                None => {
                    let (reader, _) = self.current.take().expect("set above");
                    self.skipped.extend(reader.skipped);
                }
            }
        }
    }
}

/// Expands each pattern: a folder means its TFRecord files ([`folder_records`], sorted; an
/// error when it has none), an existing file is taken as is; otherwise it is a glob (`*`, `?`,
/// `[..]`), whose matches are sorted. A pattern that matches nothing is an error, so a typo
/// never silently reads zero files.
pub fn expand_paths(patterns: &[impl AsRef<str>]) -> Result<Vec<PathBuf>, TfRecordError> {
    let mut out = Vec::new();
    for p in patterns {
        let p = p.as_ref();
        let err = |reason: String| TfRecordError::Pattern { pattern: p.to_string(), reason };
        if Path::new(p).is_dir() {
            out.extend(folder_records(Path::new(p)).map_err(|e| err(e.to_string()))?);
            continue;
        }
        if Path::new(p).exists() {
            out.push(PathBuf::from(p));
            continue;
        }
        let mut matches: Vec<PathBuf> = glob::glob(p)
            .map_err(|e| err(format!("bad glob: {e}")))?
            .filter_map(Result::ok)
            .filter(|m| m.is_file())
            .collect();
        if matches.is_empty() {
            return Err(err("no such file, and no file matches it as a glob".to_string()));
        }
        matches.sort();
        out.extend(matches);
    }
    Ok(out)
}

/// The TFRecord files of a folder: its files whose name contains `.tfrecord` (`*.tfrecord*`:
/// `x.tfrecord`, `x.tfrecord-00000-of-01000` as WOMD names them), sorted by name, not
/// recursing; an error when there are none (a folder read as zero scenes would be a silent
/// wrong answer).
pub fn folder_records(dir: &Path) -> io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|f| {
            f.is_file()
                && f.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains(".tfrecord"))
        })
        .collect();
    if v.is_empty() {
        return Err(io::Error::new(
            io::ErrorKind::NotFound,
            "a folder with no TFRecord files (*.tfrecord*) in it",
        ));
    }
    v.sort();
    Ok(v)
}

/// Writes TFRecord records to any sink.
pub struct RecordWriter<W: Write> {
    sink: W,
    written: u64,
}

impl<W: Write> RecordWriter<W> {
    /// Wraps a sink (wrap files in a `BufWriter`).
    pub fn new(sink: W) -> Self {
        Self { sink, written: 0 }
    }

    /// Appends one record; returns its byte offset.
    pub fn write_record(&mut self, payload: &[u8]) -> io::Result<u64> {
        let offset = self.written;
        let len = (payload.len() as u64).to_le_bytes();
        self.sink.write_all(&len)?;
        self.sink.write_all(&masked_crc(&len).to_le_bytes())?;
        self.sink.write_all(payload)?;
        self.sink.write_all(&masked_crc(payload).to_le_bytes())?;
        self.written += HEADER_BYTES + payload.len() as u64 + FOOTER_BYTES;
        Ok(offset)
    }

    /// Encodes and appends a scenario; returns its byte offset.
    pub fn write_scenario(&mut self, scenario: &Scenario) -> io::Result<u64> {
        self.write_record(&scenario.encode_to_vec())
    }

    /// Bytes written so far.
    pub fn bytes_written(&self) -> u64 {
        self.written
    }

    /// Flushes and returns the sink.
    pub fn finish(mut self) -> io::Result<W> {
        self.sink.flush()?;
        Ok(self.sink)
    }
}

/// Reads every scenario of one file into memory (for small files and tests; use
/// [`ScenarioStream`] for shard sets).
pub fn read_scenarios(
    path: impl AsRef<Path>,
    options: ReaderOptions,
) -> Result<Vec<Scenario>, TfRecordError> {
    let mut r = RecordReader::open(path, options)?;
    let mut out = Vec::new();
    while let Some(item) = r.next_scenario() {
        out.push(item?.1);
    }
    Ok(out)
}
