//! The two matrix products the crate needs, over the `gemm` crate (row-major `f32`).

/// Whether a product may use the rayon pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Threads {
    /// The calling thread only (one vector: the extractor's hot path).
    One,
    /// The rayon pool (batches, training).
    Pool,
}

fn parallelism(t: Threads) -> gemm::Parallelism {
    match t {
        Threads::One => gemm::Parallelism::None,
        Threads::Pool => gemm::Parallelism::Rayon(rayon::current_num_threads().max(1)),
    }
}

/// `out (m x n) = a (m x k) · bᵀ`, where `b` is `n x k`; all row-major. Does nothing when a
/// length disagrees with the shape (the callers check their shapes first).
pub(crate) fn mul_abt(
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    t: Threads,
) {
    if a.len() != m * k || b.len() != n * k || out.len() != m * n || m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        out.fill(0.0);
        return;
    }
    // SAFETY: `out` is m x n with row stride n and column stride 1, `a` is m x k with row stride
    // k, and bᵀ (k x n) reads b[j * k + kk] (column stride k, row stride 1); the lengths were
    // checked above, so every index the kernel forms is in bounds. read_dst = false: `out`'s
    // previous values are not read.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism(t),
        );
    }
}

/// `out (m x n) = a (m x k) · b (k x n)`; all row-major. Does nothing when a length disagrees
/// with the shape.
pub(crate) fn mul_ab(
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    t: Threads,
) {
    if a.len() != m * k || b.len() != k * n || out.len() != m * n || m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        out.fill(0.0);
        return;
    }
    // SAFETY: as in `mul_abt`, with b read as b[kk * n + j] (column stride 1, row stride n);
    // the lengths were checked above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism(t),
        );
    }
}

/// Scales `v` to unit Euclidean length; a zero vector stays zero.
pub(crate) fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| f64::from(*x) * f64::from(*x)).sum::<f64>().sqrt();
    if n > 0.0 {
        let inv = (1.0 / n) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Signed square root of every value: `sign(x) * sqrt(|x|)`.
pub(crate) fn signed_sqrt(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_match_the_definition() {
        let (m, n, k) = (3, 4, 5);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; m * n];
        mul_abt(&a, &b, &mut out, m, n, k, Threads::One);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|kk| a[i * k + kk] * b[j * k + kk]).sum();
                assert!((out[i * n + j] - want).abs() < 1e-5);
            }
        }
        // b read as k x n
        let mut out2 = vec![0.0; m * n];
        mul_ab(&a, &b[..k * n], &mut out2, m, n, k, Threads::Pool);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|kk| a[i * k + kk] * b[kk * n + j]).sum();
                assert!((out2[i * n + j] - want).abs() < 1e-5);
            }
        }
    }
}
