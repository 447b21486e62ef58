//! Waymo Open Motion Dataset I/O: the `Scenario` protobuf messages, TFRecord framing, the
//! per-scenario summary behind `opgp inspect`, and the synthetic scenario generator ([`synth`]).

pub mod proto;
pub mod summary;
pub mod synth;
pub mod tfrecord;

pub use proto::Scenario;
pub use summary::ScenarioSummary;
pub use tfrecord::{ReaderOptions, RecordReader, RecordWriter, ScenarioStream, TfRecordError};
