//! `dejavu describe` writes what numpy reads: one `.npz` entry per layer (named by the layer,
//! `/` included) holding an `images x dim` little-endian f32 matrix, and a `.npy` for one layer.
//! Runs the bundled SqueezeNet on two generated images; read back with ndarray-npy and, where
//! python3 with numpy is installed (CI; `DEJAVU_REQUIRE_DATA=1` makes its absence a failure),
//! with `numpy.load`.

use std::path::Path;
use std::process::Command;

use ndarray::Array2;
use ndarray_npy::{NpzReader, read_npy};

const LAYERS: [&str; 2] = ["pool10", "fire9/concat"];
const DIMS: [usize; 2] = [1000, 512 * 14 * 14];

/// A 64 x 48 binary PPM whose pixels depend on `seed`.
fn write_ppm(path: &Path, seed: u8) {
    let (w, h) = (64usize, 48usize);
    let mut bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
    for y in 0..h {
        for x in 0..w {
            let v = (x * 4 + y * 3) as u8;
            bytes.extend_from_slice(&[v ^ seed, v.wrapping_mul(seed | 1), (y * 5) as u8 ^ seed]);
        }
    }
    std::fs::write(path, bytes).expect("write test image");
}

fn describe(dir: &Path, layers: &[&str], out: &Path) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dejavu"));
    cmd.args(["describe", "--model", "squeezenet", "--threads", "1"]);
    for l in layers {
        cmd.args(["--layer", l]);
    }
    cmd.arg("--out").arg(out).arg(dir.join("images"));
    let run = cmd.output().expect("run dejavu describe");
    assert!(
        run.status.success(),
        "dejavu describe failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
}

fn assert_l2_normalised(m: &Array2<f32>, what: &str) {
    for (i, row) in m.rows().into_iter().enumerate() {
        let norm = row.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "{what} row {i}: norm {norm}");
    }
}

#[test]
fn npz_and_npy_hold_every_layer_as_an_images_by_dim_f32_matrix() {
    let dir = tempfile::tempdir().expect("temp dir");
    std::fs::create_dir(dir.path().join("images")).expect("images dir");
    write_ppm(&dir.path().join("images/a.ppm"), 0);
    write_ppm(&dir.path().join("images/b.ppm"), 0x5a);

    let npz_path = dir.path().join("d.npz");
    describe(dir.path(), &LAYERS, &npz_path);
    let mut npz = NpzReader::new(std::fs::File::open(&npz_path).expect("open npz")).expect("npz");
    let mut names = npz.names().expect("entry names");
    names.sort();
    assert_eq!(names, ["fire9/concat", "pool10"]);
    let mut mats = Vec::new();
    for (layer, dim) in LAYERS.iter().zip(DIMS) {
        let m: Array2<f32> = npz.by_name(layer).expect("layer entry");
        assert_eq!(m.dim(), (2, dim), "{layer}");
        assert_l2_normalised(&m, layer);
        assert_ne!(m.row(0), m.row(1), "{layer}: two different images, one descriptor");
        mats.push(m);
    }
    let list = std::fs::read_to_string(dir.path().join("d.images.txt")).expect("image list");
    assert!(list.lines().count() == 2 && list.contains("a.ppm") && list.contains("b.ppm"));

    // One layer to .npy: the same matrix as the .npz's entry.
    let npy_path = dir.path().join("p.npy");
    describe(dir.path(), &LAYERS[..1], &npy_path);
    let single: Array2<f32> = read_npy(&npy_path).expect("read npy");
    assert_eq!(single, mats[0]);

    let script = "import sys, numpy as np\n\
        z = np.load(sys.argv[1])\n\
        p = np.load(sys.argv[2])\n\
        print(sorted(z.files))\n\
        for k in sorted(z.files): print(k, z[k].dtype.str, z[k].shape)\n\
        print(p.dtype.str, p.shape, bool((p == z['pool10']).all()))\n\
        print(float(z['fire9/concat'][1, 7]))\n";
    let py = Command::new("python3")
        .args(["-c", script])
        .arg(&npz_path)
        .arg(&npy_path)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output();
    let py = match py {
        Ok(o) if o.status.success() => o,
        other => {
            let what = format!("python3 with numpy ({other:?})");
            assert!(
                std::env::var("DEJAVU_REQUIRE_DATA").as_deref() != Ok("1"),
                "DEJAVU_REQUIRE_DATA=1 and this test's requirement is missing: {what}"
            );
            println!("SKIP: {what} (DEJAVU_REQUIRE_DATA=1 makes this a failure)");
            return;
        }
    };
    let got = String::from_utf8_lossy(&py.stdout);
    let mut lines = got.lines();
    assert_eq!(lines.next(), Some("['fire9/concat', 'pool10']"));
    assert_eq!(lines.next(), Some("fire9/concat <f4 (2, 100352)"));
    assert_eq!(lines.next(), Some("pool10 <f4 (2, 1000)"));
    assert_eq!(lines.next(), Some("<f4 (2, 1000) True"));
    let v: f32 = lines.next().and_then(|l| l.parse().ok()).expect("a value");
    assert_eq!(v, mats[1][[1, 7]], "numpy reads the same value as ndarray-npy");
}
