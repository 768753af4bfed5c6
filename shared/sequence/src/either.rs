//! Either sequence matcher behind one type: what the mapper and `dejavu eval` run
//! (`mapper.sequence_matcher`), so that neither repeats the dispatch.

use crate::calibrate::Decision;
use crate::matcher::{SeqError, SequenceMatcher};
use crate::params::Params;
use crate::sparse::{SPARSE_CANDIDATES, SparseError, SparseMatcher};

/// The dense matcher (every place of each row) or the sparse one (each frame's nearest places).
#[derive(Clone, Debug)]
pub enum EitherMatcher {
    /// [`SequenceMatcher`].
    Dense(Box<SequenceMatcher>),
    /// [`SparseMatcher`].
    Sparse(Box<SparseMatcher>),
}

impl EitherMatcher {
    /// A dense matcher with `params`.
    pub fn dense(params: Params) -> Result<Self, SeqError> {
        Ok(Self::Dense(Box::new(SequenceMatcher::new(params)?)))
    }

    /// A sparse matcher with `params`.
    pub fn sparse(params: Params) -> Result<Self, SeqError> {
        Ok(Self::Sparse(Box::new(SparseMatcher::new(params)?)))
    }

    /// Whether it is the sparse matcher.
    pub fn is_sparse(&self) -> bool {
        matches!(self, Self::Sparse(_))
    }

    /// Forgets the history (a new traversal), keeping the links.
    pub fn reset(&mut self) {
        match self {
            Self::Dense(m) => m.reset(),
            Self::Sparse(m) => m.reset(),
        }
    }

    /// Places `a` and `b` are one place ([`SequenceMatcher::link`]).
    pub fn link(&mut self, a: usize, b: usize) {
        match self {
            Self::Dense(m) => m.link(a, b),
            Self::Sparse(m) => m.link(a, b),
        }
    }

    /// The places fall apart into segments beginning at `starts` (the map's sessions): no line
    /// runs from one into the next ([`SequenceMatcher::set_segments`]).
    pub fn set_segments(&mut self, starts: &[usize]) {
        match self {
            Self::Dense(m) => m.set_segments(starts),
            Self::Sparse(m) => m.set_segments(starts),
        }
    }

    /// The segments' starts, ascending.
    pub fn segments(&self) -> &[usize] {
        match self {
            Self::Dense(m) => m.segments(),
            Self::Sparse(m) => m.segments(),
        }
    }

    /// A frame's decision from its whole distance row, taken in (`commit`) or only looked at
    /// (the state unchanged): the dense matcher's input as it is; the sparse matcher takes the
    /// row's [`SPARSE_CANDIDATES`] nearest places (ties by lower index) as an index would
    /// return them, and the row itself as the exact distance to any place. The frame comes
    /// `elapsed` frames after the last (`SequenceMatcher::push_elapsed`; 1: the next frame).
    pub fn step_row(
        &mut self,
        row: &[f32],
        commit: bool,
        elapsed: u32,
    ) -> Result<Decision, SparseError> {
        match self {
            Self::Dense(m) => Ok(if commit {
                m.push_elapsed(row, elapsed)
            } else {
                m.peek_elapsed(row, elapsed)
            }?),
            Self::Sparse(_) => {
                let near = nearest(row, SPARSE_CANDIDATES);
                self.step_candidates(
                    row.len(),
                    &near,
                    |j| row.get(j).copied().unwrap_or(f32::NAN),
                    (commit, elapsed),
                )
            }
        }
    }

    /// A frame's decision from its `places`-place row given as its nearest places with their
    /// distances and `distance`, the exact distance to any place: the sparse matcher's input.
    /// The dense matcher needs every distance, so it is given the whole row through
    /// `distance` (`places` calls). `(commit, elapsed)` as [`EitherMatcher::step_row`]'s.
    pub fn step_candidates<F: FnMut(usize) -> f32>(
        &mut self,
        places: usize,
        candidates: &[(usize, f32)],
        mut distance: F,
        (commit, elapsed): (bool, u32),
    ) -> Result<Decision, SparseError> {
        match self {
            Self::Dense(_) => {
                let row: Vec<f32> = (0..places).map(&mut distance).collect();
                self.step_row(&row, commit, elapsed)
            }
            Self::Sparse(m) => {
                if commit {
                    m.push_elapsed((places, elapsed), candidates, distance)
                } else {
                    m.peek_elapsed((places, elapsed), candidates, distance)
                }
            }
        }
    }
}

/// The `k` nearest places of a row (ties by lower index), as an index returns them.
fn nearest(row: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut all: Vec<(usize, f32)> = row.iter().copied().enumerate().collect();
    all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    all.truncate(k);
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows of a traversal seen twice: frame `t >= 40` is near place `t - 40`.
    fn rows() -> Vec<Vec<f32>> {
        (0..80)
            .map(|t: usize| {
                (0..t)
                    .map(|p| {
                        let noise = ((t * 31 + p * 17) % 13) as f32 / 13.0;
                        if t >= 40 && p + 40 == t { 0.2 + 0.1 * noise } else { 1.0 + noise }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn either_input_gives_each_matcher_the_decisions_of_its_own_interface() {
        let p = Params::default();
        for sparse in [false, true] {
            let start = || if sparse { EitherMatcher::sparse(p) } else { EitherMatcher::dense(p) };
            let (mut by_row, mut by_candidates) = (start().expect("m"), start().expect("m"));
            let mut direct_dense = SequenceMatcher::new(p).expect("m");
            let mut direct_sparse = SparseMatcher::new(p).expect("m");
            assert_eq!(by_row.is_sparse(), sparse);
            for row in rows() {
                let near = nearest(&row, SPARSE_CANDIDATES);
                let at = |j: usize| row[j];
                let peeked = by_row.step_row(&row, false, 1).expect("peek");
                let a = by_row.step_row(&row, true, 1).expect("row");
                let b =
                    by_candidates.step_candidates(row.len(), &near, at, (true, 1)).expect("cand");
                let want = if sparse {
                    direct_sparse.push(row.len(), &near, at).expect("sparse")
                } else {
                    direct_dense.push(&row).expect("dense")
                };
                assert_eq!((&a, &b, &peeked), (&want, &want, &want));
            }
        }
    }
}
