//! LAP's switcher core (paper sec. III-C), with no network stack: a planner's scene snapshot becomes a
//! description, text for the language model and a feature vector (`scene`); the experience database U
//! (`experience`, with its index in `memory`) gives the experiences nearest the scene (`index`, over the
//! features or the text's embedding from `embed`); a policy decides (`policy`: a language model behind
//! `model`, the command of least predicted regret from the retrieved outcome tables (`outcome`), or the
//! rules), and `engine` runs one decision with its fallbacks. switcher-svc serves it over Zenoh, the
//! simulator runs it in process.

pub mod embed;
pub mod engine;
pub mod experience;
pub mod index;
pub mod memory;
pub mod model;
pub mod outcome;
pub mod policy;
pub mod scene;
pub mod seed;
