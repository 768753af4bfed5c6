//! Dense matrix products (the `gemm` crate) and the few vector helpers built on them.
//! All matrices are row-major `f32` slices.

use gemm::Parallelism;

fn parallelism(flops: usize) -> Parallelism {
    if flops < 1 << 20 {
        Parallelism::None
    } else {
        Parallelism::Rayon(rayon::current_num_threads())
    }
}

/// `A (n x d) * B (k x d)^T`, an `n x k` matrix.
pub(crate) fn matmul_nt(a: &[f32], n: usize, b: &[f32], k: usize, d: usize) -> Vec<f32> {
    assert!(
        a.len() == n * d && b.len() == k * d,
        "matmul_nt: shapes {n}x{d}, {k}x{d} vs {} / {}",
        a.len(),
        b.len()
    );
    let mut out = vec![0.0f32; n * k];
    if n == 0 || k == 0 || d == 0 {
        return out;
    }
    // SAFETY: dst is n x k row-major (row stride k, column stride 1), lhs is A n x d row-major,
    // rhs is B^T (d x k): element (i, j) = b[j * d + i], row stride 1, column stride d. The
    // lengths were checked above, so every access is in bounds; dst does not alias lhs or rhs.
    unsafe {
        gemm::gemm(
            n,
            k,
            d,
            out.as_mut_ptr(),
            1,
            k as isize,
            false,
            a.as_ptr(),
            1,
            d as isize,
            b.as_ptr(),
            d as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism(n * k * d),
        );
    }
    out
}

/// `A (n x p)^T * B (n x q)`, a `p x q` matrix.
pub(crate) fn matmul_tn(a: &[f32], n: usize, p: usize, b: &[f32], q: usize) -> Vec<f32> {
    assert!(
        a.len() == n * p && b.len() == n * q,
        "matmul_tn: shapes {n}x{p}, {n}x{q} vs {} / {}",
        a.len(),
        b.len()
    );
    let mut out = vec![0.0f32; p * q];
    if n == 0 || p == 0 || q == 0 {
        return out;
    }
    // SAFETY: dst is p x q row-major; lhs is A^T (p x n): element (i, j) = a[j * p + i], row stride
    // 1, column stride p; rhs is B n x q row-major. Lengths checked above; no aliasing.
    unsafe {
        gemm::gemm(
            p,
            q,
            n,
            out.as_mut_ptr(),
            1,
            q as isize,
            false,
            a.as_ptr(),
            p as isize,
            1,
            b.as_ptr(),
            1,
            q as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism(n * p * q),
        );
    }
    out
}

/// Squared L2 norm of each `d`-long row.
pub(crate) fn row_sq_norms(m: &[f32], d: usize) -> Vec<f32> {
    m.chunks_exact(d).map(|r| r.iter().map(|v| v * v).sum()).collect()
}

/// Rows per block in batched nearest-centre search (bounds the distance matrix's memory).
const BLOCK: usize = 4096;

/// For each `d`-long row of `points`: the index of the nearest row of `centres` and the squared
/// distance to it. Per block of points one matrix product computes `|c|^2 - 2 x.c` directly
/// (the destination starts as the broadcast `|c|^2`); `|x|^2` is added to the minimum only.
/// Ties go to the lowest index.
pub(crate) fn nearest(
    points: &[f32],
    centres: &[f32],
    centre_norms: &[f32],
    d: usize,
) -> Vec<(u32, f32)> {
    let k = centre_norms.len();
    assert!(
        d > 0 && centres.len() == k * d,
        "nearest: {} centre values for {k} x {d}",
        centres.len()
    );
    let mut out = Vec::with_capacity(points.len() / d);
    let mut dist = Vec::new();
    for block in points.chunks(BLOCK * d) {
        let n = block.len() / d;
        dist.clear();
        for _ in 0..n {
            dist.extend_from_slice(centre_norms);
        }
        if k > 0 {
            // SAFETY: as in `matmul_nt` (dst n x k row-major, lhs block n x d, rhs centres^T);
            // `dist` holds n * k values, `block` n * d, `centres` k * d (asserted above).
            unsafe {
                gemm::gemm(
                    n,
                    k,
                    d,
                    dist.as_mut_ptr(),
                    1,
                    k as isize,
                    true,
                    block.as_ptr(),
                    1,
                    d as isize,
                    centres.as_ptr(),
                    d as isize,
                    1,
                    1.0,
                    -2.0,
                    false,
                    false,
                    false,
                    parallelism(n * k * d),
                );
            }
        }
        for (row, x) in dist.chunks_exact(k.max(1)).zip(block.chunks_exact(d)) {
            let min = row.iter().copied().fold(f32::INFINITY, f32::min);
            let j = row.iter().position(|v| *v == min).unwrap_or(0);
            let xn: f32 = x.iter().map(|v| v * v).sum();
            out.push((j as u32, (min + xn).max(0.0)));
        }
    }
    out
}

/// Scales `v` to unit L2 norm; a zero (or non-finite-norm) vector is left as is.
pub(crate) fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| f64::from(*x) * f64::from(*x)).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        let inv = (1.0 / n) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Signed square root ("power normalisation", alpha = 0.5) in place.
pub(crate) fn signed_sqrt(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_match_naive() {
        let (n, k, d) = (7usize, 5usize, 3usize);
        let a: Vec<f32> = (0..n * d).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * d).map(|i| (i as f32 * 0.11).cos()).collect();
        let c = matmul_nt(&a, n, &b, k, d);
        for i in 0..n {
            for j in 0..k {
                let s: f32 = (0..d).map(|t| a[i * d + t] * b[j * d + t]).sum();
                assert!((c[i * k + j] - s).abs() < 1e-5);
            }
        }
        // A^T (d x n) * A (n x d)
        let g = matmul_tn(&a, n, d, &a, d);
        for i in 0..d {
            for j in 0..d {
                let s: f32 = (0..n).map(|t| a[t * d + i] * a[t * d + j]).sum();
                assert!((g[i * d + j] - s).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn nearest_finds_the_closest_centre() {
        let centres = [0.0f32, 0.0, 10.0, 0.0, 0.0, 10.0];
        let cn = row_sq_norms(&centres, 2);
        let pts = [9.0f32, 1.0, 0.5, 0.5, 1.0, 8.0];
        let r = nearest(&pts, &centres, &cn, 2);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![1, 0, 2]);
        assert!((r[0].1 - 2.0).abs() < 1e-4);
    }
}
