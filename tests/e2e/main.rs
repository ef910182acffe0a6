//! The workspace's one integration-test binary: end-to-end runs through the real components.

mod alloc;
mod commonroad;
mod deploy;
mod embed;
mod fd;
mod highway;
mod lap;
mod live;
mod python;
#[cfg(feature = "qdrant-edge")]
mod qdrant;
mod race;
mod reliability;
mod ros;
mod sa;
mod switcher;
mod traffic;

/// A file of the shared data set, which lives beside the repository and is read by path.
pub fn shared(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared").join(path)
}
