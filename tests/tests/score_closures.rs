//! `scripts/score-closures.py`, the scorer of a live run's decisions (docs/RESULTS.md's live
//! tables): a `dejavu watch --json --all` stream of known decisions against a two-run manifest
//! written here gives the precision, recall, recall at 100 % precision and AP worked out by hand
//! below, the false closures binned by how far they are from a true match, and a malformed line
//! is refused naming the file and the line.

use std::path::Path;
use std::process::Command;

use dejavu_tests::repo_root;

/// Frames of each traversal of the test manifest.
const FRAMES: usize = 30;

/// A two-run manifest in `dir`: `FRAMES` reference and `FRAMES` query images (empty files: the
/// scorer counts them), query q matching reference q for q in 0..6 (lists ground truth), the
/// other queries without a loop, tolerance 1.
fn manifest(dir: &Path) -> std::path::PathBuf {
    for run in ["ref", "query"] {
        std::fs::create_dir_all(dir.join(run)).expect("an image folder");
        for i in 0..FRAMES {
            std::fs::write(dir.join(run).join(format!("{i:04}.png")), b"").expect("an image");
        }
    }
    let truth: String = (0..6).map(|q| format!("{q}: {q}\n")).collect();
    std::fs::write(dir.join("truth.txt"), truth).expect("the ground truth");
    let path = dir.join("m.toml");
    std::fs::write(
        &path,
        "name = \"t\"\nkind = \"two-run\"\nreference = \"ref\"\nquery = \"query\"\n\
         ground_truth = \"truth.txt\"\ntolerance = 1\n",
    )
    .expect("the manifest");
    path
}

/// One decision as `dejavu watch --json --all` prints it: query frame `q` of the query run
/// (stream seq FRAMES + q), reference frame `m`.
fn decision(q: usize, m: Option<usize>, confidence: f64, status: &str) -> String {
    let kind = if status == "accepted" { "closure" } else { "candidate" };
    let m = m.map_or("null".to_owned(), |m| m.to_string());
    format!(
        "{{\"kind\":\"{kind}\",\"matcher\":\"sequence\",\"query_seq\":{},\"match_seq\":{m},\
         \"distance\":0.5,\"confidence\":{confidence},\"log_expected_false\":null,\"status\":\"{status}\"}}\n",
        FRAMES + q
    )
}

fn score(run: &Path, manifest: &Path) -> (bool, String) {
    let out = Command::new("python3")
        .arg(repo_root().join("scripts/score-closures.py"))
        .arg(run)
        .arg("--manifest")
        .arg(manifest)
        .output()
        .expect("run python3 scripts/score-closures.py");
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

#[test]
fn a_runs_decisions_are_scored_as_worked_out_by_hand() {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let m = manifest(dir.path());
    let run = dir.path().join("run.jsonl");
    let lines = [
        decision(0, Some(0), 0.999, "accepted"),     // right
        decision(1, Some(2), 0.998, "accepted"),     // right within the tolerance
        decision(2, Some(7), 0.997, "accepted"),     // false, 5 frames off
        decision(4, Some(20), 0.996, "accepted"),    // false, 16 frames off
        decision(7, Some(3), 0.995, "accepted"),     // false: query 7 has no loop
        decision(3, Some(29), 0.994, "accepted"),    // false, 26 frames off
        decision(5, Some(5), 0.5, "low_confidence"), // right, ranked last
        decision(6, None, 0.0, "inside_exclusion_window"),
    ];
    std::fs::write(&run, lines.concat()).expect("the run");
    let (ok, text) = score(&run, &m);
    assert!(ok, "{text}");
    // 6 frames with a loop; 6 accepted, 2 right
    assert!(text.contains("6 frames with a true loop"), "{text}");
    assert!(
        text.contains("accepted closures: 6, correct 2: precision 0.333, recall 0.333"),
        "{text}"
    );
    assert!(
        text.contains(
            "false closures 4: 1 within 5 frames of a true match, 1 6-20 frames off, 1 farther, 1 at frames with no true loop"
        ),
        "{text}"
    );
    // ranked: right, right, 4 false, right: R@100P 2/6; AP 1/6 + 1/6 + 1/6 x 3/7 = 0.405
    assert!(text.contains("recall at 100 % precision 0.333 (2 of 6), AP 0.405"), "{text}");
}

#[test]
fn a_malformed_line_is_refused_naming_the_file_and_line() {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let m = manifest(dir.path());
    let run = dir.path().join("run.jsonl");
    std::fs::write(
        &run,
        format!("{}{{\"kind\": \"closure\",\n", decision(0, Some(0), 0.999, "accepted")),
    )
    .expect("the run");
    let (ok, text) = score(&run, &m);
    assert!(!ok, "{text}");
    assert!(text.contains(&format!("{} line 2", run.display())), "{text}");
}
