//! Every Euclidean distance between two sets of rows, as one matrix: the input of sequence
//! matching, which needs a query's distance to every place, not only the nearest.

use ndarray::Array2;
use rayon::prelude::*;

use crate::IndexError;
use crate::search::{MatRef, gemm_dots, squared_norms};

/// Query rows per GEMM block.
const BLOCK: usize = 64;

/// The `queries.rows() × refs.rows()` matrix of Euclidean distances (row `q` holds query `q`'s
/// distance to every reference), computed as `|q|² + |r|² − 2 q·r` with one GEMM per
/// block of queries (clamped at 0 before the square root). Fails when the dims differ.
pub fn distance_matrix(queries: MatRef<'_>, refs: MatRef<'_>) -> Result<Array2<f32>, IndexError> {
    if queries.dim() != refs.dim() {
        return Err(IndexError::DimMismatch { queries: queries.dim(), refs: refs.dim() });
    }
    let (nq, nr) = (queries.rows(), refs.rows());
    if nq == 0 || nr == 0 {
        return Ok(Array2::zeros((nq, nr)));
    }
    let mut out = vec![0f32; nq * nr];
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
    Ok(Array2::from_shape_vec((nq, nr), out).expect("nq × nr distances, row-major"))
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
        assert_eq!(d.dim(), (3, 70));
        for i in 0..3 {
            for j in 0..70 {
                let direct: f32 = (0..5).map(|k| (q[i * 5 + k] - r[j * 5 + k]).powi(2)).sum();
                assert!((d[[i, j]] - direct.sqrt()).abs() < 1e-5, "({i}, {j})");
            }
        }
        let other = vec![0f32; 4];
        assert!(distance_matrix(qm, MatRef::new(&other, 1, 4).expect("r")).is_err());
        let none = MatRef::new(&[], 0, 5).expect("no rows");
        assert_eq!(distance_matrix(none, rm).expect("no queries").dim(), (0, 70));
    }

    #[test]
    fn a_matref_is_an_ndarray_view_both_ways() {
        let v: Vec<f32> = (0..12).map(|i| i as f32).collect();
        let a = ndarray::Array2::from_shape_vec((3, 4), v.clone()).expect("3 × 4");
        let m = MatRef::try_from(a.view()).expect("standard layout");
        assert_eq!((m.rows(), m.dim(), m.data()), (3, 4, &v[..]));
        assert_eq!(m.view(), a.view());
        assert_eq!(
            MatRef::try_from(a.t()).map(|m| m.rows()),
            Err(IndexError::NotRowMajor { rows: 4, dim: 3 })
        );
        let mut bad = a.clone();
        bad[[2, 1]] = f32::NAN;
        assert!(matches!(
            MatRef::try_from(bad.view()),
            Err(IndexError::NonFinite { row: 2, col: 1, .. })
        ));
    }
}
