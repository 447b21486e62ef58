//! Waymo Open Motion Dataset I/O: the `Scenario` protobuf messages, TFRecord framing, the
//! per-scenario summary behind `opgp inspect`. The synthetic scenario generator that writes this
//! format is [`crate::synth`].

pub mod proto;
pub mod summary;
pub mod tfrecord;

pub use proto::Scenario;
pub use summary::ScenarioSummary;
pub use tfrecord::{ReaderOptions, RecordReader, RecordWriter, ScenarioStream, TfRecordError};
