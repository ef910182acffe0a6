//! The experience set the project ships: situations drawn on the built-in circuit, each with the hindsight
//! oracle's outcome table of the six commands (`lap experiences`, which regenerates the file; docs/usage.md
//! gives the command). An empty log starts from it.

/// JSONL, one experience per line.
pub const SEED: &str = include_str!("../seed/experiences.jsonl");
