//! Where the shipped assets (default models, MNIST, sample maps) live on disk.
//!
//! Order: `MAPSWARM_ASSETS`, then `./assets` (a checkout or the Docker image's working
//! directory), then the `assets/` folder of the source tree this binary was built from.

use std::path::PathBuf;

/// The assets folder this process uses.
pub fn assets_dir() -> PathBuf {
    if let Ok(dir) = std::env::var("MAPSWARM_ASSETS") {
        return PathBuf::from(dir);
    }
    let local = PathBuf::from("assets");
    if local.join("mnist").is_dir() {
        return local;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets")
}

/// The folder of the default trained models.
pub fn models_dir() -> PathBuf {
    assets_dir().join("models")
}
