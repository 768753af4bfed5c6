//! Training: PCA through the N x N Gram matrix (N training descriptors of d values, d up to
//! 50 176 and N a few thousand: the d x d covariance would hold 2.5 billion values), with
//! regularised whitening; and the data-independent orthogonal random projection.
//!
//! PCA: with the centred data `Xc` (N x d), `G = Xc Xcᵀ = U Λ Uᵀ` has the same non-zero
//! eigenvalues as `Xcᵀ Xc`, whose unit eigenvectors are `vᵢ = Xcᵀ uᵢ / sqrt(Λᵢ)`; the covariance's
//! eigenvalues are `λᵢ = Λᵢ / (N - 1)`. Cost: one N x N x d GEMM, one N x N symmetric
//! eigen-decomposition (nalgebra), one D x d x N GEMM.
//!
//! Whitening rule: output `i` is weighted by `1 / sqrt(λᵢ + ρ · λ̄)`, where `λ̄` is the mean of
//! the kept eigenvalues and `ρ` the shrinkage. `ρ = 0` is full whitening (every direction gets
//! unit variance, the noisy small-eigenvalue ones included); large `ρ` tends to plain PCA (all
//! weights equal up to a factor the final L2 normalisation removes). The regulariser is relative
//! to the spectrum, so the rule does not depend on the descriptors' scale.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{ProjectionError, Result};
use crate::linalg::{self, Threads};
use crate::projection::{Kind, Meta, Projection};

/// Settings of [`train_pca`].
#[derive(Clone, Debug, PartialEq)]
pub struct PcaParams {
    /// D: the output dimension (at most N - 1 for N training descriptors).
    pub dim: usize,
    /// Whitening shrinkage ρ (module docs); `None`: no whitening (plain PCA).
    pub shrinkage: Option<f64>,
    /// Signed square root (then L2) of the input before the projection.
    pub input_sqrt: bool,
    /// Signed square root of the output before its L2 normalisation.
    pub output_sqrt: bool,
    /// L2 normalisation of the output.
    pub output_l2: bool,
}

/// What the projection is for: the model and layer, and its training data in words.
#[derive(Clone, Debug, PartialEq)]
pub struct Purpose {
    /// The model (`squeezenet`).
    pub model: String,
    /// The layer (`pool5`).
    pub layer: String,
    /// The training data, in words.
    pub training: String,
}

fn train_err(m: String) -> ProjectionError {
    ProjectionError::Training(m)
}

const TRAINED: &str = "<trained>";

/// PCA with regularised whitening of `data` (`rows x input_dim`, row-major), stored with
/// half-precision directions.
pub fn train_pca(
    data: &[f32],
    input_dim: usize,
    params: &PcaParams,
    purpose: Purpose,
) -> Result<Projection> {
    if input_dim == 0 || !data.len().is_multiple_of(input_dim) {
        return Err(train_err(format!(
            "{} values is not a whole number of {input_dim}-d rows",
            data.len()
        )));
    }
    let n = data.len() / input_dim;
    let d = input_dim;
    let k = params.dim;
    if k == 0 || k >= n || k > d {
        return Err(train_err(format!(
            "--dim {k}: PCA of {n} descriptors of {d} values gives at most {} components (N - 1)",
            n.saturating_sub(1).min(d)
        )));
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(train_err(format!("training descriptor {} holds a non-finite value", i / d)));
    }
    if let Some(r) = params.shrinkage.filter(|r| !(r.is_finite() && *r >= 0.0)) {
        return Err(train_err(format!("shrinkage {r}: must be finite and >= 0")));
    }
    // Input transform, then centre.
    let mut x = data.to_vec();
    if params.input_sqrt {
        x.par_chunks_mut(d).for_each(|r| {
            linalg::signed_sqrt(r);
            linalg::l2_normalise(r);
        });
    }
    let mean: Vec<f32> = (0..d)
        .into_par_iter()
        .map(|j| {
            (x.iter().skip(j).step_by(d).map(|v| f64::from(*v)).sum::<f64>() / n as f64) as f32
        })
        .collect();
    x.par_chunks_mut(d).for_each(|r| r.iter_mut().zip(&mean).for_each(|(v, m)| *v -= m));
    // Gram matrix and its eigen-decomposition.
    let mut g = vec![0f32; n * n];
    linalg::mul_abt(&x, &x, &mut g, n, n, d, Threads::Pool);
    let gm = nalgebra::DMatrix::<f64>::from_fn(n, n, |i, j| {
        0.5 * (f64::from(g[i * n + j]) + f64::from(g[j * n + i]))
    });
    drop(g);
    let eig = nalgebra::SymmetricEigen::new(gm);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let top: Vec<usize> = order[..k].to_vec();
    let big = eig.eigenvalues[order[0]];
    let last = eig.eigenvalues[top[k - 1]];
    if big.is_nan() || big <= 0.0 || last <= big * 1e-9 {
        return Err(train_err(format!(
            "--dim {k}: the training descriptors span fewer than {k} directions (eigenvalue {k} is {last:.3e} of the largest's {big:.3e}): use fewer dimensions or more varied images"
        )));
    }
    // Directions: vᵢ = Xcᵀ uᵢ / sqrt(Λᵢ), as (D x N) · (N x d).
    let mut ut = vec![0f32; k * n];
    for (i, &c) in top.iter().enumerate() {
        let inv = 1.0 / eig.eigenvalues[c].sqrt();
        for r in 0..n {
            ut[i * n + r] = (eig.eigenvectors[(r, c)] * inv) as f32;
        }
    }
    let mut directions = vec![0f32; k * d];
    linalg::mul_ab(&ut, &x, &mut directions, k, d, n, Threads::Pool);
    drop(x);
    directions.par_chunks_mut(d).for_each(linalg::l2_normalise);
    let variance: Vec<f32> =
        top.iter().map(|&c| (eig.eigenvalues[c] / (n - 1) as f64) as f32).collect();
    let (scale, whitening) = match params.shrinkage {
        None => (vec![1.0; k], "none".to_string()),
        Some(rho) => {
            let mean_var = variance.iter().map(|v| f64::from(*v)).sum::<f64>() / k as f64;
            let eps = rho * mean_var;
            let s = variance.iter().map(|v| (1.0 / (f64::from(*v) + eps).sqrt()) as f32).collect();
            (s, format!("shrinkage {rho} (weight 1/sqrt(variance + {rho} x mean variance))"))
        }
    };
    // Scale-free weights: the largest is 1 (the output is L2-normalised anyway).
    let top_scale = scale.iter().fold(0f32, |a, b| a.max(*b));
    let scale = scale.iter().map(|s| s / top_scale).collect();
    let meta = Meta {
        model: purpose.model,
        layer: purpose.layer,
        kind: Kind::Pca,
        training: purpose.training,
        input_sqrt: params.input_sqrt,
        output_sqrt: params.output_sqrt,
        output_l2: params.output_l2,
        whitening,
    };
    Projection::from_parts(
        meta,
        d,
        k,
        mean,
        directions,
        true,
        scale,
        variance,
        std::path::Path::new(TRAINED),
    )
}

/// A random `output_dim x input_dim` matrix with orthonormal rows (Gaussian entries from
/// ChaCha8 seeded with `seed`, orthonormalised by Gram-Schmidt applied twice): needs no
/// training data, preserves distances up to the Johnson-Lindenstrauss distortion.
pub fn random_orthogonal(
    input_dim: usize,
    output_dim: usize,
    seed: u64,
    input_sqrt: bool,
    output_sqrt: bool,
    purpose: Purpose,
) -> Result<Projection> {
    let (d, k) = (input_dim, output_dim);
    if k == 0 || k > d {
        return Err(train_err(format!("--dim {k}: need 1 <= dim <= {d} (the layer's size)")));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows: Vec<Vec<f64>> = (0..k)
        .map(|_| {
            (0..d)
                .map(|_| {
                    // Box-Muller: one standard normal from two uniforms.
                    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
                    let u2: f64 = rng.random();
                    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                })
                .collect()
        })
        .collect();
    for i in 0..k {
        for _pass in 0..2 {
            let (done, rest) = rows.split_at_mut(i);
            let r = &mut rest[0];
            let coef: Vec<f64> =
                done.par_iter().map(|q| q.iter().zip(r.iter()).map(|(a, b)| a * b).sum()).collect();
            for (q, c) in done.iter().zip(&coef) {
                r.iter_mut().zip(q).for_each(|(v, qv)| *v -= c * qv);
            }
        }
        let norm = rows[i].iter().map(|v| v * v).sum::<f64>().sqrt();
        rows[i].iter_mut().for_each(|v| *v /= norm);
    }
    let directions: Vec<f32> = rows.iter().flatten().map(|v| *v as f32).collect();
    let meta = Meta {
        model: purpose.model,
        layer: purpose.layer,
        kind: Kind::RandomOrthogonal,
        training: format!("{} (data-independent: seed {seed})", purpose.training),
        input_sqrt,
        output_sqrt,
        output_l2: true,
        whitening: "none".into(),
    };
    Projection::from_parts(
        meta,
        d,
        k,
        vec![0.0; d],
        directions,
        true,
        vec![1.0; k],
        vec![0.0; k],
        std::path::Path::new(TRAINED),
    )
}

/// Default: signed square root of the input (docs/algorithms/projection.md).
pub const DEFAULT_INPUT_SQRT: bool = true;
/// Default: signed square root of the output.
pub const DEFAULT_OUTPUT_SQRT: bool = false;
/// Default: L2 normalisation of the output.
pub const DEFAULT_OUTPUT_L2: bool = true;
