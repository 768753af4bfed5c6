//! `dejavu eval --decisions` on real data: SqueezeNet pool5 on Corridor (../shared), the
//! sequence matcher with the speed suite. Every evaluated traversal has one explained decision
//! per query frame, the explained decisions agree with the scored operating point, a re-timed
//! traversal names each query's recorded frame, and `decisions.csv` holds them all. Skips with a
//! printed reason when the data or weights are absent (fails under `DEJAVU_REQUIRE_DATA=1`).

mod common;

use common::{data_root, options, workspace};
use dejavu_dataset::test_support::missing;
use dejavu_eval::describers::CnnDescriber;
use dejavu_eval::run::{self, Describer};
use dejavu_eval::sequence::{Matcher, Speed};
use dejavu_eval::{Dataset, Manifest};

#[test]
fn every_sequence_decision_is_explained_and_agrees_with_the_scores() {
    let root = data_root();
    if !root.join("vprbench_corridor/query").is_dir() {
        missing(&format!("Corridor not found under {} (set DEJAVU_DATA_ROOT)", root.display()));
        return;
    }
    let search = dejavu_net::SearchPath::standard(&[], "test");
    let model = dejavu_net::load_model("squeezenet", &search).expect("the bundled model loads");
    let manifest = Manifest::load(&workspace().join("configs/datasets/corridor.toml"), Some(&root))
        .expect("the manifest loads");
    let dataset = Dataset::open(&manifest).expect("the dataset opens");
    let queries = dataset.queries.len();
    let backend = dejavu_engine::CpuBackend::new(&model, 0).expect("the CPU backend builds");
    let extractor = dejavu_engine::Extractor::new(model, Box::new(backend));
    let d = CnnDescriber::new(extractor, vec!["pool5".into()], 8).expect("the describer builds");
    let mut describers: Vec<Box<dyn Describer>> = vec![Box::new(d)];
    let cache_dir = tempfile::tempdir().expect("tempdir");
    let opts = run::Options {
        speed: true,
        decisions: true,
        ..options(cache_dir.path(), vec![Matcher::Sequence])
    };
    let eval = run::evaluate(&[dataset], &mut describers, &opts).expect("the evaluation runs");

    // the traversal at its own speed, then each re-timing
    assert_eq!(eval.decisions.len(), 1 + Speed::ALL.len());
    assert_eq!(eval.decisions[0].rows.len(), queries);
    for (t, v) in eval.decisions[1..].iter().zip(Speed::ALL) {
        let order = v.order(queries);
        assert_eq!(t.rows.len(), order.len(), "{}", t.pairing);
        let frames: Vec<usize> = t.rows.iter().map(|r| r.frame).collect();
        assert_eq!(frames, order, "{}: each query names its recorded frame", t.pairing);
    }
    for t in &eval.decisions {
        let row = eval
            .rows
            .iter()
            .find(|r| r.pairing == t.pairing && r.matcher == "sequence")
            .unwrap_or_else(|| panic!("no result row for {}", t.pairing));
        let accepted: Vec<_> = t.rows.iter().filter(|r| r.decision.accepted().is_some()).collect();
        let correct = accepted.iter().filter(|r| r.correct).count();
        let (precision, _) = row.operating_point.expect("the sequence row has its operating point");
        assert!(!accepted.is_empty(), "{}: closures accepted", t.pairing);
        assert!(
            (correct as f64 / accepted.len() as f64 - precision).abs() < 1e-9,
            "{}: {correct} of {} accepted right, precision {precision}",
            t.pairing,
            accepted.len()
        );
        assert!(t.rows.iter().all(|r| r.correct == (r.miss == Some(0))), "{}", t.pairing);
    }
    // Corridor's first query frames are its known wrong answers (docs/RESULTS.md): the query run
    // begins about where the reference saw place 7, ahead of the truth's same index
    let first = &eval.decisions[0].rows[0];
    assert!(!first.correct && first.miss.is_some_and(|m| m > 0), "{first:?}");

    let out = tempfile::tempdir().expect("tempdir");
    let dir = out.path().join("eval");
    let files = dejavu_eval::output::write_outputs(&dir, &eval, &Default::default())
        .expect("the outputs are written");
    assert!(files.iter().any(|f| f.ends_with("decisions.csv")), "{files:?}");
    let csv = std::fs::read_to_string(dir.join("decisions.csv")).expect("decisions.csv");
    let rows: usize = eval.decisions.iter().map(|t| t.rows.len()).sum();
    assert_eq!(csv.lines().count(), 1 + rows);
    assert_eq!(csv.lines().next(), Some(dejavu_eval::decisions::CSV_HEADER));
}
