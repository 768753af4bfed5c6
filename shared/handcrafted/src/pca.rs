//! Principal component analysis (no whitening): covariance by one matrix product, eigenvectors by
//! cyclic Jacobi rotations in `f64` (the matrices are 128 x 128, so this takes milliseconds).

use crate::HandcraftedError;
use crate::linalg::{matmul_nt, matmul_tn};

/// A fitted projection `y = C (x - mean)`, `C` the top `out_dim` eigenvectors of the covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct Pca {
    in_dim: usize,
    out_dim: usize,
    mean: Vec<f32>,
    components: Vec<f32>,
}

fn fit_err(reason: String) -> HandcraftedError {
    HandcraftedError::Fit { model: "PCA", reason }
}

impl Pca {
    /// From stored parts: `mean` (`in_dim`), `components` (`out_dim x in_dim`, row-major).
    pub fn from_parts(
        mean: Vec<f32>,
        components: Vec<f32>,
        out_dim: usize,
    ) -> Result<Self, HandcraftedError> {
        let in_dim = mean.len();
        if in_dim == 0 || out_dim == 0 || out_dim > in_dim || components.len() != in_dim * out_dim {
            return Err(fit_err(format!(
                "{} component values for {out_dim} x {in_dim}",
                components.len()
            )));
        }
        if mean.iter().chain(&components).any(|v| !v.is_finite()) {
            return Err(fit_err("non-finite value".into()));
        }
        Ok(Pca { in_dim, out_dim, mean, components })
    }

    /// Fits on the `in_dim`-long rows of `data`, keeping `out_dim` components.
    pub fn train(data: &[f32], in_dim: usize, out_dim: usize) -> Result<Self, HandcraftedError> {
        if in_dim == 0 || !data.len().is_multiple_of(in_dim) || out_dim == 0 || out_dim > in_dim {
            return Err(fit_err(format!("{} values, {in_dim} -> {out_dim} dims", data.len())));
        }
        let n = data.len() / in_dim;
        if n < 2 {
            return Err(fit_err(format!("{n} points")));
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(fit_err("non-finite input value".into()));
        }
        let mut mean = vec![0.0f64; in_dim];
        for row in data.chunks_exact(in_dim) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += f64::from(*v);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mean: Vec<f32> = mean.into_iter().map(|m| m as f32).collect();
        let centred: Vec<f32> = data
            .chunks_exact(in_dim)
            .flat_map(|r| r.iter().zip(&mean).map(|(v, m)| v - m))
            .collect();
        let cov = matmul_tn(&centred, n, in_dim, &centred, in_dim);
        let mut a: Vec<f64> = cov.iter().map(|v| f64::from(*v) / (n - 1) as f64).collect();
        let (vals, vecs) = jacobi_eigen(&mut a, in_dim);
        let mut order: Vec<usize> = (0..in_dim).collect();
        order.sort_by(|&i, &j| vals[j].total_cmp(&vals[i]).then(i.cmp(&j)));
        let mut components = Vec::with_capacity(out_dim * in_dim);
        for &c in order.iter().take(out_dim) {
            // Column c of vecs; sign fixed so that its largest-magnitude entry is positive.
            let col: Vec<f64> = (0..in_dim).map(|r| vecs[r * in_dim + c]).collect();
            let big =
                col.iter().copied().fold(0.0f64, |b, v| if v.abs() > b.abs() { v } else { b });
            let s = if big < 0.0 { -1.0 } else { 1.0 };
            components.extend(col.iter().map(|v| (v * s) as f32));
        }
        Pca::from_parts(mean, components, out_dim)
    }

    /// Input dimension.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output dimension.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The mean subtracted before projecting.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// The components, `out_dim x in_dim` row-major, by decreasing variance.
    pub fn components(&self) -> &[f32] {
        &self.components
    }

    /// Projects the `in_dim`-long rows of `data` (`n x out_dim` result).
    pub fn project(&self, data: &[f32]) -> Vec<f32> {
        let n = data.len() / self.in_dim;
        let centred: Vec<f32> = data
            .chunks_exact(self.in_dim)
            .flat_map(|r| r.iter().zip(&self.mean).map(|(v, m)| v - m))
            .collect();
        matmul_nt(&centred, n, &self.components, self.out_dim, self.in_dim)
    }
}

/// Eigen-decomposition of the symmetric `n x n` matrix `a` (destroyed) by cyclic Jacobi sweeps.
/// Returns the eigenvalues and the eigenvectors as columns of a row-major `n x n` matrix.
fn jacobi_eigen(a: &mut [f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0.0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let total: f64 = a.iter().map(|x| x * x).sum::<f64>().max(f64::MIN_POSITIVE);
    for _sweep in 0..60 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off <= 1e-22 * total {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i * n + i]).collect(), v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn recovers_the_dominant_direction_and_decorrelates() {
        // Points along (1, 2, 2)/3 with large spread plus small isotropic noise.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let dir = [1.0f32 / 3.0, 2.0 / 3.0, 2.0 / 3.0];
        let mut data = Vec::new();
        for _ in 0..2000 {
            let t: f32 = rng.random_range(-10.0..10.0);
            for d in dir {
                data.push(5.0 + t * d + rng.random_range(-0.1f32..0.1));
            }
        }
        let pca = Pca::train(&data, 3, 2).expect("fit");
        let c0 = &pca.components()[..3];
        let dot: f32 = c0.iter().zip(dir).map(|(a, b)| a * b).sum();
        assert!(dot > 0.999, "first component {c0:?}");
        assert!(pca.mean().iter().all(|m| (m - 5.0).abs() < 0.5));
        let y = pca.project(&data);
        let cross: f32 = y.chunks(2).map(|r| r[0] * r[1]).sum::<f32>() / 2000.0;
        let var0: f32 = y.chunks(2).map(|r| r[0] * r[0]).sum::<f32>() / 2000.0;
        assert!(cross.abs() < 1e-3 * var0, "cross {cross} var {var0}");
        assert!(Pca::train(&data, 3, 4).is_err());
    }

    #[test]
    fn jacobi_diagonalises() {
        let mut a = vec![4.0, 1.0, 0.0, 1.0, 3.0, 1.0, 0.0, 1.0, 2.0];
        let orig = a.clone();
        let (vals, v) = jacobi_eigen(&mut a, 3);
        for c in 0..3 {
            for r in 0..3 {
                let av: f64 = (0..3).map(|k| orig[r * 3 + k] * v[k * 3 + c]).sum();
                assert!((av - vals[c] * v[r * 3 + c]).abs() < 1e-9);
            }
        }
    }
}
