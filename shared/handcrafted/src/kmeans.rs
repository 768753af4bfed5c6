//! Seeded k-means: k-means++ initialisation, then Lloyd iterations whose assignment step is one
//! matrix product per block of points (multi-threaded through `gemm`/rayon). Deterministic for a
//! given seed and input: every reduction runs in a fixed order.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::HandcraftedError;
use crate::linalg::{nearest, row_sq_norms};

/// k-means settings.
#[derive(Debug, Clone, PartialEq)]
pub struct KMeansParams {
    /// Number of centres.
    pub k: usize,
    /// Upper bound on Lloyd iterations.
    pub max_iter: usize,
    /// Stop when fewer than this fraction of points change centre in an iteration.
    pub tol: f64,
    /// k-means++ runs on at most `init_sample_per_centre * k` points (drawn with the seed).
    pub init_sample_per_centre: usize,
    /// Seed of every random choice.
    pub seed: u64,
}

impl KMeansParams {
    /// `k` centres, 30 iterations, tolerance 0.1 %, k-means++ on up to 32 k points.
    pub fn new(k: usize, seed: u64) -> Self {
        KMeansParams { k, max_iter: 30, tol: 1e-3, init_sample_per_centre: 32, seed }
    }
}

/// Trained k-means centres.
#[derive(Debug, Clone, PartialEq)]
pub struct KMeans {
    dim: usize,
    centres: Vec<f32>,
    norms: Vec<f32>,
}

fn fit_err(reason: String) -> HandcraftedError {
    HandcraftedError::Fit { model: "k-means", reason }
}

impl KMeans {
    /// Centres from raw values (`k * dim`), e.g. read from a file.
    pub fn from_centres(centres: Vec<f32>, dim: usize) -> Result<Self, HandcraftedError> {
        if dim == 0 || centres.is_empty() || !centres.len().is_multiple_of(dim) {
            return Err(fit_err(format!("{} values do not make {dim}-d centres", centres.len())));
        }
        if centres.iter().any(|v| !v.is_finite()) {
            return Err(fit_err("non-finite centre value".into()));
        }
        let norms = row_sq_norms(&centres, dim);
        Ok(KMeans { dim, centres, norms })
    }

    /// Clusters the `dim`-long rows of `data`.
    pub fn train(
        data: &[f32],
        dim: usize,
        params: &KMeansParams,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self, HandcraftedError> {
        let k = params.k;
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(fit_err(format!("{} values are not {dim}-d points", data.len())));
        }
        let n = data.len() / dim;
        if k == 0 || n < k {
            return Err(fit_err(format!("{n} points for {k} centres")));
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(fit_err("non-finite input value".into()));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        let mut km = KMeans::from_centres(
            plus_plus(data, dim, k, params.init_sample_per_centre, &mut rng),
            dim,
        )?;
        progress.set_length(params.max_iter as u64);
        progress.set_position(0);
        let mut prev: Vec<u32> = Vec::new();
        for _ in 0..params.max_iter {
            let assign = nearest(data, &km.centres, &km.norms, dim);
            let changed = if prev.is_empty() {
                n
            } else {
                assign.iter().zip(&prev).filter(|(a, p)| a.0 != **p).count()
            };
            prev = assign.iter().map(|a| a.0).collect();
            km = KMeans::from_centres(update(data, dim, k, &assign, &km.centres), dim)?;
            progress.inc(1);
            if (changed as f64) < params.tol * n as f64 {
                break;
            }
        }
        Ok(km)
    }

    /// Number of centres.
    pub fn k(&self) -> usize {
        self.norms.len()
    }

    /// Dimension of a centre.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The centres, row-major `k x dim`.
    pub fn centres(&self) -> &[f32] {
        &self.centres
    }

    /// Nearest centre of every row of `data` (and the squared distance to it).
    pub fn assign(&self, data: &[f32]) -> Vec<(u32, f32)> {
        nearest(data, &self.centres, &self.norms, self.dim)
    }
}

/// k-means++ (Arthur & Vassilvitskii 2007) on a seeded subsample.
fn plus_plus(
    data: &[f32],
    dim: usize,
    k: usize,
    per_centre: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let n = data.len() / dim;
    let m = n.min(per_centre.max(1) * k);
    let sample: Vec<usize> =
        if m == n { (0..n).collect() } else { rand::seq::index::sample(rng, n, m).into_vec() };
    let pts: Vec<&[f32]> = sample.iter().map(|&i| &data[i * dim..(i + 1) * dim]).collect();
    let sq = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
    let mut centres = Vec::with_capacity(k * dim);
    let first = rng.random_range(0..m);
    centres.extend_from_slice(pts[first]);
    let mut d2: Vec<f32> = pts.par_iter().map(|p| sq(p, pts[first])).collect();
    for _ in 1..k {
        let total: f64 = d2.iter().map(|v| f64::from(*v)).sum();
        let pick = if total > 0.0 {
            let mut r = rng.random::<f64>() * total;
            let mut idx = m - 1;
            for (i, v) in d2.iter().enumerate() {
                r -= f64::from(*v);
                if r < 0.0 {
                    idx = i;
                    break;
                }
            }
            idx
        } else {
            rng.random_range(0..m) // all points coincide with centres already: any point
        };
        let c = pts[pick];
        centres.extend_from_slice(c);
        d2.par_iter_mut().zip(pts.par_iter()).for_each(|(dv, p)| *dv = dv.min(sq(p, c)));
    }
    centres
}

/// New centres = means of their points. An empty centre takes the point farthest from its
/// centre (ties: lowest index), which is then no longer counted there.
fn update(data: &[f32], dim: usize, k: usize, assign: &[(u32, f32)], old: &[f32]) -> Vec<f32> {
    let mut sums = vec![0.0f64; k * dim];
    let mut counts = vec![0usize; k];
    for (p, a) in data.chunks_exact(dim).zip(assign) {
        let c = a.0 as usize;
        counts[c] += 1;
        for (s, v) in sums[c * dim..(c + 1) * dim].iter_mut().zip(p) {
            *s += f64::from(*v);
        }
    }
    let mut out = old.to_vec();
    let mut taken = vec![false; assign.len()];
    for c in 0..k {
        if counts[c] == 0 {
            let far = assign.iter().enumerate().filter(|(i, _)| !taken[*i]).fold(
                None::<(usize, f32)>,
                |best, (i, a)| match best {
                    Some((_, d)) if d >= a.1 => best,
                    _ => Some((i, a.1)),
                },
            );
            if let Some((i, _)) = far {
                taken[i] = true;
                out[c * dim..(c + 1) * dim].copy_from_slice(&data[i * dim..(i + 1) * dim]);
            }
        } else {
            let inv = 1.0 / counts[c] as f64;
            for (o, s) in out[c * dim..(c + 1) * dim].iter_mut().zip(&sums[c * dim..(c + 1) * dim])
            {
                *o = (s * inv) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three well separated blobs in 4-d.
    pub(crate) fn blobs(per: usize, seed: u64) -> (Vec<f32>, Vec<[f32; 4]>) {
        let means = vec![[0.0f32, 0.0, 0.0, 0.0], [10.0, 0.0, -5.0, 2.0], [-6.0, 8.0, 3.0, -4.0]];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut data = Vec::new();
        for i in 0..per * 3 {
            let m = means[i % 3];
            for v in m {
                data.push(v + rng.random_range(-1.0f32..1.0));
            }
        }
        (data, means)
    }

    #[test]
    fn separable_clusters_are_found() {
        let (data, means) = blobs(200, 1);
        let km =
            KMeans::train(&data, 4, &KMeansParams::new(3, 7), &indicatif::ProgressBar::hidden())
                .expect("fit");
        for m in &means {
            let best = km
                .centres()
                .chunks(4)
                .map(|c| c.iter().zip(m).map(|(a, b)| (a - b).powi(2)).sum::<f32>())
                .fold(f32::INFINITY, f32::min);
            assert!(best < 0.1, "no centre near {m:?}: {:?}", km.centres());
        }
        // Every point goes to the centre of its own blob: points i and i+3 share a centre.
        let a = km.assign(&data);
        for i in 0..a.len() - 3 {
            assert_eq!(a[i].0, a[i + 3].0);
        }
    }

    #[test]
    fn same_seed_same_centres_and_errors() {
        let (data, _) = blobs(100, 2);
        let p = KMeansParams::new(5, 11);
        let hid = indicatif::ProgressBar::hidden();
        let a = KMeans::train(&data, 4, &p, &hid).expect("fit");
        let b = KMeans::train(&data, 4, &p, &hid).expect("fit");
        assert_eq!(a, b);
        assert!(KMeans::train(&data[..8], 4, &p, &hid).is_err());
        assert!(KMeans::train(&[f32::NAN; 40], 4, &KMeansParams::new(2, 0), &hid).is_err());
    }
}
