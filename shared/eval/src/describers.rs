//! The [`Describer`]s `dejavu eval` runs: the hand-crafted baselines of `dejavu-handcrafted`
//! (GIST, BoVW, VLAD, FV) and the CNN ([`CnnDescriber`], over `dejavu-engine`).

use std::path::{Path, PathBuf};

use image::RgbImage;
use rayon::prelude::*;

use dejavu_handcrafted::{HandcraftedExtractor, Method, TrainingParams, Vocabulary};

use crate::error::{EvalError, Result};
use crate::protocol::DescriptorMatrix;
use crate::run::Describer;

/// Seed of the hand-crafted vocabularies.
pub const VOCAB_SEED: u64 = 42;

/// A hand-crafted method as a describer (one unnamed layer).
pub struct HandcraftedDescriber {
    extractor: HandcraftedExtractor,
    /// Identifies the vocabulary (training images and seed) in the cache key.
    vocab_id: String,
}

impl HandcraftedDescriber {
    /// GIST needs nothing; BoVW, VLAD and FV load `vocab_dir/<method>.vocab` when it exists, else
    /// train on `training` (images that are never evaluated queries) and save it there.
    pub fn new(
        method: Method,
        vocab_dir: &Path,
        training: &[PathBuf],
        progress: bool,
    ) -> Result<Self> {
        let herr = |path: &Path, e: dejavu_handcrafted::HandcraftedError| EvalError::Descriptors {
            what: format!("{method} vocabulary {}", path.display()),
            message: e.to_string(),
        };
        if !method.needs_vocabulary() {
            let extractor =
                HandcraftedExtractor::new(method, None).map_err(|e| herr(vocab_dir, e))?;
            return Ok(HandcraftedDescriber { extractor, vocab_id: String::new() });
        }
        let hashes = crate::cache::hash_files(training)?;
        let train_key =
            crate::cache::key(method.name(), "vocabulary", &VOCAB_SEED.to_string(), &hashes);
        let path = vocab_dir.join(format!(
            "{}-{}.vocab",
            method.name(),
            train_key.get(..16).unwrap_or(&train_key)
        ));
        let vocab = if path.is_file() {
            Vocabulary::load(&path).map_err(|e| herr(&path, e))?
        } else {
            if training.is_empty() {
                return Err(EvalError::Descriptors {
                    what: format!("{method} vocabulary"),
                    message: "no training images: pass --vocab-train DIR".into(),
                });
            }
            let pb = if progress {
                indicatif::ProgressBar::new(training.len() as u64)
                    .with_message(format!("training {method} vocabulary"))
            } else {
                indicatif::ProgressBar::hidden()
            };
            let v = Vocabulary::train_from_paths(
                method,
                training,
                &TrainingParams::default(),
                VOCAB_SEED,
                &pb,
            )
            .map_err(|e| herr(&path, e))?;
            pb.finish_and_clear();
            std::fs::create_dir_all(vocab_dir).map_err(|e| EvalError::io(vocab_dir, e))?;
            v.save(&path).map_err(|e| herr(&path, e))?;
            v
        };
        let extractor =
            HandcraftedExtractor::new(method, Some(vocab)).map_err(|e| herr(&path, e))?;
        Ok(HandcraftedDescriber { extractor, vocab_id: train_key })
    }
}

impl Describer for HandcraftedDescriber {
    fn descriptor(&self) -> String {
        self.extractor.method().name().to_string()
    }
    fn model(&self) -> String {
        String::new()
    }
    fn cache_id(&self) -> String {
        format!("handcrafted:{}:{}", self.extractor.method().name(), self.vocab_id)
    }
    fn layers(&self) -> Vec<String> {
        vec![String::new()]
    }
    fn batch_size(&self) -> usize {
        16
    }
    fn describe(
        &mut self,
        images: &[RgbImage],
        layers: &[String],
    ) -> Result<Vec<DescriptorMatrix>> {
        let method = self.extractor.method();
        let rows: Vec<Vec<f32>> = images
            .par_iter()
            .map(|img| {
                self.extractor.describe(img).map_err(|e| EvalError::Descriptors {
                    what: method.name().to_string(),
                    message: e.to_string(),
                })
            })
            .collect::<Result<_>>()?;
        let dim = self.extractor.dim();
        let data: Vec<f32> = rows.into_iter().flatten().collect();
        let m = DescriptorMatrix::from_shape_vec((images.len(), dim), data).map_err(|e| {
            EvalError::Descriptors { what: method.name().to_string(), message: e.to_string() }
        })?;
        Ok(vec![m; layers.len()])
    }
}

/// A CNN (any `dejavu-engine` backend) as a describer: one forward pass per batch computes
/// every requested layer.
pub struct CnnDescriber {
    extractor: dejavu_engine::Extractor,
    preprocessor: dejavu_image::Preprocessor,
    layers: Vec<String>,
    batch: usize,
    id: String,
}

impl CnnDescriber {
    /// `layers` are tap names (`all` is resolved by the caller with [`descriptor_layers`]).
    /// Fails on an unknown layer, naming the valid ones, and on architecture-only models
    /// (seeded random weights make no descriptors worth evaluating).
    pub fn new(
        extractor: dejavu_engine::Extractor,
        layers: Vec<String>,
        batch: usize,
    ) -> Result<Self> {
        let model = &extractor.model;
        let err = |message: String| EvalError::Descriptors {
            what: format!("model {}", model.name),
            message,
        };
        if let dejavu_net::WeightsOrigin::SeededRandom(_) = model.weights_origin {
            return Err(err("has no pretrained weights here (architecture only): its descriptors would be noise".into()));
        }
        let shapes = model.net.blob_shapes().map_err(|e| err(e.to_string()))?;
        for l in &layers {
            shapes.resolve_tap(&model.net, l).map_err(|e| err(e.to_string()))?;
        }
        if layers.is_empty() {
            return Err(err("no layers to evaluate".into()));
        }
        let preprocessor = dejavu_image::Preprocessor::new(model.preprocess.clone())
            .map_err(|e| err(e.to_string()))?;
        // Identity for the cache: name, definition, the weights' values, preprocessing.
        let mut h = <sha2::Sha256 as sha2::Digest>::new();
        sha2::Digest::update(&mut h, format!("{:?}", model.net).as_bytes());
        for (layer, blobs) in &model.weights.layers {
            sha2::Digest::update(&mut h, layer.as_bytes());
            for t in blobs {
                let bytes: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                sha2::Digest::update(&mut h, &bytes);
            }
        }
        let hash: String =
            sha2::Digest::finalize(h).iter().take(12).map(|b| format!("{b:02x}")).collect();
        let id = format!("cnn:{}:{hash}:{:?}", model.name, model.preprocess);
        Ok(CnnDescriber { extractor, preprocessor, layers, batch: batch.max(1), id })
    }

    /// The engine backend the network runs on (for the report).
    pub fn backend_name(&self) -> String {
        self.extractor.backend.name()
    }
}

impl Describer for CnnDescriber {
    fn descriptor(&self) -> String {
        "cnn".into()
    }
    fn model(&self) -> String {
        self.extractor.model.name.clone()
    }
    fn cache_id(&self) -> String {
        self.id.clone()
    }
    fn layers(&self) -> Vec<String> {
        self.layers.clone()
    }
    fn batch_size(&self) -> usize {
        self.batch
    }
    fn describe(
        &mut self,
        images: &[RgbImage],
        layers: &[String],
    ) -> Result<Vec<DescriptorMatrix>> {
        let name = self.extractor.model.name.clone();
        let err =
            |message: String| EvalError::Descriptors { what: format!("model {name}"), message };
        let refs: Vec<&RgbImage> = images.iter().collect();
        let mut input = vec![0f32; images.len() * self.preprocessor.input_len()];
        self.preprocessor.run_batch(&refs, &mut input).map_err(|e| err(e.to_string()))?;
        let out = self
            .extractor
            .describe_inputs(&input, images.len(), layers)
            .map_err(|e| err(e.to_string()))?;
        out.into_iter()
            .map(|d| {
                DescriptorMatrix::from_shape_vec((images.len(), d.dim), d.data)
                    .map_err(|e| err(format!("layer {}: {e}", d.layer)))
            })
            .collect()
    }
}

/// The layers `--layers all` evaluates: the tops of every convolution, pooling, concat and
/// inner-product layer, in network order, except the inner parts of fire / inception modules -
/// a blob read only by Concat layers (a branch output), or read only by layers that produce
/// branch outputs (a squeeze / reduce / branch-pool blob). In-place layers (ReLU, BatchNorm,
/// Scale, Dropout) do not count as readers, so a tap returns the value after them.
pub fn descriptor_layers(net: &dejavu_net::NetDef) -> Vec<String> {
    use dejavu_net::LayerKind as K;
    use std::collections::{HashMap, HashSet};
    let mut readers: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, l) in net.layers.iter().enumerate() {
        for b in &l.bottoms {
            if !l.tops.contains(b) {
                readers.entry(b.as_str()).or_default().push(i);
            }
        }
    }
    let only_read_by = |blob: &str, pred: &dyn Fn(usize) -> bool| -> bool {
        readers.get(blob).is_some_and(|r| !r.is_empty() && r.iter().all(|&i| pred(i)))
    };
    let is_concat = |i: usize| net.layers.get(i).is_some_and(|l| matches!(l.kind, K::Concat));
    let branch: HashSet<&str> = net
        .layers
        .iter()
        .flat_map(|l| l.tops.iter())
        .filter(|t| only_read_by(t, &is_concat))
        .map(String::as_str)
        .collect();
    let makes_branch = |i: usize| {
        net.layers.get(i).is_some_and(|l| l.tops.iter().any(|t| branch.contains(t.as_str())))
    };
    let mut out: Vec<String> = Vec::new();
    for l in &net.layers {
        if !matches!(l.kind, K::Convolution(_) | K::Pooling(_) | K::Concat | K::InnerProduct(_)) {
            continue;
        }
        for t in &l.tops {
            if branch.contains(t.as_str()) || only_read_by(t, &makes_branch) || out.contains(t) {
                continue;
            }
            out.push(t.clone());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(rel: &str) -> Option<dejavu_net::NetDef> {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/models")
            .join(rel);
        if !p.is_file() {
            dejavu_dataset::test_support::missing(&p.display().to_string());
            return None;
        }
        Some(dejavu_net::load_prototxt(&p).unwrap_or_else(|e| panic!("{e}")))
    }

    #[test]
    fn all_layers_of_squeezenet_and_googlenet() {
        if let Some(n) = net("squeezenet_v1.1_imagenet/deploy.prototxt") {
            let l = descriptor_layers(&n);
            assert_eq!(
                l,
                [
                    "conv1",
                    "pool1",
                    "fire2/concat",
                    "fire3/concat",
                    "pool3",
                    "fire4/concat",
                    "fire5/concat",
                    "pool5",
                    "fire6/concat",
                    "fire7/concat",
                    "fire8/concat",
                    "fire9/concat",
                    "conv10",
                    "pool10"
                ]
            );
        }
        if let Some(n) = net("bvlc_googlenet_imagenet/deploy.prototxt") {
            let l = descriptor_layers(&n);
            for want in [
                "conv1/7x7_s2",
                "pool2/3x3_s2",
                "inception_3a/output",
                "pool3/3x3_s2",
                "inception_4c/output",
                "pool5/7x7_s1",
            ] {
                assert!(l.iter().any(|x| x == want), "{want} missing from {l:?}");
            }
            for not in [
                "inception_3a/1x1",
                "inception_3a/3x3_reduce",
                "inception_3a/pool",
                "inception_3a/pool_proj",
            ] {
                assert!(!l.iter().any(|x| x == not), "{not} in {l:?}");
            }
        }
    }
}
