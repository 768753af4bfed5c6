//! Compact descriptors in the real pipeline: with `model.projection` the extractor publishes the
//! projected layer, and the closures a client receives equal the offline matcher's on the
//! projected descriptors; a projection file for another model, another layer or another input
//! size, or a truncated one, is refused at the extractor's start with `EXIT_PERMANENT`, naming
//! `model.projection` and the file.

use std::collections::BTreeSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dejavu_client::Client;
use dejavu_projection::{Projection, Purpose, random_orthogonal};
use dejavu_protocol::EXIT_PERMANENT;
use dejavu_tests::{TestPipeline, repo_root};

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

/// The extractor's exit code and stderr, started alone on `config` (killed after 120 s).
fn extractor_refusal(config: &Path) -> (Option<i32>, String) {
    let mut child = Command::new(dejavu_tests::bin_dir().join("dejavu-extractor"))
        .arg("--config")
        .arg(config)
        .env("DEJAVU_MODELS", repo_root().join("models"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the extractor starts");
    let t = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            break st;
        }
        if t.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the extractor did not refuse within 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    (status.code(), err)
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
        let (code, err) = extractor_refusal(&p.config);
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
    let mut images = Vec::new();
    for f in &cfg.source.folders {
        images.extend(dejavu_dataset::list_images(f).expect("the image folder lists"));
    }
    let search = dejavu_net::SearchPath::standard(&[repo_root().join("models")], "test");
    let model = dejavu_net::load_model(&cfg.model.name, &search).expect("the model loads");
    let backend = dejavu_engine::CpuBackend::new(&model, 2).expect("the CPU backend builds");
    let mut pre =
        dejavu_image::Preprocessor::new(model.preprocess.clone()).expect("the preprocessor builds");
    let mut ex = dejavu_engine::Extractor::new(model, Box::new(backend));
    let mut input = vec![0.0; ex.input_len()];
    let mut all = Vec::new();
    for img in &images {
        let rgb = dejavu_image::load_rgb(img).expect("the image decodes");
        pre.run(&rgb, &mut input).expect("the image preprocesses");
        let d = ex
            .describe_inputs(&input, 1, &cfg.model.layers)
            .expect("the network describes the input");
        let Some(row) = d.first().and_then(|d| d.row(0)) else { panic!("no descriptor") };
        all.extend(proj.apply(row).expect("the projection applies"));
    }
    let m =
        dejavu_index::MatRef::new(&all, images.len(), D).expect("the descriptors form a matrix");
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
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-test-client", p.prefix))
        .expect("the client connects");
    let mut up = p.up();
    let t = Instant::now();
    let mut closures = Vec::new();
    let mut acked = BTreeSet::new();
    let status = loop {
        let _ = client.wait(Duration::from_millis(200));
        closures.extend(client.closures().unwrap_or_default());
        for a in client.acks().unwrap_or_default() {
            if !(a.is_end_of_stream() || a.is_control()) {
                acked.insert(a.seq);
            }
        }
        if let Ok(Some(st)) = up.try_wait() {
            closures.extend(client.closures().unwrap_or_default());
            break st;
        }
        if t.elapsed() > Duration::from_secs(600) {
            let _ = up.kill();
            panic!("dejavu up did not finish within 600 s");
        }
    };
    let mut err = String::new();
    if let Some(mut e) = up.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    assert!(status.success(), "dejavu up: {status}\n{err}");
    assert_eq!(acked.len(), 222, "every frame acknowledged\n{err}");
    let got: Vec<(u64, u64)> = closures.iter().map(|c| (c.query_seq, c.match_seq)).collect();
    assert_eq!(got, want, "the closures of the projected descriptors, as offline");
    p.cleanup();
}
