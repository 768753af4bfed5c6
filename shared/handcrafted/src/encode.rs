//! The three aggregations of local descriptors into one image vector.

use rayon::prelude::*;

use crate::linalg::{l2_normalise, signed_sqrt};
use crate::{Gmm, KMeans};

/// Bag of visual words: each descriptor votes for its nearest word (hard assignment); the
/// `k`-bin histogram is L2-normalised. No descriptors -> the zero vector.
pub fn bovw_encode(descs: &[f32], words: &KMeans) -> Vec<f32> {
    let mut h = vec![0.0f32; words.k()];
    for (w, _) in words.assign(descs) {
        if let Some(b) = h.get_mut(w as usize) {
            *b += 1.0;
        }
    }
    l2_normalise(&mut h);
    h
}

/// VLAD (Jégou et al. 2010) with the normalisations of Arandjelović & Zisserman 2013: residuals
/// to the nearest centre summed per centre (`k x d`, centre-major), each centre's block
/// L2-normalised (intra-normalisation), then signed square root, then global L2.
pub fn vlad_encode(descs: &[f32], centres: &KMeans) -> Vec<f32> {
    let (k, d) = (centres.k(), centres.dim());
    let mut v = vec![0.0f32; k * d];
    let c = centres.centres();
    for (x, (j, _)) in descs.chunks_exact(d).zip(centres.assign(descs)) {
        let j = j as usize;
        for ((acc, xv), cv) in v[j * d..(j + 1) * d].iter_mut().zip(x).zip(&c[j * d..(j + 1) * d]) {
            *acc += xv - cv;
        }
    }
    for block in v.chunks_exact_mut(d) {
        l2_normalise(block);
    }
    signed_sqrt(&mut v);
    l2_normalise(&mut v);
    v
}

/// Posteriors below this are ignored when accumulating Fisher-vector statistics (VLFeat
/// `vl_fisher` skips small posteriors in the same way; typically one to a few components per
/// descriptor remain).
pub const FV_MIN_POSTERIOR: f32 = 1e-4;

/// Improved Fisher vector (Perronnin et al. 2010): gradients with respect to the means and the
/// (diagonal) variances of the GMM, `[u_1 .. u_k, v_1 .. v_k]`, each `d` long,
///
/// `u_k = 1/(n sqrt w_k) sum_i g_ik (x_i - m_k) / sigma_k`,
/// `v_k = 1/(n sqrt(2 w_k)) sum_i g_ik ((x_i - m_k)^2 / sigma_k^2 - 1)`,
///
/// then signed square root and L2. Posteriors below `FV_MIN_POSTERIOR` are skipped.
pub fn fisher_encode(descs: &[f32], gmm: &Gmm) -> Vec<f32> {
    let (k, d) = (gmm.k(), gmm.dim());
    let n = descs.len() / d;
    let mut fv = vec![0.0f32; 2 * k * d];
    if n == 0 {
        return fv;
    }
    let post = gmm.posteriors(descs);
    let (means, vars, weights) = (gmm.means(), gmm.vars(), gmm.weights());
    let inv_sd: Vec<f32> = vars.iter().map(|v| 1.0 / v.sqrt()).collect();
    // Per fixed-size chunk of descriptors (in parallel), sums of g * u and g * (u^2 - 1) with
    // u = (x - m) / sigma; chunks are then added in order, so the result is deterministic.
    const CHUNK: usize = 1024;
    let partial: Vec<Vec<f32>> = descs
        .par_chunks(CHUNK * d)
        .zip(post.par_chunks(CHUNK * k))
        .map(|(xs, gs)| {
            let mut acc = vec![0.0f32; 2 * k * d];
            for (x, g) in xs.chunks_exact(d).zip(gs.chunks_exact(k)) {
                for (j, &gj) in g.iter().enumerate() {
                    if gj < FV_MIN_POSTERIOR {
                        continue;
                    }
                    let m = &means[j * d..(j + 1) * d];
                    let is = &inv_sd[j * d..(j + 1) * d];
                    let (mu_part, var_part) = acc.split_at_mut(k * d);
                    let au = &mut mu_part[j * d..(j + 1) * d];
                    let av = &mut var_part[j * d..(j + 1) * d];
                    for t in 0..d {
                        let u = (x[t] - m[t]) * is[t];
                        au[t] += gj * u;
                        av[t] += gj * (u * u - 1.0);
                    }
                }
            }
            acc
        })
        .collect();
    for p in partial {
        for (f, v) in fv.iter_mut().zip(p) {
            *f += v;
        }
    }
    let inv_n = 1.0 / n as f32;
    for j in 0..k {
        let w = weights[j];
        let cu = inv_n / w.sqrt();
        let cv = inv_n / (2.0 * w).sqrt();
        fv[j * d..(j + 1) * d].iter_mut().for_each(|v| *v *= cu);
        fv[k * d + j * d..k * d + (j + 1) * d].iter_mut().for_each(|v| *v *= cv);
    }
    signed_sqrt(&mut fv);
    l2_normalise(&mut fv);
    fv
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(v: &[f32]) -> f32 {
        v.iter().map(|x| x * x).sum::<f32>().sqrt()
    }

    #[test]
    fn bovw_counts_votes() {
        let words = KMeans::from_centres(vec![0.0, 0.0, 1.0, 1.0], 2).expect("ok");
        let h = bovw_encode(&[0.1, 0.0, 0.9, 1.0, 1.0, 0.8, 0.0, 0.2, 0.1, 0.1], &words);
        // 3 votes for word 0, 2 for word 1.
        assert!(
            (h[0] - 3.0 / 13f32.sqrt()).abs() < 1e-6 && (h[1] - 2.0 / 13f32.sqrt()).abs() < 1e-6
        );
        assert_eq!(bovw_encode(&[], &words), vec![0.0, 0.0]);
    }

    #[test]
    fn vlad_is_unit_and_matches_hand_computation() {
        let c = KMeans::from_centres(vec![0.0, 0.0, 10.0, 10.0], 2).expect("ok");
        // Residuals to centre 0: (1,0)+(0,1) = (1,1); to centre 1: (0,-3).
        let v = vlad_encode(&[1.0, 0.0, 0.0, 1.0, 10.0, 7.0], &c);
        assert_eq!(v.len(), 4);
        assert!((norm(&v) - 1.0).abs() < 1e-6);
        // intra: (0.707, 0.707), (0, -1); sqrt: (0.841, 0.841), (0, -1); L2 over sqrt(2.414).
        let s = 0.5f32.sqrt().sqrt();
        let t = (2.0 * s * s + 1.0).sqrt();
        let want = [s / t, s / t, 0.0, -1.0 / t];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn fisher_is_unit_with_right_dim_and_zero_at_the_mean() {
        let g = Gmm::from_parts(vec![0.5, 0.5], vec![0.0, 0.0, 5.0, 5.0], vec![1.0, 1.0, 2.0, 2.0])
            .expect("ok");
        let fv = fisher_encode(&[0.5, -0.2, 4.0, 6.0, 5.5, 5.1], &g);
        assert_eq!(fv.len(), 2 * 2 * 2);
        assert!((norm(&fv) - 1.0).abs() < 1e-5);
        // A single descriptor exactly at a far-separated mean: mean gradient ~ 0.
        let fv = fisher_encode(&[0.0, 0.0], &g);
        assert!(fv[0].abs() < 1e-3 && fv[1].abs() < 1e-3, "{fv:?}");
        assert!(fisher_encode(&[], &g).iter().all(|v| *v == 0.0));
        // Hand computation for one descriptor far from component 1: g = (1, ~0).
        let x = [1.0f32, -2.0];
        let fv = fisher_encode(&x, &g);
        let c = 1.0 / 0.5f32.sqrt();
        let raw =
            [c * 1.0, c * -2.0, 0.0, 0.0, c / 2f32.sqrt() * 0.0, c / 2f32.sqrt() * 3.0, 0.0, 0.0];
        let mut want: Vec<f32> = raw.iter().map(|v: &f32| v.signum() * v.abs().sqrt()).collect();
        let nn = norm(&want);
        want.iter_mut().for_each(|v| *v /= nn);
        for (a, b) in fv.iter().zip(&want) {
            assert!((a - b).abs() < 1e-3, "{fv:?} vs {want:?}");
        }
    }
}
