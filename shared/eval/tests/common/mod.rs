//! What the evaluation's tests on real data share: the workspace, the data root and the run
//! options.

use std::path::{Path, PathBuf};

use dejavu_eval::cache::Cache;
use dejavu_eval::run;
use dejavu_eval::sequence::Matcher;

/// The workspace's root folder.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Where the datasets are: `DEJAVU_DATA_ROOT`, else `../shared/datasets` beside the workspace.
pub fn data_root() -> PathBuf {
    std::env::var_os("DEJAVU_DATA_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join("../shared/datasets"))
}

/// Options of an evaluation with `matchers`, caching in `cache`, everything else off.
pub fn options(cache: &Path, matchers: Vec<Matcher>) -> run::Options {
    run::Options {
        cache: Cache::new(cache),
        tolerance: None,
        lighting: false,
        progress: false,
        matchers,
        sequence: Default::default(),
        engine: Default::default(),
        speed: false,
        keyframes: dejavu_sequence::KeyframeRule::Off,
        decisions: false,
    }
}
