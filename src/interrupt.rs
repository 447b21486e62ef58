//! Ctrl-C (SIGINT) and SIGTERM as a request to stop cleanly: [`install`] registers handlers
//! that only store which signal arrived (async-signal-safe: no allocation, no I/O); the long
//! loops (`eval` and its closed loop, `preprocess`, `train`) call [`requested`] between
//! batches, save what the batch finished (atomically, as after every batch) and return an
//! [`Interrupted`] error, which the binary turns into a one-line note and exit status
//! 128 + signal (130 for SIGINT, 143 for SIGTERM). A second signal while the first is being
//! handled ends the process at once with that status (the partial result of the previous
//! batch is still complete on disk, as after `kill -9`).
//!
//! Without [`install`] (library users, tests) [`requested`] is always `None`.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use signal_hook::consts::{SIGINT, SIGTERM};

/// The signal that asked to stop (0: none yet).
static SIGNAL: AtomicUsize = AtomicUsize::new(0);
/// Set by the first signal; the second one then exits at once.
static SEEN: AtomicBool = AtomicBool::new(false);
static INSTALL: Once = Once::new();

/// A stop requested by a signal, returned from the loop that noticed it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("interrupted by {}", signal_name(*signal))]
pub struct Interrupted {
    /// The signal number (2 = SIGINT, 15 = SIGTERM).
    pub signal: i32,
}

impl Interrupted {
    /// The conventional exit status of a process stopped by the signal: 128 + its number.
    pub fn exit_status(&self) -> u8 {
        u8::try_from(128 + self.signal).unwrap_or(1)
    }
}

/// The name of `signal` (`SIGINT`, `SIGTERM`, else `signal N`).
pub fn signal_name(signal: i32) -> String {
    match signal {
        SIGINT => "SIGINT".into(),
        SIGTERM => "SIGTERM".into(),
        n => format!("signal {n}"),
    }
}

/// Registers the SIGINT and SIGTERM handlers (once per process; later calls do nothing).
pub fn install() -> std::io::Result<()> {
    let mut result = Ok(());
    INSTALL.call_once(|| {
        result = (|| {
            for sig in [SIGINT, SIGTERM] {
                // Registered first, so it sees SEEN as the previous signal left it: the
                // second signal exits, the first only sets the flags below.
                signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, &SEEN)?;
                signal_hook::flag::register(sig, &SEEN)?;
                signal_hook::flag::register_usize(sig, &SIGNAL, sig as usize)?;
            }
            Ok(())
        })();
    });
    result
}

/// The stop requested so far, if any.
pub fn requested() -> Option<Interrupted> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(Interrupted { signal: i32::try_from(s).unwrap_or(SIGINT) }),
    }
}

/// `Err` once a stop was requested; loops call it between batches.
pub fn check() -> Result<(), Interrupted> {
    requested().map_or(Ok(()), Err)
}
