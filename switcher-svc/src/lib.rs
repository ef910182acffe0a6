//! The switcher service's parts (paper sec. III-C): a planner's scene snapshot becomes a description, text
//! for the language model and retrieval and a feature vector for similarity (`scene`); the experience
//! database U keeps what was decided in which situation and how it went (`experience`).

pub mod experience;
pub mod scene;
