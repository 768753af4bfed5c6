//! Every Euclidean distance between two sets of rows, as one matrix: the input of sequence
//! matching, which needs a query's distance to every place, not only the nearest.

use rayon::prelude::*;

use crate::IndexError;
use crate::search::{MatRef, gemm_dots, squared_norms};

/// Query rows per GEMM block.
const BLOCK: usize = 64;

/// The `queries.rows() × refs.rows()` matrix of Euclidean distances, row-major (row `q` holds
/// query `q`'s distance to every reference), computed as `|q|² + |r|² − 2 q·r` with one GEMM per
/// block of queries (clamped at 0 before the square root). Fails when the dims differ.
pub fn distance_matrix(queries: MatRef<'_>, refs: MatRef<'_>) -> Result<Vec<f32>, IndexError> {
    if queries.dim() != refs.dim() {
        return Err(IndexError::DimMismatch { queries: queries.dim(), refs: refs.dim() });
    }
    let (nq, nr) = (queries.rows(), refs.rows());
    let mut out = vec![0f32; nq * nr];
    if nq == 0 || nr == 0 {
        return Ok(out);
    }
    let q_norms = squared_norms(queries);
    let r_norms = squared_norms(refs);
    out.par_chunks_mut(BLOCK * nr).enumerate().for_each(|(b, chunk)| {
        let q0 = b * BLOCK;
        let q1 = (q0 + BLOCK).min(nq);
        gemm_dots(queries.slice_rows(q0, q1), refs, chunk);
        for (i, row) in chunk.chunks_exact_mut(nr).enumerate() {
            let qn = q_norms[q0 + i];
            for (d, &rn) in row.iter_mut().zip(&r_norms) {
                *d = (qn + rn - 2.0 * *d).max(0.0).sqrt();
            }
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equals_the_direct_distances() {
        let q: Vec<f32> = (0..3 * 5).map(|i| ((i * 7 % 11) as f32) / 11.0).collect();
        let r: Vec<f32> = (0..70 * 5).map(|i| ((i * 5 % 13) as f32) / 13.0).collect();
        let (qm, rm) = (MatRef::new(&q, 3, 5).expect("q"), MatRef::new(&r, 70, 5).expect("r"));
        let d = distance_matrix(qm, rm).expect("same dim");
        for i in 0..3 {
            for j in 0..70 {
                let direct: f32 = (0..5).map(|k| (q[i * 5 + k] - r[j * 5 + k]).powi(2)).sum();
                assert!((d[i * 70 + j] - direct.sqrt()).abs() < 1e-5, "({i}, {j})");
            }
        }
        let other = vec![0f32; 4];
        assert!(distance_matrix(qm, MatRef::new(&other, 1, 4).expect("r")).is_err());
    }
}
