//! Agreement with the independent numpy implementation of the same networks and protocol
//! (issue 3, item 9): SqueezeNet v1.1 on Gardens Point day_right -> night_right at ±2 frames.
//! Runs the whole pipeline - manifest, real weights, CPU engine, cache, dejavu-index search,
//! scoring - on ../shared data; skips with a printed reason when the data or weights are absent
//! (fails under `DEJAVU_REQUIRE_DATA=1`).

mod common;

use common::{data_root, options, workspace};
use dejavu_dataset::test_support::missing;
use dejavu_eval::describers::CnnDescriber;
use dejavu_eval::run::{self, Describer};
use dejavu_eval::{Dataset, Manifest};

#[test]
fn squeezenet_day_right_night_right_matches_numpy_reference() {
    let root = data_root();
    if !root.join("gardens_point_walking/night_right").is_dir() {
        missing(&format!(
            "Gardens Point not found under {} (set DEJAVU_DATA_ROOT)",
            root.display()
        ));
        return;
    }
    let search = dejavu_net::SearchPath::standard(&[], "test");
    let model = match dejavu_net::load_model("squeezenet", &search) {
        Ok(m) if matches!(m.weights_origin, dejavu_net::WeightsOrigin::Pretrained(_)) => m,
        Ok(_) | Err(_) => {
            missing(&format!("pretrained squeezenet weights not found ({})", search.describe()));
            return;
        }
    };
    let manifest = Manifest::load(
        &workspace().join("configs/datasets/gardens_point_day_right-night_right.toml"),
        Some(&root),
    )
    .expect("the manifest loads");
    let dataset = Dataset::open(&manifest).expect("the dataset opens");
    // (layer, numpy AP at ±2)
    let expected =
        [("pool5", 0.783), ("fire6/concat", 0.811), ("fire9/concat", 0.779), ("pool10", 0.317)];
    let layers: Vec<String> = expected.iter().map(|(l, _)| l.to_string()).collect();
    let backend = dejavu_engine::CpuBackend::new(&model, 0).expect("the CPU backend builds");
    let extractor = dejavu_engine::Extractor::new(model, Box::new(backend));
    let d = CnnDescriber::new(extractor, layers, 8).expect("the describer builds");
    let mut describers: Vec<Box<dyn Describer>> = vec![Box::new(d)];
    let cache_dir = tempfile::tempdir().expect("tempdir");
    let opts = options(cache_dir.path(), vec![dejavu_eval::sequence::Matcher::Single]);
    let eval = run::evaluate(&[dataset], &mut describers, &opts).expect("the evaluation runs");
    for (layer, want) in expected {
        let row = eval
            .rows
            .iter()
            .find(|r| r.layer == layer && r.pairing == "day_right->night_right tol2")
            .unwrap_or_else(|| panic!("no row for {layer}"));
        eprintln!("{layer}: AP {:.3} (numpy {want})", row.ap);
        assert!((row.ap - want).abs() <= 0.03, "{layer}: AP {:.3}, numpy reference {want}", row.ap);
    }
}
