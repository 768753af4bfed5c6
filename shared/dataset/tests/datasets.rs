//! The shipped manifests and ground-truth loaders on the real data in `../shared/datasets`
//! (skipped with a printed reason when it is absent, failed under `DEJAVU_REQUIRE_DATA=1`), and
//! the bad-input errors.

use std::path::{Path, PathBuf};

use dejavu_dataset::groundtruth::{GroundTruth, read_mat};
use dejavu_dataset::manifest::Stride;
use dejavu_dataset::test_support::missing;
use dejavu_dataset::{Dataset, Kind, Manifest};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn data_root() -> Option<PathBuf> {
    let p = std::env::var_os("DEJAVU_DATA_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join("../shared/datasets"));
    if p.is_dir() {
        Some(p)
    } else {
        missing(&format!("no dataset folder at {} (set DEJAVU_DATA_ROOT)", p.display()));
        None
    }
}

fn manifest(name: &str, root: &Path) -> Manifest {
    let path = workspace().join("configs/datasets").join(name);
    Manifest::load(&path, Some(root)).expect("the manifest loads")
}

#[test]
fn shipped_manifests_parse() {
    let root = Path::new("/nonexistent-root");
    for entry in std::fs::read_dir(workspace().join("configs/datasets")).expect("configs/datasets")
    {
        let path = entry.expect("entry").path();
        if path.extension().is_some_and(|e| e == "toml") {
            Manifest::load(&path, Some(root)).expect("the manifest loads");
        }
    }
}

#[test]
fn lip6_outdoor_opens_and_mat_agrees_with_pairs() {
    let Some(root) = data_root() else { return };
    let d = Dataset::open(&manifest("lip6_outdoor.toml", &root)).expect("the dataset opens");
    assert_eq!(d.kind(), Kind::SingleRun);
    assert_eq!(d.queries.len(), 1063);
    assert_eq!(d.truth.ones(), 3704);
    assert_eq!(d.truth.queries_with_loop(), 603);
    assert_eq!(d.truth.matches[460], vec![0, 1, 2]);
    let mat = GroundTruth::load_file(
        &root.join("lip6_outdoor/Lip6OutdoorGroundTruth.mat"),
        None,
        Some("truth"),
        Kind::SingleRun,
        1063,
        1063,
    )
    .expect("the .mat ground truth loads");
    assert_eq!(mat, d.truth);
}

#[test]
fn gardens_point_pairings_open() {
    let Some(root) = data_root() else { return };
    for (file, pairing) in [
        ("gardens_point_day_left-day_right.toml", "day_left->day_right"),
        ("gardens_point_day_right-night_right.toml", "day_right->night_right"),
        ("gardens_point_day_left-night_right.toml", "day_left->night_right"),
    ] {
        let m = manifest(file, &root);
        assert_eq!(m.pairing, pairing);
        assert_eq!((m.tolerance, m.extra_tolerances.as_slice()), (2, &[3][..]));
        let d = Dataset::open(&m).expect("the dataset opens");
        assert_eq!((d.queries.len(), d.references.len()), (200, 200));
        let t2 = d.truth.with_tolerance(2);
        assert_eq!(t2.matches[0], vec![0, 1, 2]);
        assert_eq!(t2.matches[100], vec![98, 99, 100, 101, 102]);
        assert_eq!(t2.matches[199], vec![197, 198, 199]);
        // Agrees with the shipped ±2 list (third column of ground_truth.txt).
        let text = std::fs::read_to_string(root.join("gardens_point_walking/ground_truth.txt"))
            .expect("gt");
        for line in text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
            let cols: Vec<&str> = line.split_whitespace().collect();
            let q: usize = cols[0].parse().expect("q");
            let tol: Vec<u32> = cols[2].split(',').map(|v| v.parse().expect("r")).collect();
            assert_eq!(t2.matches[q], tol, "query {q}");
        }
    }
}

#[test]
fn corridor_opens() {
    let Some(root) = data_root() else { return };
    let d = Dataset::open(&manifest("corridor.toml", &root)).expect("the dataset opens");
    assert_eq!((d.queries.len(), d.references.len()), (111, 111));
    assert_eq!(d.truth.matches[0], vec![0, 1, 2]);
    assert_eq!(d.truth.matches[1], vec![0, 1, 2, 3]);
    assert_eq!(d.truth.matches[50], vec![48, 49, 50, 51, 52]);
    assert_eq!(d.truth.queries_with_loop(), 111);
}

#[test]
fn new_college_matrix_shape_and_interleave() {
    let Some(root) = data_root() else { return };
    let path = root.join("lcd_groundtruth_only/NewCollegeGroundTruth.mat");
    let m = read_mat(&path, Some("truth")).expect("the .mat file reads");
    assert_eq!((m.rows, m.cols, m.ones.len()), (2146, 2146, 14832));
    assert!(m.ones.iter().all(|&(i, j)| i > j), "strictly lower-triangular");
    let full = GroundTruth::load_file(&path, None, Some("truth"), Kind::SingleRun, 2146, 2146)
        .expect("gt");
    let even = full.select(Stride { stride: 2, offset: 0 });
    assert_eq!((even.n_queries(), even.ones(), even.queries_with_loop()), (1073, 3541, 413));
    let odd = full.select(Stride { stride: 2, offset: 1 });
    assert_eq!((odd.n_queries(), odd.ones()), (1073, 3543));
    // The wrong image count is reported with the matrix shape.
    let e =
        GroundTruth::load_file(&path, None, None, Kind::SingleRun, 1073, 1073).expect_err("size");
    assert!(e.to_string().contains("2146x2146") && e.to_string().contains("1073"), "{e}");
}

#[test]
fn city_centre_and_lip6_indoor_matrices() {
    let Some(root) = data_root() else { return };
    let m = read_mat(&root.join("lcd_groundtruth_only/city_GT_final.mat"), Some("GT"))
        .expect("the .mat file reads");
    assert_eq!((m.rows, m.cols, m.ones.len()), (1237, 1237, 8321));
    let rows: std::collections::BTreeSet<usize> = m.ones.iter().map(|p| p.0).collect();
    assert_eq!(rows.len(), 551);
    assert_eq!(m.ones.iter().map(|&(i, j)| i - j).min(), Some(509));
    let m = read_mat(&root.join("lcd_groundtruth_only/Lip6IndoorGroundTruth.mat"), None)
        .expect("the .mat file reads");
    assert_eq!((m.variable.as_str(), m.rows, m.cols, m.ones.len()), ("truth", 388, 388, 884));
    let e = read_mat(&root.join("lcd_groundtruth_only/city_GT_final.mat"), Some("truth"))
        .expect_err("no such variable");
    assert!(e.to_string().contains("GT"), "{e}");
}

/// A tiny single-run dataset of real PNG files in a temporary folder.
fn tiny_run(dir: &Path, n: usize, pairs: &str) -> PathBuf {
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).expect("mkdir");
    for i in 0..n {
        image::RgbImage::from_pixel(8, 8, image::Rgb([i as u8, 0, 0]))
            .save(frames.join(format!("f{i:03}.png")))
            .expect("png");
    }
    std::fs::write(dir.join("pairs.txt"), pairs).expect("pairs");
    let m = dir.join("run.toml");
    std::fs::write(
        &m,
        "name = \"tiny\"\nkind = \"single-run\"\nimages = \"frames\"\nground_truth = \"pairs.txt\"\nexclude_recent = 1\n",
    )
    .expect("manifest");
    m
}

#[test]
fn bad_input_errors_name_the_problem() {
    let dir = tempfile::tempdir().expect("tempdir");
    let m = tiny_run(dir.path(), 5, "# i j\n3 0\n4 1\n");
    let d = Dataset::open(&Manifest::load(&m, None).expect("manifest")).expect("open");
    assert_eq!(d.truth.ones(), 2);

    // Index out of range in the pairs file: file and line.
    std::fs::write(dir.path().join("pairs.txt"), "3 0\n\n9 1\n").expect("pairs");
    let e = Dataset::open(&Manifest::load(&m, None).expect("manifest")).expect_err("range");
    let msg = e.to_string();
    assert!(
        msg.contains("pairs.txt line 3")
            && msg.contains("index 9 out of range")
            && msg.contains("5 images"),
        "{msg}"
    );

    // An image the ground truth names is missing: the numbering gap is reported.
    std::fs::write(dir.path().join("pairs.txt"), "3 0\n").expect("pairs");
    std::fs::remove_file(dir.path().join("frames/f002.png")).expect("rm");
    let e = Dataset::open(&Manifest::load(&m, None).expect("manifest")).expect_err("gap");
    assert!(e.to_string().contains("frame 2 is missing"), "{e}");

    // Empty folder.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).expect("mkdir");
    std::fs::write(empty.join("notes.txt"), "not an image").expect("txt");
    let e = dejavu_dataset::list_images(&empty).expect_err("empty");
    assert!(e.to_string().contains("no images") && e.to_string().contains("empty"), "{e}");

    // Missing folder and missing ground-truth file.
    let e = dejavu_dataset::list_images(&dir.path().join("nope")).expect_err("missing");
    assert!(e.to_string().contains("nope"), "{e}");

    // Malformed manifest: the file and the key.
    std::fs::write(&m, "name = \"tiny\"\nkind = \"single-run\"\nimages = \"frames\"\nground_truth = 3\nexclude_recent = 1\n")
        .expect("manifest");
    let e = Manifest::load(&m, None).expect_err("malformed");
    assert!(e.to_string().contains("run.toml") && e.to_string().contains("ground_truth"), "{e}");
}
