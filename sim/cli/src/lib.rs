//! The `lap` command (`cli`) and what of it meets the network: the live race and bench with planner-svc in
//! process as a Zenoh peer (`live`), the switcher bench against switcher-svc (`switcher_bench`), the fault
//! bench with both services behind a router and its scripted language model (`faults`), a language
//! model over HTTP for the simulator's in-process switcher (`llm`), and the HTTP client the benches read
//! the services' endpoints with (`http`). The simulator itself (`lap-sim`) has no network stack.

pub mod cli;
pub mod faults;
pub mod http;
pub mod live;
pub mod llm;
pub mod switcher_bench;
