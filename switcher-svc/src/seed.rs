//! The experience set the project ships: scenes from simulated races, each labelled with the command a
//! hindsight oracle found best (`lap experiences`, which regenerates the file). An empty log starts from it.

/// JSONL, one experience per line.
pub const SEED: &str = include_str!("../seed/experiences.jsonl");
