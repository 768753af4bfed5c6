//! Every sequence decision of an evaluation, explained: which place each query frame was given,
//! whether the ground truth counts it right, how far outside the truth it fell, and the
//! matcher's reasons (status, confidence, velocity, line length). `dejavu eval --decisions`
//! writes them to `decisions.csv`, one line per query frame of every evaluated traversal, so a
//! wrong answer can be traced to its line without a patched build (docs/algorithms/evaluation.md,
//! "Decisions").

use std::fmt::Write as _;

use dejavu_dataset::GroundTruth;
use dejavu_sequence::Decision;

/// One query frame's decision and how it scored.
#[derive(Clone, Debug, PartialEq)]
pub struct Explained {
    /// The query's index in the evaluated traversal (a re-timed one for the speed suite).
    pub query: usize,
    /// The query's frame in the traversal as recorded (the speed suite's re-timing undone).
    pub frame: usize,
    /// The decision.
    pub decision: Decision,
    /// Whether the truth (at the row's tolerance) has the decided place.
    pub correct: bool,
    /// The decided place minus the nearest place the truth counts as right: 0 when right,
    /// negative behind it, positive ahead; `None` when the query has no true match or no place.
    pub miss: Option<i64>,
}

/// The decisions of one evaluated traversal (a pairing, or one of its re-timings) for one
/// descriptor.
#[derive(Clone, Debug, PartialEq)]
pub struct DecisionTable {
    /// The manifest's `name`.
    pub dataset: String,
    /// The pairing label, with its tolerance and variant (` [speed: ...]`).
    pub pairing: String,
    /// The describer's model (empty for a hand-crafted descriptor).
    pub model: String,
    /// The layer (or the hand-crafted method).
    pub layer: String,
    /// One row per query frame, in order.
    pub rows: Vec<Explained>,
}

/// Scores each decision against `truth`; `frames[q]` is query q's recorded frame (`None`: the
/// identity).
pub fn explain(
    truth: &GroundTruth,
    decisions: &[Decision],
    frames: Option<&[usize]>,
) -> Vec<Explained> {
    decisions
        .iter()
        .enumerate()
        .map(|(q, d)| {
            let matches = truth.matches.get(q).map(Vec::as_slice).unwrap_or_default();
            let place = d.best.map(|c| c.index as i64);
            let miss = place.and_then(|p| {
                matches.iter().map(|&m| p - i64::from(m)).min_by_key(|off| (off.abs(), *off))
            });
            Explained {
                query: q,
                frame: frames.and_then(|f| f.get(q).copied()).unwrap_or(q),
                decision: *d,
                correct: miss == Some(0),
                miss,
            }
        })
        .collect()
}

/// The header of `decisions.csv`.
pub const CSV_HEADER: &str = "dataset,pairing,model,layer,query,frame,place,correct,miss,status,\
                              confidence,log_expected_false,distance,z,support_z,velocity,length,stationary";

/// `decisions.csv`: the header and one line per query frame of every table. A frame with no
/// place (a single run's first frames) has its place and scores empty.
pub fn to_csv(tables: &[DecisionTable]) -> String {
    let mut out = String::from(CSV_HEADER);
    out.push('\n');
    for t in tables {
        let head =
            [&t.dataset, &t.pairing, &t.model, &t.layer].map(|s| crate::report::csv_field(s));
        for r in &t.rows {
            let d = &r.decision;
            let _ = write!(out, "{},{},{}", head.join(","), r.query, r.frame);
            match d.best {
                Some(c) => {
                    let _ = write!(
                        out,
                        ",{},{},{},{},{:.6},{:.3},{:.6},{:.3},{:.3},{},{}",
                        c.index,
                        r.correct,
                        r.miss.map_or(String::new(), |m| m.to_string()),
                        d.status.name(),
                        c.confidence,
                        c.log_expected_false,
                        c.distance,
                        c.z,
                        c.support_z,
                        c.velocity,
                        c.length,
                    );
                }
                None => {
                    let _ = write!(out, ",,false,,{},,,,,,,", d.status.name());
                }
            }
            let _ = writeln!(out, ",{}", d.stationary);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_sequence::{Candidate, Status};

    fn decision(frame: u64, index: Option<usize>) -> Decision {
        Decision {
            frame,
            status: if index.is_some() { Status::Accepted } else { Status::TooFewCandidates },
            best: index.map(|index| Candidate {
                index,
                distance: 0.5,
                score: -1.0,
                z: 4.0,
                log_expected_false: -12.0,
                confidence: 0.999,
                support_z: 3.0,
                velocity: 1.125,
                length: 30,
            }),
            stationary: false,
        }
    }

    #[test]
    fn a_decision_outside_the_truth_says_how_far_and_on_which_side() {
        let truth = GroundTruth {
            matches: vec![vec![8, 9, 10], vec![8, 9, 10], vec![8, 9, 10], vec![], vec![3]],
            n_refs: 20,
        };
        let d = [
            decision(0, Some(9)),
            decision(1, Some(5)),
            decision(2, Some(12)),
            decision(3, Some(4)),
            decision(4, None),
        ];
        let rows = explain(&truth, &d, Some(&[10, 11, 13, 14, 15]));
        let got: Vec<(usize, bool, Option<i64>)> =
            rows.iter().map(|r| (r.frame, r.correct, r.miss)).collect();
        assert_eq!(
            got,
            vec![
                (10, true, Some(0)),
                (11, false, Some(-3)),
                (13, false, Some(2)),
                (14, false, None),
                (15, false, None)
            ]
        );
    }

    #[test]
    fn the_csv_has_a_line_per_frame_with_the_matchers_reasons() {
        let truth = GroundTruth { matches: vec![vec![2], vec![]], n_refs: 5 };
        let rows = explain(&truth, &[decision(0, Some(1)), decision(1, None)], None);
        let t = DecisionTable {
            dataset: "d".into(),
            pairing: "a->b tol2 [speed: 10 % dropped]".into(),
            model: "squeezenet".into(),
            layer: "pool5".into(),
            rows,
        };
        let csv = to_csv(&[t]);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], CSV_HEADER);
        let cols = CSV_HEADER.split(',').count();
        assert!(lines[1..].iter().all(|l| l.split(',').count() == cols), "{csv}");
        assert_eq!(
            lines[1],
            "d,a->b tol2 [speed: 10 % dropped],squeezenet,pool5,0,0,1,false,-1,accepted,\
             0.999000,-12.000,0.500000,4.000,3.000,1.125,30,false"
        );
        assert_eq!(
            lines[2],
            "d,a->b tol2 [speed: 10 % dropped],squeezenet,pool5,1,1,,false,,too_few_candidates,,,,,,,,false"
        );
        assert_eq!(lines.len(), 3);
    }
}
