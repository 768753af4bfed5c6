//! The map's queries through the approximate index: the graph proposes candidates, the map
//! re-ranks them exactly on its stored values (the same `sqrt(Σ (q_i − r_i)²)` as the exact
//! search's re-scoring), and [`Map::candidate_rows`] gives a sequence matcher the candidate
//! places of each frame with their exact distances.

use rayon::prelude::*;

use crate::ann::{Ann, IndexOptions};
use crate::map::{Map, MapError};
use crate::screen::Query;
use crate::search::{Neighbour, exact_sq_distance};

/// A query whose allowed places are a prefix this short is answered by scanning the prefix
/// exactly: the graph's filter would reject most of what it visits.
const SCAN_PREFIX: usize = 2048;

impl Map {
    /// Chooses the map's search (see [`crate::IndexKind`]): with an approximate choice and a
    /// map large enough, the graph is built now over every stored row (on rayon's pool) and the
    /// 8-bit screen dropped; with an exact one any graph is dropped and the screen rebuilt.
    pub fn set_index(&mut self, opts: IndexOptions) -> Result<(), MapError> {
        self.index = opts;
        if opts.kind.approximate_at(self.len(), self.dim()) {
            if self.ann.as_ref().is_none_or(|a| *a.params() != opts.params) {
                self.ann = None;
                self.start_ann(None)?;
            }
        } else if self.ann.take().is_some() || self.screen_bytes() == 0 {
            self.rebuild_screen();
        }
        Ok(())
    }

    /// Changes how much the approximate index searches (`expansion_search`, `candidates`:
    /// [`crate::AnnParams`]) without rebuilding it: recall against query time.
    pub fn set_search_params(&mut self, expansion_search: usize, candidates: usize) {
        self.index.params.expansion_search = expansion_search;
        self.index.params.candidates = candidates;
        if let Some(a) = self.ann.as_mut() {
            a.set_search(expansion_search, candidates);
        }
    }

    /// The index options in force.
    pub fn index_options(&self) -> IndexOptions {
        self.index
    }

    /// True when the approximate index answers the map's queries.
    pub fn is_approximate(&self) -> bool {
        self.ann.is_some()
    }

    /// Places past the approximate index's end (fewer than [`crate::ANN_BATCH`]), which queries
    /// scan exactly and [`Map::index_appended`] adds to it; 0 when exact.
    pub fn unindexed(&self) -> usize {
        self.ann.as_ref().map_or(0, |a| self.len().saturating_sub(a.len()))
    }

    /// Bytes held by the approximate index (its vectors and links); 0 when exact.
    pub fn index_bytes(&self) -> usize {
        self.ann.as_ref().map_or(0, Ann::memory_bytes)
    }

    /// Takes `loaded` (a graph over a prefix of the rows: the rest are added) or builds the
    /// graph over every row, then drops the screen. On failure the map stays exact.
    pub(crate) fn start_ann(&mut self, loaded: Option<Ann>) -> Result<(), MapError> {
        let ann = match loaded {
            Some(mut a) => {
                let from = a.len();
                a.extend(self.descriptors(), from)?;
                a
            }
            None => match Ann::build(self.descriptors(), self.index.params) {
                Ok(a) => a,
                Err(e) => {
                    if self.screen_bytes() == 0 {
                        self.rebuild_screen();
                    }
                    return Err(e.into());
                }
            },
        };
        self.ann = Some(ann);
        self.drop_screen();
        Ok(())
    }

    /// The graph, for the index file.
    pub(crate) fn ann(&self) -> Option<&Ann> {
        self.ann.as_ref()
    }

    /// The `k` nearest rows `< end` accepted by `allowed`, by exact distance, from the graph's
    /// candidates and the rows it has not taken yet ([`Map::index_appended`]), or from an exact
    /// scan of a short prefix. Sorted by distance, ties by index.
    pub(crate) fn approx_knn(
        &self,
        ann: &Ann,
        q: &[f32],
        k: usize,
        end: usize,
        allowed: &(dyn Fn(usize) -> bool + Sync),
    ) -> Result<Vec<Neighbour>, MapError> {
        let end = end.min(self.len());
        if k == 0 || end == 0 {
            return Ok(Vec::new());
        }
        let rows = self.descriptors();
        let scored: Vec<(f64, usize)> = if end <= SCAN_PREFIX.max(4 * ann.params().candidates) {
            (0..end)
                .into_par_iter()
                .filter(|&i| allowed(i))
                .filter_map(|i| Some((exact_sq_distance(q, rows.row(i)?), i)))
                .collect()
        } else {
            // the graph's candidates, and the rows past its end, exactly
            let count = k.max(ann.params().candidates);
            let graph = ann.candidates(q, count, |i| i < end && allowed(i))?;
            graph
                .into_iter()
                .chain((ann.len()..end).filter(|&i| allowed(i)))
                .filter_map(|i| Some((exact_sq_distance(q, rows.row(i)?), i)))
                .collect()
        };
        Ok(top_k(scored, k))
    }

    /// For each stored frame in `seqs`, its `k` nearest places among those the loop-closure
    /// rule lets it match (insertion index `< loop_candidates(seq, exclude_window)`), with
    /// their exact Euclidean distances (computed as [`Map::distance_rows`] computes them, so a
    /// candidate's distance equals that row's value bit for bit), sorted by distance, ties by
    /// lower index. With the approximate index the candidates are the graph's, re-ranked
    /// exactly: the cost is a graph query plus `k` distances, not the map's size; with exact
    /// search they are the true `k` nearest. The sparse sequence matcher
    /// (dejavu-sequence `SparseMatcher`) runs on these instead of full rows, and re-scores the
    /// other places its lines reach with [`Map::distance_to`]. Fails on a seq not in
    /// the map, naming it.
    pub fn candidate_rows(
        &self,
        seqs: &[u64],
        exclude_window: u64,
        k: usize,
    ) -> Result<Vec<Vec<Neighbour>>, MapError> {
        self.candidates_of(&self.loop_queries(seqs, exclude_window)?, k)
    }

    /// [`Map::candidate_rows`] for frames `(seq, descriptor)` that are not stored (a frame the
    /// keyframe rule left out): the `k` nearest of the places
    /// `0..loop_candidates(seq, exclude_window)`, with exact distances computed as
    /// [`Map::distance_rows_of`]'s. Fails on a descriptor of another dimension than the map's.
    pub fn candidate_rows_of(
        &self,
        frames: &[(u64, &[f32])],
        exclude_window: u64,
        k: usize,
    ) -> Result<Vec<Vec<Neighbour>>, MapError> {
        if let Some(&(_, d)) = frames.iter().find(|(_, d)| d.len() != self.dim()) {
            return Err(MapError::Query(crate::IndexError::DimMismatch {
                queries: d.len(),
                refs: self.dim(),
            }));
        }
        let queries: Vec<Query<'_>> = frames
            .iter()
            .map(|&(seq, d)| Query { values: d, end: self.loop_candidates(seq, exclude_window) })
            .collect();
        self.candidates_of(&queries, k)
    }

    /// The exact Euclidean distance of `descriptor` to the place at insertion index `index`,
    /// computed as [`Map::distance_rows`] computes it (the same value, bit for bit): a sparse
    /// sequence matcher's re-scoring of one (frame, place) pair. `None` past the map's end or
    /// for a descriptor of another dimension.
    pub fn distance_to(&self, descriptor: &[f32], index: usize) -> Option<f32> {
        if descriptor.len() != self.dim() {
            return None;
        }
        let r = self.descriptors().row(index)?;
        Some(exact_sq_distance(descriptor, r).sqrt() as f32)
    }

    /// The `k` nearest places `< end` of each query, by exact distance: through the graph when
    /// there is one, else the screened exact search.
    fn candidates_of(
        &self,
        queries: &[Query<'_>],
        k: usize,
    ) -> Result<Vec<Vec<Neighbour>>, MapError> {
        if let Some(ann) = &self.ann {
            return queries
                .iter()
                .map(|q| self.approx_knn(ann, q.values, k, q.end, &|_| true))
                .collect();
        }
        let lists = self.screened(queries, k, f64::INFINITY, |_, _| true);
        // the screen's re-scoring and the rows' distances are the same sum: recompute to be
        // sure of the bits whatever path found the candidate
        let rows = self.descriptors();
        Ok(lists
            .into_iter()
            .zip(queries)
            .map(|(l, q)| {
                let scored = l
                    .into_iter()
                    .filter_map(|n| {
                        Some((exact_sq_distance(q.values, rows.row(n.index)?), n.index))
                    })
                    .collect();
                top_k(scored, k)
            })
            .collect())
    }
}

/// The `k` smallest `(squared distance, index)`, ties by index, as neighbours.
fn top_k(mut scored: Vec<(f64, usize)>, k: usize) -> Vec<Neighbour> {
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    scored.truncate(k);
    scored.into_iter().map(|(d2, index)| Neighbour { index, distance: d2.sqrt() as f32 }).collect()
}
