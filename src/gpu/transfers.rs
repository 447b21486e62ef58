//! Bytes moved between host and device, counted where they move: every buffer the crate
//! writes from the host ([`crate::gpu::buffers`]: uploads, uniforms, queue writes), every
//! readback ([`crate::gpu::buffers::submit_and_read`]), and what the network's host code
//! hands to burn and reads back from it (`eval::network`). `opgp eval --json` reports them
//! per scene (`gpu.bytes_to_device_per_scene`, ...).
//!
//! One counter per [`crate::gpu::GpuContext`] (shared by its clones). Callers that want a
//! split by stage take [`TransferCounter::snapshot`]s around the stage and subtract.

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

/// Running totals of host ↔ device traffic, bytes.
#[derive(Debug, Default)]
pub struct TransferCounter {
    to_device: AtomicU64,
    from_device: AtomicU64,
}

impl TransferCounter {
    /// Counts `bytes` written from the host into device memory.
    pub fn to_device(&self, bytes: u64) {
        self.to_device.fetch_add(bytes, Ordering::Relaxed);
    }

    /// Counts `bytes` read from device memory back to the host.
    pub fn from_device(&self, bytes: u64) {
        self.from_device.fetch_add(bytes, Ordering::Relaxed);
    }

    /// The totals so far.
    pub fn snapshot(&self) -> TransferBytes {
        TransferBytes {
            to_device: self.to_device.load(Ordering::Relaxed),
            from_device: self.from_device.load(Ordering::Relaxed),
        }
    }
}

/// Bytes each way: a snapshot of a [`TransferCounter`], or the difference of two.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransferBytes {
    /// Host → device.
    pub to_device: u64,
    /// Device → host.
    pub from_device: u64,
}

impl TransferBytes {
    /// What moved between `earlier` and `self` (both snapshots of one counter).
    pub fn since(self, earlier: Self) -> Self {
        Self {
            to_device: self.to_device.saturating_sub(earlier.to_device),
            from_device: self.from_device.saturating_sub(earlier.from_device),
        }
    }

    /// Adds `o` to `self`.
    pub fn add(&mut self, o: Self) {
        self.to_device += o.to_device;
        self.from_device += o.from_device;
    }
}
