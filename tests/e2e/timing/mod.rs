//! The tests that measure time or rates (deadlines, tick rates, stale inputs, real-time runs). The test
//! command runs them after the others, one at a time, so that the CPU-heavy tests never share the two
//! cores with them: `cargo test ... -- --skip timing::`, then `... -- --test-threads 1 timing::`.

mod deadlines;
mod highway;
mod inputs;
pub mod live;
