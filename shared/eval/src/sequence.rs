//! Sequence matching in the evaluation: a dataset's distance rows, the online matcher
//! (`dejavu-sequence`) over them in frame order, its scoring, and the re-timed query variants
//! of the speed suite (every 2nd frame, every frame twice, random stops, random drops).

use dejavu_dataset::GroundTruth;
use dejavu_index::Neighbour;
use dejavu_sequence::{Decision, EitherMatcher, KeyframeRule, Lookahead, Params};
use ndarray::{Array2, ArrayView2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{EvalError, Result};
use crate::protocol::{DescriptorMatrix, Scores, TOP_K, mat_ref, score_with};

/// Seed of the speed suite's random variants.
pub const SPEED_SEED: u64 = 20121014;

/// Which rule decides a query: the paper's single-frame nearest neighbour under a distance
/// threshold, or the online sequence matcher with its self-calibrated decision.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Matcher {
    /// Nearest neighbour of the frame alone, ranked by distance.
    Single,
    /// `dejavu-sequence`, ranked by the expected number of chance matches.
    Sequence,
}

impl Matcher {
    /// Both, in report order.
    pub const ALL: [Matcher; 2] = [Matcher::Single, Matcher::Sequence];

    /// `single` or `sequence` (the `matcher` column of `results.csv`).
    pub fn name(self) -> &'static str {
        match self {
            Matcher::Single => "single",
            Matcher::Sequence => "sequence",
        }
    }
}

impl std::str::FromStr for Matcher {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim() {
            "single" => Ok(Matcher::Single),
            "sequence" => Ok(Matcher::Sequence),
            other => Err(format!("unknown matcher {other:?}: expected single or sequence")),
        }
    }
}

/// Which sequence matcher decides (`mapper.sequence_matcher`): the dense one over whole rows, or
/// the sparse one over each row's nearest places (here the exact top `SPARSE_CANDIDATES` of the
/// row, where the mapper at scale takes them from its approximate index).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Engine {
    /// `SequenceMatcher`.
    #[default]
    Dense,
    /// `SparseMatcher`.
    Sparse,
}

impl std::str::FromStr for Engine {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim() {
            "dense" => Ok(Engine::Dense),
            "sparse" => Ok(Engine::Sparse),
            other => Err(format!("unknown sequence matcher {other:?}: expected dense or sparse")),
        }
    }
}

impl Engine {
    /// A fresh matcher of this kind.
    fn start(self, params: &Params) -> std::result::Result<EitherMatcher, String> {
        match self {
            Engine::Dense => EitherMatcher::dense(*params),
            Engine::Sparse => EitherMatcher::sparse(*params),
        }
        .map_err(|e| e.to_string())
    }
}

/// A re-timing of the query traversal: new frame `i` shows original frame `order[i]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Speed {
    /// Every 2nd frame (twice the speed).
    Every2nd,
    /// Every frame twice (half the speed).
    Twice,
    /// Random stops: at each frame, with probability 1/50, the frame repeats 5-20 more times.
    Stops,
    /// 10 % of the frames dropped at random.
    Drops,
    /// The same drops, the matcher told each frame's gap (as a camera's capture times tell it:
    /// `SequenceMatcher::push_elapsed`).
    StampedDrops,
}

impl Speed {
    /// The suite, in report order.
    pub const ALL: [Speed; 5] =
        [Speed::Every2nd, Speed::Twice, Speed::Stops, Speed::Drops, Speed::StampedDrops];

    /// Its name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Speed::Every2nd => "every 2nd frame",
            Speed::Twice => "every frame twice",
            Speed::Stops => "stops of 5-20 frames",
            Speed::Drops => "10 % dropped",
            Speed::StampedDrops => "10 % dropped, stamped",
        }
    }

    /// The frames elapsed before each new frame of `order` ([`Speed::order`]) as the matcher is
    /// told them: the gaps in the original frames for [`Speed::StampedDrops`] (the first frame
    /// 1), else 1 for every frame (the other re-timings are the robot's own speed, which no
    /// capture time reveals).
    pub fn elapsed(self, order: &[usize]) -> Vec<u32> {
        match self {
            Speed::StampedDrops => std::iter::once(1)
                .chain(order.windows(2).map(|w| (w[1] - w[0]).max(1) as u32))
                .take(order.len())
                .collect(),
            _ => vec![1; order.len()],
        }
    }

    /// The original frame of each new frame, for a traversal of `n` frames (seeded).
    pub fn order(self, n: usize) -> Vec<usize> {
        let mut rng = ChaCha8Rng::seed_from_u64(SPEED_SEED);
        match self {
            Speed::Every2nd => (0..n).step_by(2).collect(),
            Speed::Twice => (0..n).flat_map(|i| [i, i]).collect(),
            Speed::Stops => {
                let mut out = Vec::with_capacity(n + n / 2);
                for i in 0..n {
                    out.push(i);
                    if rng.random_range(0..50) == 0 {
                        let extra = rng.random_range(5..=20);
                        out.extend(std::iter::repeat_n(i, extra));
                    }
                }
                out
            }
            Speed::Drops | Speed::StampedDrops => {
                (0..n).filter(|_| rng.random_range(0..10) != 0).collect()
            }
        }
    }
}

/// The distance rows of the queries from their full query × reference matrix: whole rows for two
/// runs; for a single run (`exclude_recent` given) frame `i`'s prefix of the frames
/// `j < i - exclude_recent`.
pub fn rows_of(full: ArrayView2<'_, f32>, exclude_recent: Option<usize>) -> Vec<Vec<f32>> {
    let n_refs = full.ncols();
    full.outer_iter()
        .enumerate()
        .map(|(i, row)| {
            let end = exclude_recent.map_or(n_refs, |ex| i.saturating_sub(ex).min(n_refs));
            row.iter().take(end).copied().collect()
        })
        .collect()
}

/// The full query × reference distance matrix.
pub fn full_matrix(
    what: &str,
    queries: &DescriptorMatrix,
    refs: &DescriptorMatrix,
) -> Result<Array2<f32>> {
    let (q, r) = (mat_ref(what, queries)?, mat_ref(what, refs)?);
    dejavu_index::distance_matrix(q, r)
        .map_err(|e| EvalError::Descriptors { what: what.to_string(), message: e.to_string() })
}

/// Runs the matcher over the rows in order. A single run (`single_run`: frame `i` is place `i`
/// of the later rows, as in [`rows_of`]) links each accepted closure's frame to its match, as
/// the mapper links a stored frame's ([`dejavu_sequence::SequenceMatcher::link`]).
/// [`keyframe_decisions`] with every place kept.
pub fn decisions(
    what: &str,
    engine: Engine,
    params: &Params,
    rows: &[Vec<f32>],
    single_run: bool,
) -> Result<Vec<Decision>> {
    keyframe_decisions(what, engine, params, (rows, &[]), &every_place(rows), single_run)
}

/// Every place of `rows` (and of a single run's frames) kept: `0..` the longest row or the
/// frames, whichever is more.
pub fn every_place(rows: &[Vec<f32>]) -> Vec<usize> {
    (0..rows.iter().map(Vec::len).max().unwrap_or(0).max(rows.len())).collect()
}

/// The places a traversal keeps under the keyframe rule (`dejavu_sequence::keyframes`, as the
/// mapper applies it): indices of the rows of `descriptors`, in order.
pub fn keyframes(rule: KeyframeRule, descriptors: ArrayView2<'_, f32>) -> Vec<usize> {
    let rows: Vec<Vec<f32>> = descriptors.outer_iter().map(|r| r.to_vec()).collect();
    dejavu_sequence::keyframes::select(rule, rows.iter().map(Vec::as_slice))
}

/// Rows restricted to the kept places (`kept`, increasing place indices): each row's values at
/// the kept places it has.
pub fn kept_rows(rows: &[Vec<f32>], kept: &[usize]) -> Vec<Vec<f32>> {
    rows.iter()
        .map(|r| kept.iter().take_while(|&&j| j < r.len()).map(|&j| r[j]).collect())
        .collect()
}

/// [`decisions`] over rows restricted to the kept places ([`kept_rows`]), their indices mapped
/// back to the original places. A single run (`single_run`: frame `i` is place `i`) feeds the
/// matcher the kept frames and decides the others without taking them in
/// (`SequenceMatcher::peek`), as the mapper does; two runs feed every query (only the
/// reference traversal is thinned). With `params.lookahead` each frame is decided that many
/// moving frames late ([`Lookahead`]), an accepted closure linking its places then. `elapsed`:
/// the frames elapsed before each row (`SequenceMatcher::push_elapsed`), or empty: 1 each.
pub fn keyframe_decisions(
    what: &str,
    engine: Engine,
    params: &Params,
    (rows, elapsed): (&[Vec<f32>], &[u32]),
    kept: &[usize],
    single_run: bool,
) -> Result<Vec<Decision>> {
    let err = |message: String| EvalError::Descriptors { what: what.to_string(), message };
    let mut m = engine.start(params).map_err(err)?;
    let mut lookahead = Lookahead::new(params);
    let mut distance = |&(i, _): &(usize, bool), place: usize| rows[i][place];
    let mut next = kept.iter().peekable();
    let mut out = Vec::with_capacity(rows.len());
    let mut done = Vec::new();
    let mut take = |m: &mut EitherMatcher, done: &mut Vec<((usize, bool), Decision)>| {
        for ((i, stored), mut d) in done.drain(..) {
            if let Some(c) = d.accepted().filter(|_| single_run && stored) {
                // the matcher's place of frame i is its position among the kept frames
                let at = kept.partition_point(|&k| k < i);
                m.link(at, c.index);
            }
            if let Some(c) = d.best.as_mut() {
                c.index = kept.get(c.index).copied().unwrap_or(c.index);
            }
            out.push(d);
        }
    };
    for (i, r) in rows.iter().enumerate() {
        let stored = !single_run || next.next_if(|&&k| k == i).is_some();
        let e = elapsed.get(i).copied().unwrap_or(1);
        let d = m.step_row(r, stored, e).map_err(|e| err(e.to_string()))?;
        lookahead.record_elapsed((i, stored), d, r.len(), (stored, e), &mut distance, &mut done);
        take(&mut m, &mut done);
    }
    lookahead.flush(&mut distance, &mut done);
    take(&mut m, &mut done);
    Ok(out)
}

/// [`single_from_rows`] over rows restricted to the kept places, indices mapped back.
pub fn keyframe_single(rows: &[Vec<f32>], kept: &[usize]) -> Vec<Vec<Neighbour>> {
    let mut lists = single_from_rows(rows);
    for n in lists.iter_mut().flatten() {
        n.index = kept.get(n.index).copied().unwrap_or(n.index);
    }
    lists
}

/// A matcher's result on one dataset: its scores (the PR curve swept over its ranking key) and,
/// for the sequence matcher, the precision and recall of its own accept rule.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    /// PR curve, AP, recall at 100 % precision, recall@K.
    pub scores: Scores,
    /// Precision and recall of the decisions as made (`Status::Accepted`), without any sweep.
    pub operating_point: Option<(f64, f64)>,
}

/// Scores sequence decisions against `truth` (already widened to the tolerance). The PR curve
/// sweeps the matcher's ranking key, as the single-frame curve sweeps the distance: every query
/// with a best candidate is ranked by its expected number of chance matches (lowest first),
/// whatever its status; the accept rule as configured (confidence and recent support) is the
/// operating point, reported beside it.
pub fn score_decisions(
    truth: &GroundTruth,
    exclude_recent: Option<usize>,
    decisions: &[Decision],
) -> Outcome {
    let lists: Vec<Vec<Neighbour>> = decisions
        .iter()
        .map(|d| {
            d.best
                .map(|c| Neighbour { index: c.index, distance: c.log_expected_false as f32 })
                .into_iter()
                .collect()
        })
        .collect();
    let scores = score_with(truth, exclude_recent, &lists);
    let (mut accepted, mut correct) = (0usize, 0usize);
    for (q, d) in decisions.iter().enumerate() {
        if let Some(c) = d.accepted() {
            accepted += 1;
            correct += usize::from(truth.is_match(q, c.index));
        }
    }
    let precision = if accepted == 0 { 1.0 } else { correct as f64 / accepted as f64 };
    let recall = if scores.positives == 0 { 0.0 } else { correct as f64 / scores.positives as f64 };
    Outcome { scores, operating_point: Some((precision, recall)) }
}

/// Single-frame neighbour lists from distance rows (the `TOP_K` smallest of each row, ties by
/// lower index): the paper's rule on re-timed traversals.
pub fn single_from_rows(rows: &[Vec<f32>]) -> Vec<Vec<Neighbour>> {
    rows.iter()
        .map(|row| {
            let mut all: Vec<Neighbour> = row
                .iter()
                .enumerate()
                .map(|(index, &distance)| Neighbour { index, distance })
                .collect();
            all.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.index.cmp(&b.index)));
            all.truncate(TOP_K);
            all
        })
        .collect()
}

/// The data of one speed variant: re-timed rows and truth. Two-run (`exclude_recent` None):
/// the queries are re-timed against the same references. Single run: the whole traversal is
/// re-timed, so the places it may match are re-timed too. `full` is the original query ×
/// reference distance matrix, `truth` the original truth already widened to the tolerance.
pub fn retimed(
    full: ArrayView2<'_, f32>,
    truth: &GroundTruth,
    exclude_recent: Option<usize>,
    order: &[usize],
) -> (Vec<Vec<f32>>, GroundTruth) {
    match exclude_recent {
        None => {
            let rows = order.iter().map(|&o| full.row(o).to_vec()).collect();
            let matches = order.iter().map(|&o| truth.matches[o].clone()).collect();
            (rows, GroundTruth { matches, n_refs: full.ncols() })
        }
        Some(ex) => {
            let rows = (0..order.len())
                .map(|i| {
                    let o = order[i];
                    order[..i.saturating_sub(ex)].iter().map(|&p| full[[o, p]]).collect()
                })
                .collect();
            let matches = order
                .iter()
                .map(|&o| {
                    (0..order.len() as u32)
                        .filter(|&j| {
                            truth.matches[o].binary_search(&(order[j as usize] as u32)).is_ok()
                        })
                        .collect()
                })
                .collect();
            (rows, GroundTruth { matches, n_refs: order.len() })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sparse_engine_closes_a_traversal_as_the_dense_one_does() {
        // 120 query frames against 400 places, frame t at place 100 + t
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let rows: Vec<Vec<f32>> = (0..120)
            .map(|t| {
                (0..400)
                    .map(|j: usize| {
                        let noise: f32 = rng.random_range(0.0..0.3);
                        if j.abs_diff(100 + t) <= 1 { 0.75 + noise } else { 0.9 + noise }
                    })
                    .collect()
            })
            .collect();
        let params = Params::default();
        let run = |engine| decisions("synthetic", engine, &params, &rows, false).expect("run");
        let (dense, sparse) = (run(Engine::Dense), run(Engine::Sparse));
        let right = |d: &[Decision]| {
            let ok = |d: &&Decision| {
                d.accepted().is_some_and(|c| c.index.abs_diff(100 + d.frame as usize) <= 2)
            };
            d.iter().filter(ok).count()
        };
        let wrong = |d: &[Decision]| d.iter().filter(|d| d.accepted().is_some()).count() - right(d);
        assert_eq!((wrong(&dense), wrong(&sparse)), (0, 0), "false closures");
        assert!(right(&dense) >= 100, "dense closes {}", right(&dense));
        assert!(
            right(&sparse) * 10 >= right(&dense) * 9,
            "sparse {} of {}",
            right(&sparse),
            right(&dense)
        );
        assert_eq!("sparse".parse::<Engine>(), Ok(Engine::Sparse));
        assert!("hnsw".parse::<Engine>().is_err());
    }

    #[test]
    fn speed_orders_have_the_promised_shapes() {
        assert_eq!(Speed::Every2nd.order(5), vec![0, 2, 4]);
        assert_eq!(Speed::Twice.order(3), vec![0, 0, 1, 1, 2, 2]);
        let stops = Speed::Stops.order(1000);
        assert!(stops.len() > 1000 && stops.windows(2).all(|w| w[0] <= w[1]));
        let drops = Speed::Drops.order(1000);
        assert!((850..950).contains(&drops.len()), "{}", drops.len());
        assert_eq!(Speed::Drops.order(1000), drops, "seeded");
        // the stamped drops are the same drops, told their gaps; no other re-timing is
        let stamped = Speed::StampedDrops.order(1000);
        assert_eq!(stamped, drops);
        let elapsed = Speed::StampedDrops.elapsed(&stamped);
        assert_eq!(elapsed[0], 1);
        for (i, w) in stamped.windows(2).enumerate() {
            assert_eq!(elapsed[i + 1] as usize, w[1] - w[0], "frame {}", i + 1);
        }
        assert!(elapsed.iter().any(|&e| e > 1));
        assert!(Speed::Drops.elapsed(&drops).iter().all(|&e| e == 1));
        assert!(Speed::Every2nd.elapsed(&Speed::Every2nd.order(9)).iter().all(|&e| e == 1));
    }

    #[test]
    fn a_retimed_single_run_keeps_truth_and_the_exclusion_window() {
        // 4 frames; frame 3 matches frame 0. Re-timed twice: 0 0 1 1 2 2 3 3, exclusion 1.
        let truth = GroundTruth { matches: vec![vec![], vec![], vec![], vec![0]], n_refs: 4 };
        let full = Array2::from_shape_fn((4, 4), |(i, j)| (i * 4 + j) as f32);
        let order = Speed::Twice.order(4);
        let (rows, t) = retimed(full.view(), &truth, Some(1), &order);
        assert_eq!(rows[6].len(), 5); // frames 0..5 of the re-timed stream
        assert_eq!(rows[6][2], full[[3, 1]]);
        assert_eq!(t.matches[6], vec![0, 1]);
        assert!(t.matches[5].is_empty());
    }

    #[test]
    fn keyframes_drop_repeated_places_and_map_indices_back() {
        // 6 places, place 2 repeated three more times: 0 1 2 2 2 2 3 4 5
        let base = Array2::from_shape_fn((6, 8), |(i, j)| if i == j { 1.0 } else { 0.0 });
        let order = [0usize, 1, 2, 2, 2, 2, 3, 4, 5];
        let d = Array2::from_shape_fn((9, 8), |(i, j)| base[[order[i], j]]);
        let kept = keyframes(KeyframeRule::Auto, d.view());
        assert_eq!(kept, vec![0, 1, 2, 6, 7, 8]);
        assert_eq!(keyframes(KeyframeRule::Off, d.view()).len(), 9);
        let rows = vec![vec![0.5, 0.1, 0.9, 0.8, 0.7, 0.6, 0.4, 0.3, 0.2]];
        let k = kept_rows(&rows, &kept);
        assert_eq!(k, vec![vec![0.5, 0.1, 0.9, 0.4, 0.3, 0.2]]);
        assert_eq!(keyframe_single(&k, &kept)[0][0].index, 1);
        assert_eq!(keyframe_single(&k, &kept)[0][1].index, 8, "0.2 at kept place 5 = frame 8");
        let short = kept_rows(&[vec![0.5, 0.1, 0.9, 0.8]], &kept);
        assert_eq!(short, vec![vec![0.5, 0.1, 0.9]], "a single run's prefix");
    }

    #[test]
    fn matcher_names_parse() {
        for m in Matcher::ALL {
            assert_eq!(m.name().parse::<Matcher>(), Ok(m));
        }
        assert!("both".parse::<Matcher>().is_err());
    }
}
