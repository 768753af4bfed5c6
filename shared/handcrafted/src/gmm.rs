//! Gaussian mixture with diagonal covariances, fitted by EM from a k-means initialisation.
//!
//! The E-step's log-densities of a block of points are one matrix product: with `z = [x^2, x]`
//! and `a_k = [-1/(2 s_k), m_k / s_k]`, `log w_k N(x; m_k, s_k) = z . a_k + c_k`. The M-step's
//! statistics are another (`gamma^T z`). Variances are floored at `VAR_FLOOR` times the data's
//! variance in that dimension.

use crate::linalg::{matmul_nt, matmul_tn};
use crate::{HandcraftedError, KMeans, KMeansParams};

/// Variance floor, as a fraction of the data's variance in each dimension.
pub const VAR_FLOOR: f32 = 1e-2;
const BLOCK: usize = 8192;

/// A fitted diagonal GMM.
#[derive(Debug, Clone, PartialEq)]
pub struct Gmm {
    dim: usize,
    weights: Vec<f32>,
    means: Vec<f32>,
    vars: Vec<f32>,
    // Derived: a (k x 2d) and c (k).
    a: Vec<f32>,
    c: Vec<f32>,
}

fn fit_err(reason: String) -> HandcraftedError {
    HandcraftedError::Fit { model: "GMM", reason }
}

impl Gmm {
    /// From stored parts (`k` weights, `k x dim` means and variances).
    pub fn from_parts(
        weights: Vec<f32>,
        means: Vec<f32>,
        vars: Vec<f32>,
    ) -> Result<Self, HandcraftedError> {
        let k = weights.len();
        if k == 0 || means.is_empty() || !means.len().is_multiple_of(k) || vars.len() != means.len()
        {
            return Err(fit_err(format!(
                "{k} weights, {} means, {} variances",
                means.len(),
                vars.len()
            )));
        }
        if weights.iter().chain(&means).chain(&vars).any(|v| !v.is_finite()) {
            return Err(fit_err("non-finite parameter".into()));
        }
        if vars.iter().any(|v| *v <= 0.0) || weights.iter().any(|w| *w <= 0.0) {
            return Err(fit_err("non-positive weight or variance".into()));
        }
        let dim = means.len() / k;
        let mut a = Vec::with_capacity(k * 2 * dim);
        let mut c = Vec::with_capacity(k);
        let log2pi = (2.0 * std::f64::consts::PI).ln();
        for j in 0..k {
            let m = &means[j * dim..(j + 1) * dim];
            let s = &vars[j * dim..(j + 1) * dim];
            a.extend(s.iter().map(|s| -0.5 / s));
            a.extend(m.iter().zip(s).map(|(m, s)| m / s));
            let mut cj = f64::from(weights[j]).ln() - 0.5 * dim as f64 * log2pi;
            for (m, s) in m.iter().zip(s) {
                cj -= 0.5 * (f64::from(*s).ln() + f64::from(m * m / s));
            }
            c.push(cj as f32);
        }
        Ok(Gmm { dim, weights, means, vars, a, c })
    }

    /// Fits `k` components to the `dim`-long rows of `data`: k-means (seeded) for the start, then
    /// up to `max_iter` EM steps (stopping when the mean log-likelihood gains less than 1e-5).
    pub fn train(
        data: &[f32],
        dim: usize,
        k: usize,
        max_iter: usize,
        seed: u64,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self, HandcraftedError> {
        let km = KMeans::train(
            data,
            dim,
            &KMeansParams { max_iter: 10, ..KMeansParams::new(k, seed) },
            progress,
        )?;
        let n = data.len() / dim;
        // Per-dimension data variance -> floor.
        let mut mu = vec![0.0f64; dim];
        let mut sq = vec![0.0f64; dim];
        for r in data.chunks_exact(dim) {
            for ((m, s), v) in mu.iter_mut().zip(sq.iter_mut()).zip(r) {
                *m += f64::from(*v);
                *s += f64::from(*v) * f64::from(*v);
            }
        }
        let floor: Vec<f32> = mu
            .iter()
            .zip(&sq)
            .map(|(m, s)| {
                ((s / n as f64 - (m / n as f64).powi(2)).max(1e-12) * f64::from(VAR_FLOOR)) as f32
            })
            .collect();
        // Start: hard responsibilities from k-means.
        let assign = km.assign(data);
        let mut s0 = vec![0.0f64; k];
        let mut s1 = vec![0.0f64; k * dim];
        let mut s2 = vec![0.0f64; k * dim];
        for (r, a) in data.chunks_exact(dim).zip(&assign) {
            let j = a.0 as usize;
            s0[j] += 1.0;
            for t in 0..dim {
                let v = f64::from(r[t]);
                s1[j * dim + t] += v;
                s2[j * dim + t] += v * v;
            }
        }
        let mut gmm = m_step(&s0, &s1, &s2, n, dim, &floor, None)?;
        progress.set_length(max_iter as u64);
        progress.set_position(0);
        let mut prev_ll = f64::NEG_INFINITY;
        for _ in 0..max_iter {
            let (ll, s0, s1, s2) = gmm.e_step(data);
            gmm = m_step(&s0, &s1, &s2, n, dim, &floor, Some(&gmm))?;
            progress.inc(1);
            if ll - prev_ll < 1e-5 * ll.abs().max(1.0) {
                break;
            }
            prev_ll = ll;
        }
        Ok(gmm)
    }

    /// Number of components.
    pub fn k(&self) -> usize {
        self.weights.len()
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Mixture weights (sum 1).
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// Means, `k x dim`.
    pub fn means(&self) -> &[f32] {
        &self.means
    }

    /// Diagonal variances, `k x dim`.
    pub fn vars(&self) -> &[f32] {
        &self.vars
    }

    /// Posterior probabilities (responsibilities) of every row of `data`, `n x k`.
    pub fn posteriors(&self, data: &[f32]) -> Vec<f32> {
        let k = self.k();
        let mut out = Vec::with_capacity(data.len() / self.dim * k);
        for block in data.chunks(BLOCK * self.dim) {
            let (mut lp, _) = self.log_probs(block);
            for row in lp.chunks_exact_mut(k) {
                softmax(row);
            }
            out.extend_from_slice(&lp);
        }
        out
    }

    /// `[x^2, x]` rows of a block, and the `n x k` log joint densities.
    fn log_probs(&self, block: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let n = block.len() / self.dim;
        let z = lift(block, self.dim);
        let mut lp = matmul_nt(&z, n, &self.a, self.k(), 2 * self.dim);
        for row in lp.chunks_exact_mut(self.k()) {
            for (v, c) in row.iter_mut().zip(&self.c) {
                *v += c;
            }
        }
        (lp, z)
    }

    /// Mean log-likelihood and the sufficient statistics `sum g`, `sum g x`, `sum g x^2`.
    fn e_step(&self, data: &[f32]) -> (f64, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (k, d) = (self.k(), self.dim);
        let n = data.len() / d;
        let mut ll = 0.0f64;
        let mut s0 = vec![0.0f64; k];
        let mut s1 = vec![0.0f64; k * d];
        let mut s2 = vec![0.0f64; k * d];
        for block in data.chunks(BLOCK * d) {
            let nb = block.len() / d;
            let (mut lp, z) = self.log_probs(block);
            for row in lp.chunks_exact_mut(k) {
                ll += f64::from(softmax(row));
                for (s, g) in s0.iter_mut().zip(row.iter()) {
                    *s += f64::from(*g);
                }
            }
            let st = matmul_tn(&lp, nb, k, &z, 2 * d); // k x 2d: [sum g x^2, sum g x]
            for j in 0..k {
                for t in 0..d {
                    s2[j * d + t] += f64::from(st[j * 2 * d + t]);
                    s1[j * d + t] += f64::from(st[j * 2 * d + d + t]);
                }
            }
        }
        (ll / n.max(1) as f64, s0, s1, s2)
    }
}

/// In place: row -> softmax(row); returns log-sum-exp of the original row. Entries more than 30
/// below the maximum (relative weight < 1e-13) are set to zero without calling `exp`.
fn softmax(row: &mut [f32]) -> f32 {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for v in row.iter_mut() {
        let d = *v - m;
        *v = if d < -30.0 { 0.0 } else { d.exp() };
        s += *v;
    }
    row.iter_mut().for_each(|v| *v /= s);
    m + s.ln()
}

fn lift(block: &[f32], d: usize) -> Vec<f32> {
    let mut z = Vec::with_capacity(block.len() * 2);
    for r in block.chunks_exact(d) {
        z.extend(r.iter().map(|v| v * v));
        z.extend_from_slice(r);
    }
    z
}

/// Parameters from statistics. A component with (almost) no mass keeps its previous parameters
/// (or, at the start, the data's mean and floor-scaled spread) with a tiny weight.
fn m_step(
    s0: &[f64],
    s1: &[f64],
    s2: &[f64],
    n: usize,
    d: usize,
    floor: &[f32],
    prev: Option<&Gmm>,
) -> Result<Gmm, HandcraftedError> {
    let k = s0.len();
    let mut weights = Vec::with_capacity(k);
    let mut means = Vec::with_capacity(k * d);
    let mut vars = Vec::with_capacity(k * d);
    for j in 0..k {
        let nj = s0[j];
        if nj < 1e-6 {
            weights.push(1e-9);
            match prev {
                Some(p) => {
                    means.extend_from_slice(&p.means[j * d..(j + 1) * d]);
                    vars.extend_from_slice(&p.vars[j * d..(j + 1) * d]);
                }
                None => {
                    means.extend(std::iter::repeat_n(0.0, d));
                    vars.extend(floor.iter().map(|f| f / VAR_FLOOR));
                }
            }
            continue;
        }
        weights.push((nj / n as f64) as f32);
        for t in 0..d {
            let m = s1[j * d + t] / nj;
            let v = (s2[j * d + t] / nj - m * m) as f32;
            means.push(m as f32);
            vars.push(v.max(floor[t]));
        }
    }
    let total: f32 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
    Gmm::from_parts(weights, means, vars)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr_free::gauss;

    /// Box-Muller normal samples without another crate.
    mod rand_distr_free {
        use rand::Rng;
        pub fn gauss(rng: &mut impl Rng) -> f32 {
            let u1: f32 = rng.random_range(f32::EPSILON..1.0);
            let u2: f32 = rng.random();
            (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        }
    }

    #[test]
    fn recovers_known_means_variances_and_weights() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let truth = [
            ([0.0f32, 0.0], [1.0f32, 0.25], 0.5f32),
            ([8.0, 3.0], [0.5, 2.0], 0.3),
            ([-6.0, 9.0], [2.0, 1.0], 0.2),
        ];
        let mut data = Vec::new();
        for i in 0..6000 {
            let f = (i % 10) as f32 / 10.0;
            let (m, v, _) = if f < 0.5 {
                truth[0]
            } else if f < 0.8 {
                truth[1]
            } else {
                truth[2]
            };
            data.push(m[0] + v[0].sqrt() * gauss(&mut rng));
            data.push(m[1] + v[1].sqrt() * gauss(&mut rng));
        }
        let g = Gmm::train(&data, 2, 3, 100, 9, &indicatif::ProgressBar::hidden()).expect("fit");
        for (m, v, w) in truth {
            let j = (0..3)
                .min_by(|&a, &b| {
                    let da =
                        (g.means()[a * 2] - m[0]).powi(2) + (g.means()[a * 2 + 1] - m[1]).powi(2);
                    let db =
                        (g.means()[b * 2] - m[0]).powi(2) + (g.means()[b * 2 + 1] - m[1]).powi(2);
                    da.total_cmp(&db)
                })
                .expect("3 components");
            assert!(
                (g.means()[j * 2] - m[0]).abs() < 0.1 && (g.means()[j * 2 + 1] - m[1]).abs() < 0.1,
                "{:?}",
                g.means()
            );
            assert!(
                (g.vars()[j * 2] / v[0] - 1.0).abs() < 0.1
                    && (g.vars()[j * 2 + 1] / v[1] - 1.0).abs() < 0.1,
                "{:?}",
                g.vars()
            );
            assert!((g.weights()[j] - w).abs() < 0.02, "{:?}", g.weights());
        }
        let p = g.posteriors(&data[..20]);
        for row in p.chunks(3) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        assert!(Gmm::from_parts(vec![1.0], vec![0.0], vec![0.0]).is_err());
    }
}
