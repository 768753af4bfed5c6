//! Stationary frames: while the robot stands still (or the camera repeats a frame) its rows
//! repeat, and a line of any velocity would be dragged along places the robot is not passing.
//! Such a frame is recognised by how little its row differs from the last moving frame's,
//! measured against how much the rows of recent moving frames differed, and it takes that
//! frame's decision without advancing any line: the matcher then sees the traversal as if the
//! stop had not happened (docs/algorithms/sequence.md, "The algorithm", step 0).

use std::collections::VecDeque;

/// Moving frames whose row changes form the reference (the median of these).
const HISTORY: usize = 50;
/// Fewest moving frames seen before any frame may be judged stationary.
const MIN_HISTORY: usize = 5;
/// Fewest places both rows must have: the change of a few places' distances says little (of
/// 20 independent changes, a tenth of their typical size happens by chance about once in
/// 10^10 frames).
const MIN_PLACES: usize = 20;

/// [`Stationary::judge`]'s verdict on a row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Verdict {
    /// The row repeats the last moving frame's.
    Stationary,
    /// The row moves; its change to the last moving row where both have enough places.
    Moving(Option<f64>),
}

/// The last moving frame's row and the row changes of recent moving frames.
#[derive(Debug, Clone, Default)]
pub(crate) struct Stationary {
    last: Vec<f32>,
    changes: VecDeque<f64>,
    sorted: Vec<f64>,
}

impl Stationary {
    /// Whether `row` repeats the last moving frame's: its mean squared change over the places
    /// both rows have is below `ratio` times the median change of recent moving frames. Only
    /// the median's scratch buffer changes: a moving row is taken in by [`Stationary::record`]
    /// (it becomes the new reference), a stationary one changes nothing, so a slow drift
    /// during a long stop is still caught once it adds up.
    pub(crate) fn judge(&mut self, ratio: f64, row: &[f32]) -> Verdict {
        let common = self.last.len().min(row.len());
        if common < MIN_PLACES {
            return Verdict::Moving(None);
        }
        let change = self.last[..common]
            .iter()
            .zip(&row[..common])
            .map(|(&a, &b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / common as f64;
        if self.changes.len() >= MIN_HISTORY && change < ratio * self.median() {
            Verdict::Stationary
        } else {
            Verdict::Moving(Some(change))
        }
    }

    /// [`Stationary::judge`], then [`Stationary::record`] for a moving row: a frame taken in.
    pub(crate) fn is_stationary(&mut self, ratio: f64, row: &[f32]) -> bool {
        match self.judge(ratio, row) {
            Verdict::Stationary => true,
            Verdict::Moving(change) => {
                self.record(change, row);
                false
            }
        }
    }

    /// Takes a moving row in: its change joins the recent ones and it becomes the reference.
    pub(crate) fn record(&mut self, change: Option<f64>, row: &[f32]) {
        if let Some(change) = change {
            if self.changes.len() == HISTORY {
                self.changes.pop_front();
            }
            self.changes.push_back(change);
        }
        self.last.clear();
        self.last.extend_from_slice(row);
    }

    fn median(&mut self) -> f64 {
        self.sorted.clear();
        self.sorted.extend(self.changes.iter().copied());
        let mid = self.sorted.len() / 2;
        let (_, m, _) = self.sorted.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        *m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_repeated_row_is_stationary_once_moving_frames_are_known() {
        let mut s = Stationary::default();
        let row = |t: usize| (0..30).map(|j| ((t * 7 + j * 3) % 11) as f32).collect::<Vec<_>>();
        // Too early to judge: the first repeats count as moving.
        assert!(!s.is_stationary(0.1, &row(0)));
        assert!(!s.is_stationary(0.1, &row(0)));
        for t in 1..8 {
            assert!(!s.is_stationary(0.1, &row(t)), "frame {t} moves");
        }
        assert!(s.is_stationary(0.1, &row(7)));
        let mut nearly = row(7);
        nearly[3] += 0.01;
        assert!(s.is_stationary(0.1, &nearly));
        assert!(!s.is_stationary(0.1, &row(8)));
        // A grown row (a single run's new place) is compared over the places both have.
        let mut grown = row(8);
        grown.push(100.0);
        assert!(s.is_stationary(0.1, &grown));
        // Rows of a few places are never judged.
        let mut t = Stationary::default();
        for _ in 0..10 {
            assert!(!t.is_stationary(0.1, &[1.0, 2.0]));
        }
    }
}
