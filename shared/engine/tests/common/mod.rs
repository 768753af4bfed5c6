//! Helpers shared by the engine's test binaries.

use std::path::PathBuf;

pub use dejavu_dataset::test_support::missing;

/// `../shared/models` beside the repository, or `None` ([`missing`]: the test skips, or fails
/// under `DEJAVU_REQUIRE_DATA=1`).
pub fn shared_models() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models");
    if p.join("README.md").is_file() {
        Some(p)
    } else {
        missing(&format!(
            "{} not found (the ../shared data folder beside the repository)",
            p.display()
        ));
        None
    }
}
