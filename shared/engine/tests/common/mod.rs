//! Helpers shared by the engine's test binaries.

use std::path::PathBuf;

/// `../shared/models` beside the repository, or `None` (printing why the test skips).
pub fn shared_models() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models");
    if p.join("README.md").is_file() {
        Some(p)
    } else {
        println!(
            "SKIP: {} not found (the ../shared data folder beside the repository)",
            p.display()
        );
        None
    }
}
