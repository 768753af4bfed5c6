//! The matching protocol of the paper and its scoring: each query's nearest neighbours by
//! Euclidean distance on L2-normalised descriptors (exact, batched as a matrix product by
//! `dejavu-index`) - single-run among frames earlier than `i - exclude_recent`, two-run among
//! all references - then PR curve, AP, recall at 100 % precision and recall@1/5/10.

use dejavu_dataset::manifest::Layout;
use dejavu_dataset::{Dataset, GroundTruth};
use dejavu_index::{MatRef, Neighbour};
use ndarray::Array2;

use crate::error::{EvalError, Result};
use crate::metrics::{PrCurve, recall_at_k};

/// Neighbours kept per query (enough for recall@10).
pub const TOP_K: usize = 10;

/// Summary of one (dataset, pairing, descriptor) evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    /// The precision-recall curve over the distance threshold.
    pub curve: PrCurve,
    /// Non-interpolated average precision.
    pub ap: f64,
    /// The highest recall at which precision is still 100 %.
    pub recall_at_100p: f64,
    /// Fraction of positive queries whose nearest neighbour is a true reference.
    pub recall_at_1: f64,
    /// Fraction of positive queries with a true reference among the 5 nearest.
    pub recall_at_5: f64,
    /// Fraction of positive queries with a true reference among the 10 nearest.
    pub recall_at_10: f64,
    /// Queries that had at least one allowed reference.
    pub matched_queries: usize,
    /// Queries with a true allowed reference (the recall denominator).
    pub positives: usize,
}

/// A descriptor matrix: one row per image (`images x dim`), rows L2-normalised. The search
/// takes it as it is when in standard layout (as every matrix this crate builds is).
pub type DescriptorMatrix = Array2<f32>;

/// `m` as the index's validated matrix (no copy).
pub(crate) fn mat_ref<'a>(what: &str, m: &'a DescriptorMatrix) -> Result<MatRef<'a>> {
    MatRef::try_from(m.view())
        .map_err(|e| EvalError::Descriptors { what: what.to_string(), message: e.to_string() })
}

/// `m`'s values, row-major: borrowed, copied only for a matrix not in standard layout.
pub(crate) fn values(m: &DescriptorMatrix) -> std::borrow::Cow<'_, [f32]> {
    match m.as_slice() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(m.iter().copied().collect()),
    }
}

/// The `TOP_K` nearest allowed references of every query (`refs` is `None` for a single run,
/// whose frames are their own references).
pub fn search(
    dataset: &Dataset,
    queries: &DescriptorMatrix,
    refs: Option<&DescriptorMatrix>,
) -> Result<Vec<Vec<Neighbour>>> {
    match (&dataset.manifest.layout, refs) {
        (Layout::SingleRun { exclude_recent, .. }, None) => {
            let what = what(dataset);
            check_rows(&what, "query", queries, dataset.queries.len())?;
            dejavu_index::knn_single_run(mat_ref(&what, queries)?, TOP_K, *exclude_recent)
                .map_err(|e| index_err(&what, e))
        }
        (_, Some(refs)) => search_against(dataset, queries, refs),
        (Layout::TwoRun { .. }, None) => Err(EvalError::Descriptors {
            what: what(dataset),
            message: "a two-run dataset needs reference descriptors".into(),
        }),
    }
}

/// As [`search`] with separate query and reference matrices also for a single run (queries
/// transformed by the synthetic lighting suite, references untouched): query `i` may match
/// reference `j` only if `j < i - exclude_recent`.
pub fn search_against(
    dataset: &Dataset,
    queries: &DescriptorMatrix,
    refs: &DescriptorMatrix,
) -> Result<Vec<Vec<Neighbour>>> {
    let what = what(dataset);
    check_rows(&what, "query", queries, dataset.queries.len())?;
    check_rows(&what, "reference", refs, dataset.reference_images().len())?;
    let (q, r) = (mat_ref(&what, queries)?, mat_ref(&what, refs)?);
    let found = match dataset.manifest.layout {
        Layout::SingleRun { exclude_recent, .. } => {
            dejavu_index::knn(q, r, TOP_K, |qi, rj| rj + exclude_recent < qi)
        }
        Layout::TwoRun { .. } => dejavu_index::knn(q, r, TOP_K, |_, _| true),
    };
    found.map_err(|e| index_err(&what, e))
}

fn what(dataset: &Dataset) -> String {
    format!("{} {}", dataset.manifest.name, dataset.manifest.pairing)
}

fn index_err(what: &str, e: dejavu_index::IndexError) -> EvalError {
    EvalError::Descriptors { what: what.to_string(), message: e.to_string() }
}

fn check_rows(what: &str, role: &str, m: &DescriptorMatrix, images: usize) -> Result<()> {
    if m.nrows() != images {
        return Err(EvalError::Descriptors {
            what: what.to_string(),
            message: format!("{} {role} descriptors for {images} {role} images", m.nrows()),
        });
    }
    Ok(())
}

/// Scores the neighbours against the ground truth widened by `tolerance` frames.
pub fn score(dataset: &Dataset, neighbours: &[Vec<Neighbour>], tolerance: usize) -> Scores {
    let truth = dataset.truth.with_tolerance(tolerance);
    let exclude = match dataset.manifest.layout {
        Layout::SingleRun { exclude_recent, .. } => Some(exclude_recent),
        Layout::TwoRun { .. } => None,
    };
    score_with(&truth, exclude, neighbours)
}

/// As [`score`] with the truth already widened; `exclude_recent` is `Some` for a single run (a
/// true pair inside the excluded window cannot be found, so it does not count as a loop).
pub fn score_with(
    truth: &GroundTruth,
    exclude_recent: Option<usize>,
    neighbours: &[Vec<Neighbour>],
) -> Scores {
    let mut scored = Vec::new();
    let mut ranks = Vec::new();
    let mut positives = 0;
    for (q, nn) in neighbours.iter().enumerate() {
        let has_loop = truth.matches.get(q).is_some_and(|m| {
            m.iter().any(|&r| exclude_recent.is_none_or(|ex| (r as usize) + ex < q))
        });
        positives += usize::from(has_loop);
        let Some(best) = nn.first() else { continue };
        scored.push((best.distance, truth.is_match(q, best.index)));
        ranks.push(nn.iter().position(|n| truth.is_match(q, n.index)));
    }
    let curve = PrCurve::from_scores(&scored, positives);
    Scores {
        ap: curve.average_precision(),
        recall_at_100p: curve.recall_at_full_precision(),
        recall_at_1: recall_at_k(&ranks, positives, 1),
        recall_at_5: recall_at_k(&ranks, positives, 5),
        recall_at_10: recall_at_k(&ranks, positives, 10),
        matched_queries: scored.len(),
        positives,
        curve,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_dataset::Kind;

    fn n(index: usize, distance: f32) -> Neighbour {
        Neighbour { index, distance }
    }

    // Single run of 6 frames, exclude_recent 1. Truth: 3~0, 5~1, 5~4 (4 is inside the window of 5).
    // Frame 4 has truth? none. Neighbours: q2 -> 0 (d .5, wrong: no loop), q3 -> 0 (d .1, right),
    // q5 -> 2 (d .3, wrong) then 1. Positives: q3 (0 < 3-1) and q5 (1 < 5-1) = 2.
    // Sorted: .1 T, .3 F, .5 F: AP = .5*1 = .5; R@100P .5; R@1 .5; R@5 1 (q5's 2nd is right).
    #[test]
    fn single_run_scoring_by_hand() {
        let truth = dejavu_dataset::groundtruth::parse_text(
            "3 0\n5 1\n5 4\n",
            std::path::Path::new("t"),
            false,
            Kind::SingleRun,
            6,
            6,
        )
        .expect("gt");
        let nn = vec![
            vec![],
            vec![],
            vec![n(0, 0.5)],
            vec![n(0, 0.1)],
            vec![],
            vec![n(2, 0.3), n(1, 0.4)],
        ];
        let s = score_with(&truth, Some(1), &nn);
        assert_eq!(s.positives, 2);
        assert_eq!(s.matched_queries, 3);
        assert!((s.ap - 0.5).abs() < 1e-12);
        assert!((s.recall_at_100p - 0.5).abs() < 1e-12);
        assert!((s.recall_at_1 - 0.5).abs() < 1e-12);
        assert!((s.recall_at_5 - 1.0).abs() < 1e-12);
    }
}
