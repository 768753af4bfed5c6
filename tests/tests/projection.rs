//! Compact descriptors in the real pipeline: with `model.projection` the extractor publishes the
//! projected layer, and the closures a client receives equal the offline matcher's on the
//! projected descriptors; a projection file for another model, another layer or another input
//! size, or a truncated one, is refused at the extractor's start with `EXIT_PERMANENT`, naming
//! `model.projection` and the file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use dejavu_client::Options;
use dejavu_projection::{Projection, Purpose, random_orthogonal};
use dejavu_protocol::EXIT_PERMANENT;
use dejavu_tests::process::refusal;
use dejavu_tests::{Followed, TestPipeline, follow};

/// SqueezeNet pool5's size.
const POOL5: usize = 50_176;
const D: usize = 128;

fn projection(model: &str, layer: &str, input: usize, seed: u64) -> Projection {
    let purpose = Purpose { model: model.into(), layer: layer.into(), training: "test".into() };
    random_orthogonal(input, D, seed, false, false, purpose)
        .expect("a random orthogonal projection")
}

fn with_projection(p: &TestPipeline, file: &Path) {
    let text = std::fs::read_to_string(&p.config).expect("config");
    let text = text.replacen(
        "backend = \"cpu\"",
        &format!("backend = \"cpu\"\nprojection = \"{}\"", file.display()),
        1,
    );
    std::fs::write(&p.config, text).expect("write config");
}

#[test]
fn the_extractor_refuses_a_projection_for_another_model_layer_or_size_and_a_damaged_file() {
    let p = TestPipeline::new("projbad", "", 0.5, 30);
    let dir = p.dir.path();
    let good = dir.join("good.safetensors");
    projection("squeezenet", "pool5", POOL5, 1).save(&good).expect("save");
    let truncated = dir.join("truncated.safetensors");
    let bytes = std::fs::read(&good).expect("read");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let cases: Vec<(PathBuf, &str)> = vec![
        (dir.join("model.safetensors"), "model 'alexnet'"),
        (dir.join("layer.safetensors"), "'conv10'"),
        (dir.join("size.safetensors"), "input dim"),
        (truncated, "truncated"),
        (dir.join("absent.safetensors"), "absent.safetensors"),
    ];
    projection("alexnet", "pool5", POOL5, 1).save(&cases[0].0).expect("save");
    projection("squeezenet", "conv10", POOL5, 1).save(&cases[1].0).expect("save");
    projection("squeezenet", "pool5", 1000, 1).save(&cases[2].0).expect("save");
    let base = std::fs::read_to_string(&p.config).expect("config");
    for (file, says) in &cases {
        std::fs::write(&p.config, &base).expect("reset config");
        with_projection(&p, file);
        let (code, err) = refusal("dejavu-extractor", &p.config);
        assert_eq!(code, Some(i32::from(EXIT_PERMANENT)), "{}: permanent\n{err}", file.display());
        for want in ["model.projection", &file.display().to_string(), says] {
            assert!(err.contains(want), "{}: the refusal says {want:?}:\n{err}", file.display());
        }
    }
    p.cleanup();
}

/// Offline: every frame's pool5 descriptor, projected, then the single-frame rule at a
/// threshold that accepts about a tenth of the frames. Returns (threshold, closures).
fn offline(p: &TestPipeline, proj: &Projection) -> (f32, Vec<(u64, u64)>) {
    let cfg = p.load_config();
    let rows = dejavu_tests::offline_descriptors(p);
    let mut all = Vec::new();
    for row in &rows {
        all.extend(proj.apply(row).expect("the projection applies"));
    }
    let m = dejavu_index::MatRef::new(&all, rows.len(), D).expect("the descriptors form a matrix");
    let nn = dejavu_index::knn_single_run(m, 1, cfg.mapper.exclude_window as usize)
        .expect("the exact nearest neighbours");
    let mut best: Vec<f32> = nn.iter().filter_map(|l| l.first().map(|n| n.distance)).collect();
    best.sort_by(f32::total_cmp);
    let threshold = best[best.len() / 10];
    let closures = nn
        .iter()
        .enumerate()
        .filter_map(|(q, l)| {
            l.first().filter(|n| n.distance <= threshold).map(|n| (q as u64, n.index as u64))
        })
        .collect();
    (threshold, closures)
}

#[test]
fn a_projected_pipeline_publishes_the_offline_closures() {
    let p = TestPipeline::new("projrun", "", 0.5, 30);
    let file = p.dir.path().join("p.safetensors");
    let proj = projection("squeezenet", "pool5", POOL5, 7);
    proj.save(&file).expect("save");
    let (threshold, want) = offline(&p, &proj);
    assert!(!want.is_empty(), "the offline matcher finds closures");
    with_projection(&p, &file);
    let text = std::fs::read_to_string(&p.config).expect("config");
    std::fs::write(
        &p.config,
        text.replacen("threshold = 0.5", &format!("threshold = {threshold}"), 1),
    )
    .expect("write config");
    let client = p.connect(Options::ALL);
    let Followed { seen, stderr: err, .. } = follow(&client, &mut p.up_command(), |_| {});
    let acked: BTreeSet<u64> = seen.acks.iter().map(|a| a.seq).collect();
    assert_eq!(acked.len(), 222, "every frame acknowledged\n{err}");
    let got: Vec<(u64, u64)> = seen.decisions.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    assert_eq!(got, want, "the closures of the projected descriptors, as offline");
    p.cleanup();
}
