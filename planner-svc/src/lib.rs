//! LAP's planner service (`planner-svc`): the 100 Hz planning loop over Zenoh around the planning core
//! (`lap-planner`), with the arbiter between the switcher's answers and the planner. The core stays free
//! of the network stack; this crate is the only place the planner meets Zenoh.

pub mod affinity;
pub mod config;
pub mod metrics;
pub mod service;
pub mod stamps;
