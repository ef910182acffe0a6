//! The compute-time clock, injected. Planners take the simulation or vehicle time as an argument and
//! never read a clock themselves; to report their solve time and keep their time budget they call the
//! monotonic clock they were given, so tests can freeze it and the simulator stays deterministic.

use std::sync::OnceLock;
use std::time::Instant;

/// A monotonic clock in nanoseconds.
pub type MonotonicNs = fn() -> u64;

/// The process's monotonic clock: nanoseconds since its first call.
pub fn monotonic_ns() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// A clock that never moves: solve times read 0 and time budgets never run out.
pub fn frozen_ns() -> u64 {
    0
}
