//! Vocabularies: the learned parts of BoVW, VLAD and FV, their training and their file format.
//!
//! # File format (version 1, all integers and floats little-endian)
//!
//! ```text
//! magic      8 bytes  "DJVVOCAB"
//! version    u32      1
//! method     u32      1 = bovw, 2 = vlad, 3 = fv
//! seed       u64      the training seed
//! sift       u32 max_side, u32 step, u32 n, n x u32 bin_sizes, f32 magnif,
//!            f32 contrast_threshold, f32 window_sigma
//! pca        u32 flag; if 1: u32 in_dim, u32 out_dim, f32[in_dim] mean, f32[out_dim*in_dim] components
//! kmeans     u32 flag; if 1: u32 k, u32 dim, f32[k*dim] centres
//! gmm        u32 flag; if 1: u32 k, u32 dim, f32[k] weights, f32[k*dim] means, f32[k*dim] variances
//! checksum   u32      CRC-32C of every byte before it
//! ```
//!
//! BoVW has kmeans (1024 x 128), VLAD pca (128 -> 80) and kmeans (256 x 80), FV pca and gmm
//! (256 x 80). Loading checks the magic, version, checksum, that the parts match the method and
//! its dimensions, and that every value is finite.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::sift::SIFT_DIM;
use crate::{
    BOVW_WORDS, DenseSift, FV_COMPONENTS, Gmm, HandcraftedError, KMeans, KMeansParams, Method,
    PCA_DIM, Pca, SiftParams, VLAD_CENTRES, bovw_encode, fisher_encode, vlad_encode,
};

const MAGIC: &[u8; 8] = b"DJVVOCAB";
const VERSION: u32 = 1;

/// Training settings beyond the method and the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingParams {
    /// Dense-SIFT settings (stored in the vocabulary; encoding uses them).
    pub sift: SiftParams,
    /// At most this many SIFT descriptors are used, drawn evenly (seeded) from the images.
    pub max_descriptors: usize,
    /// Lloyd iterations of k-means.
    pub kmeans_iters: usize,
    /// EM iterations of the GMM.
    pub gmm_iters: usize,
}

impl Default for TrainingParams {
    fn default() -> Self {
        TrainingParams {
            sift: SiftParams::default(),
            max_descriptors: 100_000,
            kmeans_iters: 30,
            gmm_iters: 30,
        }
    }
}

/// The learned part of BoVW, VLAD or FV.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    method: Method,
    seed: u64,
    sift: SiftParams,
    pca: Option<Pca>,
    kmeans: Option<KMeans>,
    gmm: Option<Gmm>,
}

impl Vocabulary {
    /// Trains the vocabulary of `method` (not GIST) on `images` with default settings.
    /// Reproducible: the same images and seed give the same vocabulary.
    pub fn train(
        method: Method,
        images: &[image::RgbImage],
        seed: u64,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self, HandcraftedError> {
        Self::train_with(method, images, &TrainingParams::default(), seed, progress)
    }

    /// [`train`](Self::train) with explicit settings.
    pub fn train_with(
        method: Method,
        images: &[image::RgbImage],
        params: &TrainingParams,
        seed: u64,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self, HandcraftedError> {
        train_inner(
            method,
            images.len(),
            &|i| images.get(i).cloned().ok_or_else(|| out_of_range(i)),
            params,
            seed,
            progress,
        )
    }

    /// Trains from image files, decoded one at a time (errors name the file).
    pub fn train_from_paths<P: AsRef<Path> + Sync>(
        method: Method,
        paths: &[P],
        params: &TrainingParams,
        seed: u64,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self, HandcraftedError> {
        let load = |i: usize| -> Result<image::RgbImage, HandcraftedError> {
            let Some(p) = paths.get(i) else { return Err(out_of_range(i)) };
            let p = p.as_ref();
            image::open(p)
                .map(|im| im.to_rgb8())
                .map_err(|source| HandcraftedError::Decode { path: p.to_path_buf(), source })
        };
        train_inner(method, paths.len(), &load, params, seed, progress)
    }

    /// The method this vocabulary serves.
    pub fn method(&self) -> Method {
        self.method
    }

    /// The seed it was trained with.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The dense-SIFT settings it was trained with.
    pub fn sift_params(&self) -> &SiftParams {
        &self.sift
    }

    /// The PCA (VLAD, FV).
    pub fn pca(&self) -> Option<&Pca> {
        self.pca.as_ref()
    }

    /// The k-means words / centres (BoVW, VLAD).
    pub fn kmeans(&self) -> Option<&KMeans> {
        self.kmeans.as_ref()
    }

    /// The GMM (FV).
    pub fn gmm(&self) -> Option<&Gmm> {
        self.gmm.as_ref()
    }

    /// Encodes `n x 128` SIFT descriptors into the method's final vector.
    pub fn encode(&self, sift: &[f32]) -> Result<Vec<f32>, HandcraftedError> {
        let missing = || HandcraftedError::MissingVocabulary { method: self.method };
        if !sift.len().is_multiple_of(SIFT_DIM) {
            return Err(HandcraftedError::Fit {
                model: "encoding",
                reason: format!("{} values are not 128-d SIFT", sift.len()),
            });
        }
        let v = match self.method {
            Method::Gist => return Err(HandcraftedError::UnexpectedVocabulary),
            Method::Bovw => bovw_encode(sift, self.kmeans.as_ref().ok_or_else(missing)?),
            Method::Vlad => {
                let pca = self.pca.as_ref().ok_or_else(missing)?;
                vlad_encode(&pca.project(sift), self.kmeans.as_ref().ok_or_else(missing)?)
            }
            Method::Fv => {
                let pca = self.pca.as_ref().ok_or_else(missing)?;
                fisher_encode(&pca.project(sift), self.gmm.as_ref().ok_or_else(missing)?)
            }
        };
        Ok(v)
    }

    /// Writes the vocabulary in the format above.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), HandcraftedError> {
        let path = path.as_ref();
        let mut b = Vec::new();
        b.extend_from_slice(MAGIC);
        put_u32(&mut b, VERSION);
        put_u32(&mut b, self.method.code());
        b.extend_from_slice(&self.seed.to_le_bytes());
        let s = &self.sift;
        put_u32(&mut b, s.max_side as u32);
        put_u32(&mut b, s.step as u32);
        put_u32(&mut b, s.bin_sizes.len() as u32);
        for &bs in &s.bin_sizes {
            put_u32(&mut b, bs as u32);
        }
        put_f32s(&mut b, &[s.magnif, s.contrast_threshold, s.window_sigma]);
        match &self.pca {
            Some(p) => {
                put_u32(&mut b, 1);
                put_u32(&mut b, p.in_dim() as u32);
                put_u32(&mut b, p.out_dim() as u32);
                put_f32s(&mut b, p.mean());
                put_f32s(&mut b, p.components());
            }
            None => put_u32(&mut b, 0),
        }
        match &self.kmeans {
            Some(k) => {
                put_u32(&mut b, 1);
                put_u32(&mut b, k.k() as u32);
                put_u32(&mut b, k.dim() as u32);
                put_f32s(&mut b, k.centres());
            }
            None => put_u32(&mut b, 0),
        }
        match &self.gmm {
            Some(g) => {
                put_u32(&mut b, 1);
                put_u32(&mut b, g.k() as u32);
                put_u32(&mut b, g.dim() as u32);
                put_f32s(&mut b, g.weights());
                put_f32s(&mut b, g.means());
                put_f32s(&mut b, g.vars());
            }
            None => put_u32(&mut b, 0),
        }
        let crc = crc32c::crc32c(&b);
        put_u32(&mut b, crc);
        std::fs::write(path, &b)
            .map_err(|source| HandcraftedError::Io { path: path.to_path_buf(), source })
    }

    /// Reads a vocabulary written by [`save`](Self::save), checking everything listed above.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, HandcraftedError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path)
            .map_err(|source| HandcraftedError::Io { path: path.to_path_buf(), source })?;
        parse(&bytes)
            .map_err(|reason| HandcraftedError::Format { path: path.to_path_buf(), reason })
    }
}

fn out_of_range(i: usize) -> HandcraftedError {
    HandcraftedError::Io {
        path: PathBuf::from(format!("<image {i}>")),
        source: std::io::Error::other("image index out of range"),
    }
}

type Source<'a> = dyn Fn(usize) -> Result<image::RgbImage, HandcraftedError> + Sync + 'a;

fn train_inner(
    method: Method,
    n_images: usize,
    source: &Source<'_>,
    params: &TrainingParams,
    seed: u64,
    progress: &indicatif::ProgressBar,
) -> Result<Vocabulary, HandcraftedError> {
    let fail = |reason: String| HandcraftedError::Training { method, reason };
    if method == Method::Gist {
        return Err(HandcraftedError::UnexpectedVocabulary);
    }
    if n_images == 0 {
        return Err(fail("no training images".into()));
    }
    // 1. Dense SIFT, a seeded even share of descriptors per image.
    let sift = DenseSift::new(params.sift.clone());
    let quota = params.max_descriptors.div_ceil(n_images).max(1);
    progress.set_message(format!("{method}: dense SIFT on {n_images} training images"));
    progress.set_length(n_images as u64);
    progress.set_position(0);
    let per_image: Vec<Vec<f32>> = (0..n_images)
        .into_par_iter()
        .map(|i| {
            let img = source(i)?;
            let d = sift.describe_rgb(&img)?;
            progress.inc(1);
            let n = d.len() / SIFT_DIM;
            if n <= quota {
                return Ok(d);
            }
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut idx = sample(&mut rng, n, quota).into_vec();
            idx.sort_unstable();
            Ok(idx
                .iter()
                .flat_map(|&j| d[j * SIFT_DIM..(j + 1) * SIFT_DIM].iter().copied())
                .collect())
        })
        .collect::<Result<_, HandcraftedError>>()?;
    let descs = per_image.concat();
    let n = descs.len() / SIFT_DIM;
    let need = match method {
        Method::Bovw => BOVW_WORDS,
        Method::Vlad => VLAD_CENTRES,
        _ => FV_COMPONENTS,
    };
    if n < 2 * need {
        return Err(fail(format!(
            "only {n} SIFT descriptors from {n_images} images, need at least {}",
            2 * need
        )));
    }
    let wrap = |e: HandcraftedError| match e {
        HandcraftedError::Fit { .. } => fail(e.to_string()),
        other => other,
    };
    let mut vocab =
        Vocabulary { method, seed, sift: params.sift.clone(), pca: None, kmeans: None, gmm: None };
    match method {
        Method::Gist => {}
        Method::Bovw => {
            progress.set_message(format!("bovw: k-means {BOVW_WORDS} words on {n} descriptors"));
            let p = KMeansParams {
                max_iter: params.kmeans_iters,
                ..KMeansParams::new(BOVW_WORDS, seed)
            };
            vocab.kmeans = Some(KMeans::train(&descs, SIFT_DIM, &p, progress).map_err(wrap)?);
        }
        Method::Vlad | Method::Fv => {
            progress.set_message(format!("{method}: PCA 128 -> {PCA_DIM} on {n} descriptors"));
            let pca = Pca::train(&descs, SIFT_DIM, PCA_DIM).map_err(wrap)?;
            let reduced = pca.project(&descs);
            vocab.pca = Some(pca);
            if method == Method::Vlad {
                progress.set_message(format!(
                    "vlad: k-means {VLAD_CENTRES} centres on {n} descriptors"
                ));
                let p = KMeansParams {
                    max_iter: params.kmeans_iters,
                    ..KMeansParams::new(VLAD_CENTRES, seed)
                };
                vocab.kmeans = Some(KMeans::train(&reduced, PCA_DIM, &p, progress).map_err(wrap)?);
            } else {
                progress.set_message(format!(
                    "fv: GMM {FV_COMPONENTS} diagonal components on {n} descriptors"
                ));
                vocab.gmm = Some(
                    Gmm::train(&reduced, PCA_DIM, FV_COMPONENTS, params.gmm_iters, seed, progress)
                        .map_err(wrap)?,
                );
            }
        }
    }
    Ok(vocab)
}

fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}

fn put_f32s(b: &mut Vec<u8>, vs: &[f32]) {
    for v in vs {
        b.extend_from_slice(&v.to_le_bytes());
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], String> {
        let end = self.pos.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(format!(
                "truncated: {what} needs {n} bytes at offset {}, file has {}",
                self.pos,
                self.bytes.len()
            ));
        };
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let s = self.take(4, what)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }

    fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, String> {
        let bytes = n.checked_mul(4).ok_or_else(|| format!("{what}: size overflow"))?;
        let s = self.take(bytes, what)?;
        let v: Vec<f32> =
            s.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(format!("{what}: value {i} is {}", v[i]));
        }
        Ok(v)
    }

    fn dims(&mut self, what: &str) -> Result<(usize, usize), String> {
        let a = self.u32(what)? as usize;
        let b = self.u32(what)? as usize;
        if a == 0 || b == 0 || a.saturating_mul(b) > 1 << 26 {
            return Err(format!("{what}: implausible size {a} x {b}"));
        }
        Ok((a, b))
    }
}

fn parse(bytes: &[u8]) -> Result<Vocabulary, String> {
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err("missing DJVVOCAB magic".into());
    }
    let (body, tail) = bytes.split_at(bytes.len() - 4);
    let stored = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
    let mut r = Reader { bytes: body, pos: 8 };
    let version = r.u32("version")?;
    if version != VERSION {
        return Err(format!("format version {version}, this build reads {VERSION}"));
    }
    let computed = crc32c::crc32c(body);
    if computed != stored {
        return Err(format!(
            "checksum mismatch (stored {stored:08x}, computed {computed:08x}): corrupt or truncated"
        ));
    }
    let code = r.u32("method")?;
    let method = Method::from_code(code)
        .filter(|m| *m != Method::Gist)
        .ok_or_else(|| format!("unknown method code {code}"))?;
    let s = r.take(8, "seed")?;
    let seed = u64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]);
    let max_side = r.u32("sift max_side")? as usize;
    let step = r.u32("sift step")? as usize;
    let nb = r.u32("sift bin count")? as usize;
    if nb == 0 || nb > 64 {
        return Err(format!("sift: {nb} bin sizes"));
    }
    let bin_sizes = (0..nb)
        .map(|_| r.u32("sift bin size").map(|v| v as usize))
        .collect::<Result<Vec<_>, _>>()?;
    let f = r.f32s(3, "sift floats")?;
    let sift = SiftParams {
        max_side,
        step,
        bin_sizes,
        magnif: f[0],
        contrast_threshold: f[1],
        window_sigma: f[2],
    };
    if max_side == 0 || step == 0 || sift.bin_sizes.contains(&0) {
        return Err(format!("sift: invalid settings {sift:?}"));
    }
    let pca = if r.u32("pca flag")? == 1 {
        let (i, o) = r.dims("pca dims")?;
        let mean = r.f32s(i, "pca mean")?;
        let comps = r.f32s(i * o, "pca components")?;
        Some(Pca::from_parts(mean, comps, o).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let kmeans = if r.u32("kmeans flag")? == 1 {
        let (k, d) = r.dims("kmeans dims")?;
        Some(KMeans::from_centres(r.f32s(k * d, "kmeans centres")?, d).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let gmm = if r.u32("gmm flag")? == 1 {
        let (k, d) = r.dims("gmm dims")?;
        let w = r.f32s(k, "gmm weights")?;
        let m = r.f32s(k * d, "gmm means")?;
        let v = r.f32s(k * d, "gmm variances")?;
        Some(Gmm::from_parts(w, m, v).map_err(|e| e.to_string())?)
    } else {
        None
    };
    if r.pos != body.len() {
        return Err(format!("{} unexpected bytes after the last section", body.len() - r.pos));
    }
    let shape = |p: Option<&Pca>| p.map(|p| (p.in_dim(), p.out_dim()));
    let ok = match method {
        Method::Gist => false,
        Method::Bovw => {
            pca.is_none()
                && gmm.is_none()
                && kmeans.as_ref().is_some_and(|k| k.k() == BOVW_WORDS && k.dim() == SIFT_DIM)
        }
        Method::Vlad => {
            gmm.is_none()
                && shape(pca.as_ref()) == Some((SIFT_DIM, PCA_DIM))
                && kmeans.as_ref().is_some_and(|k| k.k() == VLAD_CENTRES && k.dim() == PCA_DIM)
        }
        Method::Fv => {
            kmeans.is_none()
                && shape(pca.as_ref()) == Some((SIFT_DIM, PCA_DIM))
                && gmm.as_ref().is_some_and(|g| g.k() == FV_COMPONENTS && g.dim() == PCA_DIM)
        }
    };
    if !ok {
        return Err(format!(
            "parts do not match a {method} vocabulary (expected the shapes in the format documentation)"
        ));
    }
    Ok(Vocabulary { method, seed, sift, pca, kmeans, gmm })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Synthetic textured training images (sums of oriented sinusoids and blobs).
    pub(crate) fn synthetic(n: usize, seed: u64) -> Vec<image::RgbImage> {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let f: [f32; 4] = std::array::from_fn(|_| rng.random_range(0.02f32..0.3));
                let a: [f32; 4] =
                    std::array::from_fn(|_| rng.random_range(0.0f32..std::f32::consts::PI));
                image::RgbImage::from_fn(160, 120, |x, y| {
                    let (x, y) = (x as f32, y as f32);
                    let mut v = 0.0;
                    for i in 0..4 {
                        v += (f[i] * (x * a[i].cos() + y * a[i].sin())).sin();
                    }
                    let g = (127.0 + 30.0 * v).clamp(0.0, 255.0) as u8;
                    image::Rgb([g, g / 2 + 60, 255 - g])
                })
            })
            .collect()
    }

    fn small() -> TrainingParams {
        TrainingParams {
            max_descriptors: 3000,
            kmeans_iters: 5,
            gmm_iters: 5,
            ..TrainingParams::default()
        }
    }

    #[test]
    fn vlad_same_seed_identical_and_round_trips() {
        let imgs = synthetic(3, 1);
        let hid = indicatif::ProgressBar::hidden();
        let a = Vocabulary::train_with(Method::Vlad, &imgs, &small(), 7, &hid).expect("train");
        let b = Vocabulary::train_with(Method::Vlad, &imgs, &small(), 7, &hid).expect("train");
        assert_eq!(a, b);
        let c = Vocabulary::train_with(Method::Vlad, &imgs, &small(), 8, &hid).expect("train");
        assert_ne!(a.kmeans(), c.kmeans());
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("v.vocab");
        a.save(&p).expect("save");
        assert_eq!(Vocabulary::load(&p).expect("load"), a);
        // Corruption and truncation are reported with the file name.
        let mut bytes = std::fs::read(&p).expect("read");
        bytes[100] ^= 0x55;
        std::fs::write(&p, &bytes).expect("write");
        let e = Vocabulary::load(&p).expect_err("corrupt").to_string();
        assert!(e.contains("v.vocab") && e.contains("checksum"), "{e}");
        std::fs::write(&p, &bytes[..50]).expect("write");
        assert!(Vocabulary::load(&p).is_err());
        assert!(
            Vocabulary::load(dir.path().join("missing"))
                .expect_err("missing")
                .to_string()
                .contains("missing")
        );
        // The extractor produces unit vectors of the right size.
        let ex = crate::HandcraftedExtractor::new(Method::Vlad, Some(a)).expect("extractor");
        let v = ex.describe(&imgs[0]).expect("describe");
        assert_eq!(v.len(), 20480);
        assert!((v.iter().map(|x| x * x).sum::<f32>().sqrt() - 1.0).abs() < 1e-4);
    }

    #[test]
    fn fv_and_bovw_train_and_encode_unit_vectors() {
        let imgs = synthetic(3, 2);
        let hid = indicatif::ProgressBar::hidden();
        for m in [Method::Fv, Method::Bovw] {
            let v = Vocabulary::train_with(m, &imgs, &small(), 3, &hid).expect("train");
            let dir = tempfile::tempdir().expect("tempdir");
            let p = dir.path().join("x.vocab");
            v.save(&p).expect("save");
            let v2 = Vocabulary::load(&p).expect("load");
            assert_eq!(v, v2);
            let ex = crate::HandcraftedExtractor::new(m, Some(v2)).expect("extractor");
            let d = ex.describe(&imgs[1]).expect("describe");
            assert_eq!(d.len(), m.dim());
            assert!((d.iter().map(|x| x * x).sum::<f32>().sqrt() - 1.0).abs() < 1e-4, "{m}");
            assert!(matches!(
                crate::HandcraftedExtractor::new(Method::Vlad, Some(v)),
                Err(HandcraftedError::VocabularyMismatch { .. })
            ));
        }
        assert!(Vocabulary::train_with(Method::Bovw, &imgs[..0], &small(), 1, &hid).is_err());
        assert!(Vocabulary::train_with(Method::Gist, &imgs, &small(), 1, &hid).is_err());
    }
}
