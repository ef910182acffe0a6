//! The LAP simulator: many cars on a track at a fixed physics step, grip-limited so that a car asked for
//! more than its tyres give loses the line, with exact collisions between oriented footprints (parry2d),
//! off-track detection from the track widths, lap timing, and background traffic.
//!
//! It drives the same planning core (`lap-planner`) and switcher engine (`lap-switcher`) in-process that
//! the services drive over the network, through the same message types (`lap-proto`), and has no network
//! stack of its own: the `lap` command (`lap-cli`) holds what meets the services. Same seed, same run:
//! nothing here reads the wall clock except the wall-time figure of the result, and nothing iterates over
//! a hash map.

pub mod bench;
pub mod commonroad;
pub mod eval;
pub mod experiences;
pub mod experiments;
pub mod fault;
pub mod outcomes;
pub mod overtake;
pub mod perception;
pub mod plot;
pub mod race;
pub mod report;
pub mod rng;
pub mod session;
pub mod setup;
pub mod situations;
pub mod switcher;
pub mod traffic;
pub mod world;
