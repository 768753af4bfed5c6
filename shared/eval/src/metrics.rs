//! Precision-recall from sweeping the distance threshold, non-interpolated average precision,
//! recall at 100 % precision and recall@K. Definitions (also in `docs/algorithms/evaluation.md`):
//!
//! Every matched query contributes its nearest neighbour's distance `d` and whether that
//! neighbour is a true match. At threshold `t` the accepted queries are those with `d <= t`;
//! `precision(t) = correct accepted / accepted`, `recall(t) = correct accepted / P`, where `P`
//! is the number of queries that have at least one true (allowed) reference. Sweeping `t` over
//! the distinct distances in ascending order gives points `(R_k, P_k)`, `k = 1..n` (queries
//! with equal distances enter together), and
//!
//! `AP = Σ_k (R_k − R_{k−1}) · P_k`, with `R_0 = 0`
//!
//! - the area under the step-wise (non-interpolated) PR curve. With no ties this is
//!   `(1/P) Σ_{correct i} precision@i`. `AP = 0` when `P = 0`.

/// One point of the PR curve: accepting every query whose distance is at most `threshold`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PrPoint {
    /// The largest accepted distance.
    pub threshold: f32,
    /// Correct accepted queries over all accepted queries.
    pub precision: f64,
    /// Correct accepted queries over the queries with a true loop.
    pub recall: f64,
}

/// The PR curve of one evaluation plus its summary numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct PrCurve {
    /// One point per distinct threshold, by increasing threshold.
    pub points: Vec<PrPoint>,
    /// Queries with a true loop (the recall denominator).
    pub positives: usize,
}

impl PrCurve {
    /// Builds the curve from `(distance, correct)` per matched query and the number of queries
    /// with a true loop. NaN distances sort last (never accepted before a finite one).
    pub fn from_scores(scores: &[(f32, bool)], positives: usize) -> PrCurve {
        let mut sorted: Vec<(f32, bool)> = scores.to_vec();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut points = Vec::new();
        let (mut accepted, mut correct) = (0usize, 0usize);
        let mut i = 0;
        while let Some(&(t, _)) = sorted.get(i) {
            // Queries at the same distance are accepted together.
            while let Some(&(d, ok)) = sorted.get(i) {
                if d.total_cmp(&t).is_ne() {
                    break;
                }
                accepted += 1;
                correct += usize::from(ok);
                i += 1;
            }
            let recall = if positives == 0 { 0.0 } else { correct as f64 / positives as f64 };
            points.push(PrPoint {
                threshold: t,
                precision: correct as f64 / accepted as f64,
                recall,
            });
        }
        PrCurve { points, positives }
    }

    /// Area under the non-interpolated PR curve: `Σ (R_k − R_{k−1}) P_k`.
    pub fn average_precision(&self) -> f64 {
        let mut prev = 0.0;
        let mut ap = 0.0;
        for p in &self.points {
            ap += (p.recall - prev) * p.precision;
            prev = p.recall;
        }
        ap
    }

    /// The largest recall reached at a threshold where every accepted query is correct (0 when
    /// the nearest match overall is wrong).
    pub fn recall_at_full_precision(&self) -> f64 {
        self.points.iter().take_while(|p| p.precision >= 1.0).map(|p| p.recall).fold(0.0, f64::max)
    }
}

/// Recall@K: the fraction of queries with a true loop whose `K` nearest allowed references
/// contain a true one. `first_correct_rank[q]` is the 0-based rank of the first correct
/// neighbour among those retrieved (None when none is correct or the query has no loop).
pub fn recall_at_k(first_correct_rank: &[Option<usize>], positives: usize, k: usize) -> f64 {
    if positives == 0 {
        return 0.0;
    }
    let hits = first_correct_rank.iter().filter(|r| r.is_some_and(|r| r < k)).count();
    hits as f64 / positives as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    // Worked by hand. Scores sorted: 0.1 T, 0.2 F, 0.3 T, 0.4 F; P = 2.
    // Points: (R .5, P 1), (R .5, P .5), (R 1, P 2/3), (R 1, P .5).
    // AP = .5*1 + 0*.5 + .5*(2/3) + 0 = 5/6. R@100P = .5.
    #[test]
    fn ap_simple() {
        let c = PrCurve::from_scores(&[(0.3, true), (0.1, true), (0.4, false), (0.2, false)], 2);
        assert_eq!(c.points.len(), 4);
        assert!(close(c.points[2].precision, 2.0 / 3.0));
        assert!(close(c.average_precision(), 5.0 / 6.0), "{}", c.average_precision());
        assert!(close(c.recall_at_full_precision(), 0.5));
    }

    // Same list but P = 4 (two loop queries were never matched correctly): recall halves.
    // AP = .25*1 + .25*(2/3) = 5/12. R@100P = .25.
    #[test]
    fn ap_counts_unmatched_loops_in_the_denominator() {
        let c = PrCurve::from_scores(&[(0.1, true), (0.2, false), (0.3, true), (0.4, false)], 4);
        assert!(close(c.average_precision(), 5.0 / 12.0));
        assert!(close(c.recall_at_full_precision(), 0.25));
    }

    // Ties enter together: 0.1 T, 0.1 F, 0.2 T; P = 2.
    // Points: (R .5, P .5), (R 1, P 2/3). AP = .5*.5 + .5*2/3 = 7/12. No threshold has P = 1.
    #[test]
    fn ties_are_one_threshold() {
        let c = PrCurve::from_scores(&[(0.1, true), (0.1, false), (0.2, true)], 2);
        assert_eq!(c.points.len(), 2);
        assert!(close(c.average_precision(), 7.0 / 12.0));
        assert!(close(c.recall_at_full_precision(), 0.0));
    }

    // First accepted match wrong: 0.1 F, 0.2 T; P = 1. AP = 1 * .5. R@100P = 0.
    #[test]
    fn first_wrong() {
        let c = PrCurve::from_scores(&[(0.2, true), (0.1, false)], 1);
        assert!(close(c.average_precision(), 0.5));
        assert!(close(c.recall_at_full_precision(), 0.0));
    }

    // All correct: AP = recall reached = 3/3 = 1; and a perfect ranking with one missed loop.
    #[test]
    fn perfect_and_no_positives() {
        let c = PrCurve::from_scores(&[(0.1, true), (0.2, true), (0.3, true)], 3);
        assert!(close(c.average_precision(), 1.0));
        assert!(close(c.recall_at_full_precision(), 1.0));
        let c = PrCurve::from_scores(&[(0.1, true), (0.2, true), (0.9, false)], 3);
        assert!(close(c.average_precision(), 2.0 / 3.0));
        let c = PrCurve::from_scores(&[(0.1, false)], 0);
        assert!(close(c.average_precision(), 0.0));
        assert!(PrCurve::from_scores(&[], 5).points.is_empty());
    }

    // ranks: q0 first correct at 0, q1 at 3, q2 at 7, q3 none; P = 4.
    #[test]
    fn recall_at_k_hand() {
        let r = [Some(0), Some(3), Some(7), None];
        assert!(close(recall_at_k(&r, 4, 1), 0.25));
        assert!(close(recall_at_k(&r, 4, 5), 0.5));
        assert!(close(recall_at_k(&r, 4, 10), 0.75));
        assert!(close(recall_at_k(&r, 0, 10), 0.0));
    }
}
