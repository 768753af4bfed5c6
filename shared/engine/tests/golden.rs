//! The real pretrained networks against the golden outputs in `../shared/models/*/golden`
//! (an independent numpy implementation): the preprocessed cat image in, an intermediate blob
//! and `prob` out, each to <= 1e-4 relative L2 error. Skips, saying so, when `../shared` is absent.

mod common;

use common::shared_models;

use dejavu_engine::{Backend, CpuBackend};
use dejavu_net::registry::{SearchPath, load_model};

fn read_npy(path: &std::path::Path) -> (Vec<u64>, Vec<f32>) {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let npy = npyz::NpyFile::new(std::io::BufReader::new(f))
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let shape = npy.shape().to_vec();
    let data = npy.into_vec::<f32>().unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (shape, data)
}

fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den).sqrt()
}

fn check_golden(model_name: &str, folder: &str, tap: &str, tap_file: &str) {
    let Some(models) = shared_models() else { return };
    let model = load_model(model_name, &SearchPath::only(std::slice::from_ref(&models)))
        .expect("load model");
    assert!(model.is_pretrained(), "{model_name}: weights not found, got {}", model.source);
    let golden = models.join(folder).join("golden");
    let (ishape, input) = read_npy(&golden.join("cat_input_bgr_meansub.npy"));
    assert_eq!(
        ishape.iter().product::<u64>() as usize,
        3 * model.preprocess.input_w * model.preprocess.input_h,
        "input shape {ishape:?}"
    );
    let (_, want_mid) = read_npy(&golden.join(tap_file));
    let (_, want_prob) = read_npy(&golden.join("cat_prob.npy"));
    for threads in [1, 2] {
        let mut be = CpuBackend::new(&model, threads).expect("plan");
        let out = be.forward(&input, 1, &[tap, "prob"]).expect("forward");
        let e_mid = rel_err(&out[0], &want_mid);
        let e_prob = rel_err(&out[1], &want_prob);
        println!(
            "{model_name} ({threads} threads): {tap} rel err {e_mid:.2e}, prob rel err {e_prob:.2e}"
        );
        assert!(e_mid <= 1e-4, "{model_name} {tap}: relative L2 error {e_mid}");
        assert!(e_prob <= 1e-4, "{model_name} prob: relative L2 error {e_prob}");
    }
    // A batch of 3 copies gives three identical rows equal to the single result.
    let mut be = CpuBackend::new(&model, 2).expect("plan");
    let three: Vec<f32> = input.iter().chain(&input).chain(&input).copied().collect();
    let out = be.forward(&three, 3, &["prob"]).expect("batch forward");
    let single = be.forward(&input, 1, &["prob"]).expect("forward");
    for row in out[0].chunks_exact(single[0].len()) {
        let e = rel_err(row, &single[0]);
        assert!(e < 1e-5, "{model_name}: batch row differs from single by {e}");
    }
}

#[test]
fn squeezenet_reproduces_golden() {
    check_golden("squeezenet", "squeezenet_v1.1_imagenet", "pool10", "cat_pool10.npy");
}

#[test]
fn googlenet_reproduces_golden() {
    check_golden("googlenet", "bvlc_googlenet_imagenet", "pool5/7x7_s1", "cat_pool5_7x7_s1.npy");
}
