//! The three aggregations of local descriptors into one image vector.

use crate::linalg::{l2_normalise, matmul_tn, signed_sqrt};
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

/// Improved Fisher vector (Perronnin et al. 2010): gradients with respect to the means and the
/// (diagonal) variances of the GMM, `[u_1 .. u_k, v_1 .. v_k]`, each `d` long,
///
/// `u_k = 1/(n sqrt w_k) sum_i g_ik (x_i - m_k) / sigma_k`,
/// `v_k = 1/(n sqrt(2 w_k)) sum_i g_ik ((x_i - m_k)^2 / sigma_k^2 - 1)`,
///
/// then signed square root and L2. Computed from the statistics `sum g`, `sum g x`, `sum g x^2`
/// (one matrix product).
pub fn fisher_encode(descs: &[f32], gmm: &Gmm) -> Vec<f32> {
    let (k, d) = (gmm.k(), gmm.dim());
    let n = descs.len() / d;
    let mut fv = vec![0.0f32; 2 * k * d];
    if n == 0 {
        return fv;
    }
    let post = gmm.posteriors(descs);
    let mut z = Vec::with_capacity(n * (2 * d + 1));
    for x in descs.chunks_exact(d) {
        z.push(1.0);
        z.extend_from_slice(x);
        z.extend(x.iter().map(|v| v * v));
    }
    let st = matmul_tn(&post, n, k, &z, 2 * d + 1); // k x (1 + d + d)
    let (means, vars, weights) = (gmm.means(), gmm.vars(), gmm.weights());
    let inv_n = 1.0 / n as f64;
    for j in 0..k {
        let row = &st[j * (2 * d + 1)..(j + 1) * (2 * d + 1)];
        let s0 = f64::from(row[0]);
        let w = f64::from(weights[j]);
        let cu = inv_n / w.sqrt();
        let cv = inv_n / (2.0 * w).sqrt();
        for t in 0..d {
            let s1 = f64::from(row[1 + t]);
            let s2 = f64::from(row[1 + d + t]);
            let m = f64::from(means[j * d + t]);
            let var = f64::from(vars[j * d + t]);
            let sd = var.sqrt();
            fv[j * d + t] = (cu * (s1 - m * s0) / sd) as f32;
            fv[k * d + j * d + t] = (cv * ((s2 - 2.0 * m * s1 + m * m * s0) / var - s0)) as f32;
        }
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
        assert!((h[0] - 3.0 / 13f32.sqrt()).abs() < 1e-6 && (h[1] - 2.0 / 13f32.sqrt()).abs() < 1e-6);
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
        let g = Gmm::from_parts(vec![0.5, 0.5], vec![0.0, 0.0, 5.0, 5.0], vec![1.0, 1.0, 2.0, 2.0]).expect("ok");
        let fv = fisher_encode(&[0.5, -0.2, 4.0, 6.0, 5.5, 5.1], &g);
        assert_eq!(fv.len(), 2 * 2 * 2);
        assert!((norm(&fv) - 1.0).abs() < 1e-5);
        // A single descriptor exactly at a far-separated mean: mean gradient ~ 0.
        let fv = fisher_encode(&[0.0, 0.0], &g);
        assert!(fv[0].abs() < 1e-3 && fv[1].abs() < 1e-3, "{fv:?}");
        assert!(fisher_encode(&[], &g).iter().all(|v| *v == 0.0));
    }
}
