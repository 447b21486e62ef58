//! burn-ndarray's random generator is one per process: every test that draws from it
//! (parameter init, dropout, training) holds [`rng_lock`], so determinism checks do not
//! interleave their draws with another test's.

use std::sync::{Mutex, MutexGuard};

static RNG: Mutex<()> = Mutex::new(());

/// Holds the generator for the caller's test (a panicked holder does not poison it).
pub fn rng_lock() -> MutexGuard<'static, ()> {
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}
