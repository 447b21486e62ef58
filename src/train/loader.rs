//! Streaming batches from the memory-mapped sample cache: worker threads decode records
//! ([`CacheReader::get`]) and lay them out as network batches ([`training_batch`]) ahead of
//! the optimiser, so training holds a few batches in memory instead of the whole cache.
//!
//! Order is part of the result: batch i is always the samples `order[i·B..(i+1)·B]`, however
//! the threads are scheduled. Worker w builds batches w, w + T, w + 2T, … and hands each to
//! its own bounded channel (`prefetch` deep); the consumer reads batch i from channel i mod T.
//! burn's `MultiThreadDataLoader` (feature `dataset`, which this build does not compile)
//! yields batches in the order workers finish them, which would make a run depend on thread
//! timing; this loader keeps training bit-reproducible.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use super::TrainError;
use crate::cache::CacheReader;
use crate::model::HostBatch;
use crate::model::InputConfig;
use crate::model::batching::training_batch;

/// Loader settings.
#[derive(Clone, Debug)]
pub struct LoaderOptions {
    /// Samples per batch (the last batch may be smaller).
    pub batch_size: usize,
    /// Worker threads (at least 1).
    pub threads: usize,
    /// Batches each worker may have ready before the consumer takes them (at least 1).
    pub prefetch: usize,
}

/// An iterator over the batches of `order`, decoded ahead on worker threads (module docs).
/// Dropping it stops the workers.
pub struct Batches {
    receivers: Vec<Receiver<Result<HostBatch, TrainError>>>,
    handles: Vec<JoinHandle<()>>,
    next: usize,
    total: usize,
}

/// Decodes one batch of cache indices.
fn decode(
    reader: &CacheReader,
    indices: &[usize],
    input: &InputConfig,
) -> Result<HostBatch, TrainError> {
    let samples = indices.iter().map(|&i| reader.get(i)).collect::<Result<Vec<_>, _>>()?;
    let refs: Vec<_> = samples.iter().collect();
    Ok(training_batch(&refs, input)?)
}

fn worker(
    reader: Arc<CacheReader>,
    order: Arc<Vec<usize>>,
    input: InputConfig,
    batch_size: usize,
    first: usize,
    step: usize,
    tx: SyncSender<Result<HostBatch, TrainError>>,
) {
    for chunk in order.chunks(batch_size).skip(first).step_by(step) {
        let batch = decode(&reader, chunk, &input);
        let failed = batch.is_err();
        // A closed channel means the consumer is gone: stop quietly.
        if tx.send(batch).is_err() || failed {
            return;
        }
    }
}

impl Batches {
    /// Starts the workers over the samples `order` (indices into `reader`) in that order.
    pub fn new(
        reader: Arc<CacheReader>,
        order: Vec<usize>,
        input: &InputConfig,
        opts: &LoaderOptions,
    ) -> Self {
        let batch_size = opts.batch_size.max(1);
        let total = order.len().div_ceil(batch_size);
        let threads = opts.threads.clamp(1, total.max(1));
        let order = Arc::new(order);
        let mut receivers = Vec::with_capacity(threads);
        let mut handles = Vec::with_capacity(threads);
        for w in 0..threads {
            let (tx, rx) = sync_channel(opts.prefetch.max(1));
            let (reader, order, input) = (reader.clone(), order.clone(), input.clone());
            handles.push(std::thread::spawn(move || {
                worker(reader, order, input, batch_size, w, threads, tx)
            }));
            receivers.push(rx);
        }
        Self { receivers, handles, next: 0, total }
    }

    /// Batches in the stream.
    pub fn total(&self) -> usize {
        self.total
    }
}

impl Iterator for Batches {
    type Item = Result<HostBatch, TrainError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total {
            return None;
        }
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        Some(rx.recv().unwrap_or_else(|_| {
            // The worker ended without sending this batch: it sent an error before (already
            // returned) or it panicked.
            Err(TrainError::Invalid("a data loader thread stopped early".into()))
        }))
    }
}

impl Drop for Batches {
    fn drop(&mut self) {
        // Closing the channels makes a worker blocked on a full channel return.
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
