//! The LAP planning core: everything the planner computes, and nothing that waits.
//!
//! Architecture invariant: this crate does no network or clock I/O and never depends on the network
//! stack, so the simulator, the benches and the service all drive the same code, and it rebuilds fast.
//! File reading exists only in the track loaders, which run before planning starts.

pub mod arbiter;
pub mod baseline;
pub mod clock;
pub mod control;
pub mod dynamics;
pub mod fd;
pub mod forecast;
pub mod math;
pub mod offline_pp;
pub mod pilot;
pub mod plan;
pub mod planner;
pub mod reference;
pub mod sa;
pub mod safety;
pub mod scene;
#[cfg(test)]
mod testutil;
pub mod track;
pub mod vehicle;
