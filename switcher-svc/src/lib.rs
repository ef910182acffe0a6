//! The switcher service's parts (paper sec. III-C): a planner's scene snapshot becomes a description, text
//! for the language model and retrieval and a feature vector for similarity (`scene`); the experience
//! database U keeps what was decided in which situation and how it went (`experience`); retrieval finds the
//! experiences nearest a scene (`index`, over the text's embedding from `embed` or the features), and the
//! `rag` policy votes their commands (`policy`).

pub mod embed;
pub mod experience;
pub mod index;
pub mod policy;
pub mod scene;
