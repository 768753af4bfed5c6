//! Distance rows: the exact Euclidean distance from stored frames to every older place of the
//! map, the input of a sequence matcher (`dejavu-sequence`).
//!
//! Row `b` holds, for the `b`-th seq asked, the distances to the records at insertion index
//! `0..Map::loop_candidates(seq, exclude_window)` (the places the loop-closure rule lets that
//! frame match), in insertion order. Each distance is `sqrt(Σ (q_i − r_i)²)` summed as the
//! exact re-scoring of the k-NN search is (f32 lanes within blocks of 1024 values, f64 across
//! blocks; about 1e-7 relative), never through `|q|² + |r|² − 2 q·r`: a pair's distance is the
//! same whatever the batch it is computed in and however many threads compute it, so a row
//! computed live equals the same row computed offline, bit for bit.
//!
//! A batch reads each stored descriptor once for all of its frames (the frames' descriptors stay
//! in cache), so the map's memory is streamed once per batch, not once per frame.

use rayon::prelude::*;

use crate::map::{Map, MapError};
use crate::search::exact_sq_distance;

/// Stored records handled per task: enough work per task, small enough to share two cores.
const REF_CHUNK: usize = 16;

impl Map {
    /// The distance row of each stored frame in `seqs`, in order: row `b` has
    /// [`Map::loop_candidates`]`(seqs[b], exclude_window)` values, the exact Euclidean
    /// distances to the records at insertion index `0, 1, ...` (see the module docs). A frame
    /// with no older place outside the window gets an empty row. Fails on a seq not in the map,
    /// naming it. Runs on rayon's pool (the mapper sizes it with `mapper.threads`).
    pub fn distance_rows(
        &self,
        seqs: &[u64],
        exclude_window: u64,
    ) -> Result<Vec<Vec<f32>>, MapError> {
        let mut queries = Vec::with_capacity(seqs.len());
        for &seq in seqs {
            let Some(rec) = self.get(seq) else {
                return Err(MapError::UnknownSeq {
                    seq,
                    len: self.len(),
                    first_last: self.seq_range(),
                });
            };
            queries.push((rec.descriptor, self.loop_candidates(seq, exclude_window)));
        }
        Ok(self.rows_of(&queries))
    }

    /// The distance row of each frame `(seq, descriptor)` that is not stored (a frame the
    /// keyframe rule left out): row `b` has [`Map::loop_candidates`]`(seq, exclude_window)`
    /// values, computed exactly as [`Map::distance_rows`]'s (the same sums: a stored frame with
    /// the same descriptor and seq would get the same row, bit for bit). Fails on a descriptor
    /// of another dimension than the map's.
    pub fn distance_rows_of(
        &self,
        frames: &[(u64, &[f32])],
        exclude_window: u64,
    ) -> Result<Vec<Vec<f32>>, MapError> {
        if let Some(&(_, d)) = frames.iter().find(|(_, d)| d.len() != self.dim()) {
            return Err(MapError::Query(crate::IndexError::DimMismatch {
                queries: d.len(),
                refs: self.dim(),
            }));
        }
        let queries: Vec<(&[f32], usize)> =
            frames.iter().map(|&(seq, d)| (d, self.loop_candidates(seq, exclude_window))).collect();
        Ok(self.rows_of(&queries))
    }

    /// Rows of `(descriptor, places)` queries: the distances to the records `0..places`.
    fn rows_of(&self, queries: &[(&[f32], usize)]) -> Vec<Vec<f32>> {
        let end = queries.iter().map(|&(_, e)| e).max().unwrap_or(0);
        let b = queries.len();
        if b == 0 || end == 0 {
            return vec![Vec::new(); b];
        }
        let refs = self.descriptors();
        // Record-major scratch (`end × b`): each task writes the distances of its records.
        let mut by_record = vec![0f32; end * b];
        by_record.par_chunks_mut(REF_CHUNK * b).enumerate().for_each(|(chunk, out)| {
            let r0 = chunk * REF_CHUNK;
            for (i, slot) in out.chunks_exact_mut(b).enumerate() {
                let j = r0 + i;
                let Some(r) = refs.row(j) else { continue };
                for (d, &(q, e)) in slot.iter_mut().zip(queries) {
                    if j < e {
                        *d = exact_sq_distance(q, r).sqrt() as f32;
                    }
                }
            }
        });
        queries
            .iter()
            .enumerate()
            .map(|(qi, &(_, e))| (0..e).map(|j| by_record[j * b + qi]).collect())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use crate::{Map, MapError, MapSpec};

    fn map(rows: usize, dim: usize, seed: u64, gap: u64) -> Map {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut m = Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim }).expect("map");
        for i in 0..rows {
            let mut d: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
            d.iter_mut().for_each(|x| *x /= n);
            m.append(i as u64 * gap, i as u64, &d).expect("append");
        }
        m
    }

    fn reference(a: &[f32], b: &[f32]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2)).sum::<f64>().sqrt()
    }

    #[test]
    fn rows_are_the_exact_distances_to_the_older_places() {
        // 2500-d: blocks of 1024 and a tail; seqs with gaps, so the window counts seqs
        for gap in [1u64, 3] {
            let m = map(150, 2500, 7, gap);
            let w = 10 * gap;
            let seqs: Vec<u64> = [0u64, 5, 11, 12, 60, 149].iter().map(|&i| i * gap).collect();
            let rows = m.distance_rows(&seqs, w).expect("rows");
            assert_eq!(rows.len(), seqs.len());
            for (&seq, row) in seqs.iter().zip(&rows) {
                let q = m.get(seq).expect("stored").descriptor;
                assert_eq!(row.len(), m.loop_candidates(seq, w), "seq {seq}");
                for (j, &d) in row.iter().enumerate() {
                    let r = m.record_at(j).expect("record");
                    assert!(r.seq + w < seq, "place {j} (seq {}) is older than the window", r.seq);
                    let want = reference(q, r.descriptor);
                    assert!((f64::from(d) - want).abs() <= 1e-6 * want.max(1e-3), "{d} vs {want}");
                }
            }
            assert!(rows[0].is_empty() && rows[1].is_empty(), "no place outside the window");
            assert_eq!(rows[5].len(), 139);
        }
    }

    #[test]
    fn a_row_does_not_depend_on_its_batch() {
        let m = map(300, 700, 3, 1);
        let seqs: Vec<u64> = (200..212).collect();
        let together = m.distance_rows(&seqs, 20).expect("rows");
        for (i, &s) in seqs.iter().enumerate() {
            let alone = m.distance_rows(&[s], 20).expect("row");
            assert_eq!(alone[0], together[i], "seq {s}: bit for bit");
        }
        let reversed: Vec<u64> = seqs.iter().rev().copied().collect();
        let back = m.distance_rows(&reversed, 20).expect("rows");
        assert_eq!(back.into_iter().rev().collect::<Vec<_>>(), together);
    }

    #[test]
    fn a_frame_not_stored_gets_the_row_a_stored_one_would() {
        let m = map(120, 700, 5, 1);
        let mut fewer = Map::new(m.spec().clone()).expect("map");
        for r in m.records().filter(|r| r.seq != 100) {
            fewer.append(r.seq, r.timestamp_ns, r.descriptor).expect("append");
        }
        let q = m.get(100).expect("stored").descriptor;
        let want = m.distance_rows(&[100], 20).expect("row");
        let got = fewer.distance_rows_of(&[(100, q)], 20).expect("row");
        assert_eq!(got, want, "bit for bit");
        assert!(matches!(
            fewer.distance_rows_of(&[(100, &q[..5])], 20),
            Err(MapError::Query(crate::IndexError::DimMismatch { queries: 5, refs: 700 }))
        ));
    }

    #[test]
    fn unknown_seqs_and_empty_asks() {
        let m = map(20, 8, 1, 2);
        assert!(matches!(
            m.distance_rows(&[4, 5], 0),
            Err(MapError::UnknownSeq { seq: 5, len: 20, .. })
        ));
        assert_eq!(m.distance_rows(&[], 0).expect("none"), Vec::<Vec<f32>>::new());
        let empty =
            Map::new(MapSpec { model: "m".into(), layer: "l".into(), dim: 3 }).expect("map");
        assert!(matches!(empty.distance_rows(&[0], 0), Err(MapError::UnknownSeq { .. })));
    }
}
