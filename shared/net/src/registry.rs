//! The model registry: named models (`squeezenet`, `googlenet`, `squeezenet-places365`,
//! `alexnet`, `caffenet`, `places365-alexnet`, `places205-alexnet`, `places365-googlenet`) or a
//! folder holding a prototxt and weights, found through a search path.
//!
//! Every named model's definition is compiled into the binary (from `models/` in the repository),
//! and SqueezeNet v1.1 ImageNet's weights and labels too, so `squeezenet` works from any
//! directory with nothing beside it. Other weights are looked for, in order, in the explicit
//! directories (flag / config), then in `DEJAVU_MODELS` (colon-separated), then in
//! `../shared/models` beside the workspace root or the current directory. A named model whose
//! weights are not found runs with seeded random weights ([`WeightsOrigin::SeededRandom`]),
//! good for `inspect` and `bench` only.
//!
//! A model folder holds one `*.prototxt` (`deploy.prototxt` preferred), optionally weights
//! (`model.safetensors`, or one `*.safetensors` / `*.caffemodel`), `labels.txt` (one class per
//! line; ImageNet `n0144... name` and Places `/a/airfield 0` lines are tidied), a Caffe mean file
//! `*mean*.binaryproto`, and `model.json` for preprocessing:
//! `{"mean_bgr": [104, 117, 123], "scale": 1.0, "resize": "whole" | "center-crop"}` (all
//! optional; input size comes from the prototxt; without a mean the Caffe ImageNet mean is used).

use std::path::{Path, PathBuf};

use crate::caffemodel::{load_caffemodel, read_mean_binaryproto, weights_from_caffemodel};
use crate::error::NetError;
use crate::graph::NetDef;
use crate::limits::{MAX_WEIGHTS_BYTES, read_capped};
use crate::model::{Model, Preprocess, ResizeMode, WeightsOrigin};
use crate::prototxt::{load_prototxt, parse_prototxt};
use crate::weights::Weights;

/// Seed of the random weights of architecture-only models.
pub const RANDOM_WEIGHTS_SEED: u64 = 2015;

/// Caffe's usual ImageNet channel means, B, G, R.
pub const IMAGENET_MEAN_BGR: [f32; 3] = [104.0, 117.0, 123.0];
/// Channel means of the Places365 mean image (`places365CNN_mean.binaryproto`), B, G, R.
pub const PLACES_MEAN_BGR: [f32; 3] = [104.051, 112.514, 116.676];

/// One directory of the search path and why it is there.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SearchDir {
    /// The directory.
    pub path: PathBuf,
    /// "--models-dir", "config", "DEJAVU_MODELS", "../shared/models" ...
    pub origin: String,
}

/// Where weights and model folders are looked for, in order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SearchPath {
    /// The directories, searched first to last.
    pub dirs: Vec<SearchDir>,
}

impl SearchPath {
    /// The standard search path: `explicit` (tagged `origin`), then `DEJAVU_MODELS`, then
    /// `../shared/models` relative to the workspace root and to the current directory when present.
    pub fn standard(explicit: &[PathBuf], origin: &str) -> Self {
        let mut sp = SearchPath::default();
        for d in explicit {
            sp.push(d.clone(), origin);
        }
        if let Some(env) = std::env::var_os("DEJAVU_MODELS") {
            for d in std::env::split_paths(&env).filter(|p| !p.as_os_str().is_empty()) {
                sp.push(d, "DEJAVU_MODELS");
            }
        }
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        for base in [Some(root), std::env::current_dir().ok()].into_iter().flatten() {
            let p = base.join("../shared/models");
            if p.is_dir() {
                sp.push(p, "../shared/models");
            }
        }
        sp
    }

    /// Only these directories.
    pub fn only(dirs: &[PathBuf]) -> Self {
        let mut sp = SearchPath::default();
        for d in dirs {
            sp.push(d.clone(), "explicit");
        }
        sp
    }

    fn push(&mut self, path: PathBuf, origin: &str) {
        let key = path.canonicalize().unwrap_or_else(|_| path.clone());
        if self.dirs.iter().any(|d| d.path.canonicalize().unwrap_or_else(|_| d.path.clone()) == key)
        {
            return;
        }
        self.dirs.push(SearchDir { path, origin: origin.to_owned() });
    }

    /// The directories as one line for messages.
    pub fn describe(&self) -> String {
        if self.dirs.is_empty() {
            return "no directories".into();
        }
        self.dirs
            .iter()
            .map(|d| format!("{} ({})", d.path.display(), d.origin))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// What is known about a model's weights without loading them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WeightsStatus {
    /// Compiled into the binary.
    Bundled,
    /// Found in this file.
    Found(PathBuf),
    /// Not found: the model runs with seeded random weights (inspect / bench only).
    ArchitectureOnly,
}

/// One line of `dejavu models`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelEntry {
    /// Registry name, or the folder path for a folder model.
    pub name: String,
    /// What the model is (architecture, training data).
    pub about: String,
    /// Where the definition comes from.
    pub definition: String,
    /// Whether its weights were found, and where.
    pub weights: WeightsStatus,
}

struct Known {
    name: &'static str,
    about: &'static str,
    repo_path: &'static str,
    prototxt: &'static str,
    /// Folder names looked for in each search directory.
    folders: &'static [&'static str],
    /// Weight file names looked for in those folders (then any *.safetensors / *.caffemodel).
    files: &'static [&'static str],
    bundled_weights: Option<&'static [u8]>,
    labels: Option<&'static str>,
    mean_bgr: [f32; 3],
    scale: f32,
}

const IMAGENET_LABELS: &str = include_str!("../../../models/squeezenet_v1.1/labels.txt");
const PLACES365_LABELS: &str = include_str!("../../../models/squeezenet-places365/labels.txt");

const KNOWN: &[Known] = &[
    Known {
        name: "squeezenet",
        about: "SqueezeNet v1.1, ImageNet, 227x227 (bundled, BSD-2-Clause)",
        repo_path: "models/squeezenet_v1.1",
        prototxt: include_str!("../../../models/squeezenet_v1.1/deploy.prototxt"),
        folders: &[],
        files: &[],
        bundled_weights: Some(include_bytes!("../../../models/squeezenet_v1.1/model.safetensors")),
        labels: Some(IMAGENET_LABELS),
        mean_bgr: IMAGENET_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "googlenet",
        about: "BVLC GoogLeNet, ImageNet, 224x224",
        repo_path: "models/googlenet",
        prototxt: include_str!("../../../models/googlenet/deploy.prototxt"),
        folders: &["bvlc_googlenet_imagenet", "googlenet", "bvlc_googlenet"],
        files: &["model.safetensors", "bvlc_googlenet.caffemodel"],
        bundled_weights: None,
        labels: Some(IMAGENET_LABELS),
        mean_bgr: IMAGENET_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "squeezenet-places365",
        about: "SqueezeNet v1.1 + batch-norm, Places365 scenes, 224x224 (research use only)",
        repo_path: "models/squeezenet-places365",
        prototxt: include_str!("../../../models/squeezenet-places365/deploy.prototxt"),
        folders: &["squeezenet_bn_places365", "squeezenet-places365"],
        files: &["model.safetensors"],
        bundled_weights: None,
        labels: Some(PLACES365_LABELS),
        mean_bgr: PLACES_MEAN_BGR,
        scale: 1.0 / 255.0,
    },
    Known {
        name: "alexnet",
        about: "BVLC AlexNet, ImageNet, 227x227",
        repo_path: "models/alexnet",
        prototxt: include_str!("../../../models/alexnet/deploy.prototxt"),
        folders: &["bvlc_alexnet", "alexnet"],
        files: &["bvlc_alexnet.caffemodel", "model.safetensors"],
        bundled_weights: None,
        labels: Some(IMAGENET_LABELS),
        mean_bgr: IMAGENET_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "caffenet",
        about: "BVLC reference CaffeNet, ImageNet, 227x227",
        repo_path: "models/caffenet",
        prototxt: include_str!("../../../models/caffenet/deploy.prototxt"),
        folders: &["bvlc_reference_caffenet", "caffenet"],
        files: &["bvlc_reference_caffenet.caffemodel", "model.safetensors"],
        bundled_weights: None,
        labels: Some(IMAGENET_LABELS),
        mean_bgr: IMAGENET_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "places365-alexnet",
        about: "AlexNet (CaffeNet order), Places365 scenes, 227x227",
        repo_path: "models/places365-alexnet",
        prototxt: include_str!("../../../models/places365-alexnet/deploy.prototxt"),
        folders: &["places365_alexnet", "places365-alexnet"],
        files: &["alexnet_places365.caffemodel", "model.safetensors"],
        bundled_weights: None,
        labels: Some(PLACES365_LABELS),
        mean_bgr: PLACES_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "places205-alexnet",
        about: "Places205-CNN (the paper's network: CaffeNet order, 205 scenes), 227x227",
        repo_path: "models/places205-alexnet",
        prototxt: include_str!("../../../models/places205-alexnet/deploy.prototxt"),
        folders: &["places205_alexnet", "places205-alexnet", "placesCNN_upgraded"],
        files: &[
            "places205CNN_iter_300000_upgraded.caffemodel",
            "places205CNN_iter_300000.caffemodel",
            "model.safetensors",
        ],
        bundled_weights: None,
        labels: None,
        mean_bgr: PLACES_MEAN_BGR,
        scale: 1.0,
    },
    Known {
        name: "places365-googlenet",
        about: "GoogLeNet, Places365 scenes, 224x224",
        repo_path: "models/places365-googlenet",
        prototxt: include_str!("../../../models/places365-googlenet/deploy.prototxt"),
        folders: &["places365_googlenet", "places365-googlenet", "googlenet_places365"],
        files: &["googlenet_places365.caffemodel", "model.safetensors"],
        bundled_weights: None,
        labels: Some(PLACES365_LABELS),
        mean_bgr: PLACES_MEAN_BGR,
        scale: 1.0,
    },
];

/// Names of the registry's models.
pub fn model_names() -> Vec<&'static str> {
    KNOWN.iter().map(|k| k.name).collect()
}

/// Tidy class labels: `n01440764 tench, Tinca tinca` -> `tench, Tinca tinca`,
/// `/a/airfield 0` -> `airfield`, `/b/bakery/shop 12` -> `bakery/shop`.
pub fn parse_labels(text: &str) -> Vec<String> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(|l| {
            let mut s = l;
            if let Some((head, rest)) = s.split_once(' ')
                && head.len() == 9
                && head.starts_with('n')
                && head[1..].bytes().all(|b| b.is_ascii_digit())
            {
                return rest.trim().to_owned();
            }
            if let Some((head, idx)) = s.rsplit_once(' ')
                && idx.bytes().all(|b| b.is_ascii_digit())
            {
                s = head;
            }
            if let Some(rest) = s.strip_prefix('/')
                && let Some((letter, name)) = rest.split_once('/')
                && letter.len() == 1
            {
                s = name;
            }
            s.to_owned()
        })
        .collect()
}

fn dir_files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut v: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == ext))
        .collect();
    v.sort();
    v
}

/// The weights file of a known model in the search path, if any.
fn find_weights(k: &Known, search: &SearchPath) -> Option<PathBuf> {
    for d in &search.dirs {
        for folder in k.folders {
            let f = d.path.join(folder);
            if !f.is_dir() {
                continue;
            }
            for name in k.files {
                let p = f.join(name);
                if p.is_file() {
                    return Some(p);
                }
            }
            if let Some(p) =
                dir_files(&f, "safetensors").into_iter().chain(dir_files(&f, "caffemodel")).next()
            {
                return Some(p);
            }
        }
    }
    None
}

fn load_weights_file(path: &Path, net: &NetDef) -> Result<Weights, NetError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("caffemodel") => load_caffemodel(path, net),
        Some("safetensors") => Weights::load_safetensors(path, net),
        _ => Err(NetError::WeightsFormat {
            file: path.to_owned(),
            format: "weights",
            problem: "unknown extension: expected .safetensors or .caffemodel".into(),
        }),
    }
}

fn preprocess_for(
    net: &NetDef,
    file: &Path,
    mean_bgr: [f32; 3],
    scale: f32,
) -> Result<Preprocess, NetError> {
    let shapes = net.blob_shapes().map_err(|e| e.in_file(file))?;
    let Some((_, s)) = shapes.input() else {
        return Err(NetError::Graph {
            net: net.name.clone(),
            layer: String::new(),
            problem: "no input".into(),
        }
        .in_file(file));
    };
    if s.c != 3 {
        return Err(NetError::Graph {
            net: net.name.clone(),
            layer: String::new(),
            problem: format!("input has {} channels; image models need 3 (BGR)", s.c),
        }
        .in_file(file));
    }
    Ok(Preprocess { input_w: s.w, input_h: s.h, mean_bgr, scale, resize: ResizeMode::Whole })
}

fn mean_file_in(dir: &Path) -> Option<PathBuf> {
    dir_files(dir, "binaryproto")
        .into_iter()
        .find(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains("mean")))
}

fn mean_from_file(path: &Path) -> Result<[f32; 3], NetError> {
    match read_mean_binaryproto(path)?.as_slice() {
        [b, g, r] => Ok([*b, *g, *r]),
        other => Err(NetError::Metadata {
            file: path.to_owned(),
            problem: format!("mean image has {} channels, expected 3", other.len()),
        }),
    }
}

fn load_known(k: &Known, search: &SearchPath) -> Result<Model, NetError> {
    let def_file = PathBuf::from(format!("{}/deploy.prototxt (embedded)", k.repo_path));
    let net = parse_prototxt(k.prototxt, &def_file)?;
    let shapes = net.blob_shapes().map_err(|e| e.in_file(&def_file))?;
    let mut mean = k.mean_bgr;
    let (weights, origin, source) = if let Some(bytes) = k.bundled_weights {
        let file = PathBuf::from(format!("{}/model.safetensors (embedded)", k.repo_path));
        let w = Weights::from_safetensors(bytes, &file, &net, &shapes)?;
        (w, WeightsOrigin::Pretrained(file), format!("bundled ({})", k.repo_path))
    } else if let Some(path) = find_weights(k, search) {
        let w = load_weights_file(&path, &net)?;
        if let Some(m) = path.parent().and_then(mean_file_in) {
            mean = mean_from_file(&m)?;
        }
        let source = format!("definition bundled ({}), weights {}", k.repo_path, path.display());
        (w, WeightsOrigin::Pretrained(path), source)
    } else {
        let w = Weights::seeded_random(&net, &shapes, RANDOM_WEIGHTS_SEED);
        let source = format!(
            "definition bundled ({}), weights not found in the search path ({}): SEEDED RANDOM WEIGHTS",
            k.repo_path,
            search.describe()
        );
        (w, WeightsOrigin::SeededRandom(RANDOM_WEIGHTS_SEED), source)
    };
    let preprocess = preprocess_for(&net, &def_file, mean, k.scale)?;
    Ok(Model {
        name: k.name.to_owned(),
        net,
        weights,
        weights_origin: origin,
        preprocess,
        labels: k.labels.map(parse_labels),
        source,
    })
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FolderMeta {
    mean_bgr: Option<[f32; 3]>,
    scale: Option<f32>,
    resize: Option<String>,
    labels: Option<String>,
    /// Free text (licence, provenance); ignored.
    #[allow(dead_code)]
    about: Option<String>,
}

fn folder_prototxt(dir: &Path) -> Result<PathBuf, NetError> {
    let deploy = dir.join("deploy.prototxt");
    if deploy.is_file() {
        return Ok(deploy);
    }
    let all = dir_files(dir, "prototxt");
    match all.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(NetError::ModelDir {
            dir: dir.to_owned(),
            problem: "holds no *.prototxt network definition".into(),
        }),
        many => Err(NetError::ModelDir {
            dir: dir.to_owned(),
            problem: format!(
                "holds {} prototxt files and no deploy.prototxt: {}",
                many.len(),
                many.iter().filter_map(|p| p.file_name()?.to_str()).collect::<Vec<_>>().join(", ")
            ),
        }),
    }
}

fn folder_weights(dir: &Path) -> Result<Option<PathBuf>, NetError> {
    let main = dir.join("model.safetensors");
    if main.is_file() {
        return Ok(Some(main));
    }
    let all: Vec<PathBuf> =
        dir_files(dir, "safetensors").into_iter().chain(dir_files(dir, "caffemodel")).collect();
    match all.as_slice() {
        [] => Ok(None),
        [one] => Ok(Some(one.clone())),
        many => Err(NetError::ModelDir {
            dir: dir.to_owned(),
            problem: format!(
                "holds {} weight files, expected one (or a model.safetensors): {}",
                many.len(),
                many.iter().filter_map(|p| p.file_name()?.to_str()).collect::<Vec<_>>().join(", ")
            ),
        }),
    }
}

/// Load a model folder (see the module docs).
pub fn load_model_dir(dir: &Path) -> Result<Model, NetError> {
    let proto = folder_prototxt(dir)?;
    let net = load_prototxt(&proto)?;
    let shapes = net.blob_shapes().map_err(|e| e.in_file(&proto))?;
    let meta_file = dir.join("model.json");
    let meta =
        if meta_file.is_file() {
            let text = std::fs::read_to_string(&meta_file)
                .map_err(|source| NetError::Io { file: meta_file.clone(), source })?;
            Some(serde_json::from_str::<FolderMeta>(&text).map_err(|e| NetError::Metadata {
                file: meta_file.clone(),
                problem: e.to_string(),
            })?)
        } else {
            None
        };
    let mut mean = IMAGENET_MEAN_BGR;
    if let Some(m) = mean_file_in(dir) {
        mean = mean_from_file(&m)?;
    }
    let mut scale = 1.0;
    let mut resize = ResizeMode::Whole;
    let mut labels_file = dir.join("labels.txt");
    if let Some(m) = &meta {
        if let Some(v) = m.mean_bgr {
            mean = v;
        }
        if let Some(s) = m.scale {
            if !(s.is_finite() && s > 0.0) {
                return Err(NetError::Metadata {
                    file: meta_file,
                    problem: format!("scale {s} must be a positive number"),
                });
            }
            scale = s;
        }
        match m.resize.as_deref() {
            None | Some("whole") => {}
            Some("center-crop") => resize = ResizeMode::CenterCrop,
            Some(other) => {
                return Err(NetError::Metadata {
                    file: meta_file,
                    problem: format!("resize '{other}' must be \"whole\" or \"center-crop\""),
                });
            }
        }
        if let Some(l) = &m.labels {
            labels_file = dir.join(l);
        }
    }
    let labels = if labels_file.is_file() {
        let text = std::fs::read_to_string(&labels_file)
            .map_err(|source| NetError::Io { file: labels_file.clone(), source })?;
        Some(parse_labels(&text))
    } else {
        None
    };
    let (weights, origin) = match folder_weights(dir)? {
        Some(path) => {
            let w = match path.extension().and_then(|e| e.to_str()) {
                Some("caffemodel") => {
                    let bytes = read_capped(&path, MAX_WEIGHTS_BYTES, "caffemodel")?;
                    weights_from_caffemodel(&bytes, &path, &net, &shapes)?
                }
                _ => {
                    let bytes = read_capped(&path, MAX_WEIGHTS_BYTES, "safetensors file")?;
                    Weights::from_safetensors(&bytes, &path, &net, &shapes)?
                }
            };
            (w, WeightsOrigin::Pretrained(path))
        }
        None => (
            Weights::seeded_random(&net, &shapes, RANDOM_WEIGHTS_SEED),
            WeightsOrigin::SeededRandom(RANDOM_WEIGHTS_SEED),
        ),
    };
    let mut preprocess = preprocess_for(&net, &proto, mean, scale)?;
    preprocess.resize = resize;
    let source = match &origin {
        WeightsOrigin::Pretrained(p) => {
            format!("folder {}: {} + {}", dir.display(), proto.display(), p.display())
        }
        WeightsOrigin::SeededRandom(_) => format!(
            "folder {}: {}, no weights: SEEDED RANDOM WEIGHTS",
            dir.display(),
            proto.display()
        ),
    };
    Ok(Model {
        name: dir.display().to_string(),
        net,
        weights,
        weights_origin: origin,
        preprocess,
        labels,
        source,
    })
}

/// Load a model by registry name, or from a folder (a path, or a folder name inside a search
/// directory).
pub fn load_model(name_or_dir: &str, search: &SearchPath) -> Result<Model, NetError> {
    if let Some(k) = KNOWN.iter().find(|k| k.name == name_or_dir) {
        return load_known(k, search);
    }
    let p = Path::new(name_or_dir);
    if p.is_dir() {
        return load_model_dir(p);
    }
    if p.is_relative() {
        for d in &search.dirs {
            let q = d.path.join(p);
            if q.is_dir() && folder_prototxt(&q).is_ok() {
                return load_model_dir(&q);
            }
        }
    }
    Err(NetError::UnknownModel {
        name: name_or_dir.to_owned(),
        searched: format!(
            "known models: {}; search path: {}",
            model_names().join(", "),
            search.describe()
        ),
    })
}

/// Every named model with where its definition and weights come from, then every folder in the
/// search path that holds a prototxt of its own and is not a named model's weights folder.
pub fn list_models(search: &SearchPath) -> Vec<ModelEntry> {
    let mut out: Vec<ModelEntry> = KNOWN
        .iter()
        .map(|k| ModelEntry {
            name: k.name.to_owned(),
            about: k.about.to_owned(),
            definition: format!("bundled ({})", k.repo_path),
            weights: if k.bundled_weights.is_some() {
                WeightsStatus::Bundled
            } else {
                find_weights(k, search)
                    .map_or(WeightsStatus::ArchitectureOnly, WeightsStatus::Found)
            },
        })
        .collect();
    for d in &search.dirs {
        let Ok(rd) = std::fs::read_dir(&d.path) else { continue };
        let mut subs: Vec<PathBuf> =
            rd.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
        subs.sort();
        for sub in subs {
            let Some(fname) = sub.file_name().and_then(|n| n.to_str()) else { continue };
            if KNOWN.iter().any(|k| k.folders.contains(&fname)) {
                continue;
            }
            let Ok(proto) = folder_prototxt(&sub) else { continue };
            let weights = match folder_weights(&sub) {
                Ok(Some(w)) => WeightsStatus::Found(w),
                _ => WeightsStatus::ArchitectureOnly,
            };
            out.push(ModelEntry {
                name: sub.display().to_string(),
                about: format!("model folder in {} ({})", d.path.display(), d.origin),
                definition: proto.display().to_string(),
                weights,
            });
        }
    }
    out
}
