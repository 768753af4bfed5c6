//! `dejavu describe`: L2-normalised descriptors of one or more layers for many images, written
//! as little-endian f32 `.npy` (N x D, one per layer) or one `.npz` holding every layer, plus a
//! text file listing the images in row order.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use dejavu_config::Backend;
use dejavu_engine::Extractor;
use indicatif::{ProgressBar, ProgressStyle};
use ndarray::Array2;
use ndarray_npy::{NpzWriter, write_npy};

use super::bench::open_backend;
use super::models::ModelArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Layer or blob to describe with (repeatable), e.g. pool5, conv10, fire9/concat.
    #[arg(long, required = true)]
    pub layer: Vec<String>,
    /// Images, or folders whose images (jpg, jpeg, png, ppm, pgm, pnm) are taken in name order.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output: FILE.npy (one layer; with several, FILE.LAYER.npy each) or FILE.npz (all layers).
    #[arg(long)]
    pub out: PathBuf,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Resize + centre crop instead of the whole-image resize.
    #[arg(long)]
    pub center_crop: bool,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub backend: Backend,
}

const IMAGE_EXT: [&str; 6] = ["jpg", "jpeg", "png", "ppm", "pgm", "pnm"];

fn expand(inputs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("{}: cannot list folder", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.is_file()
                        && f.extension()
                            .and_then(|e| e.to_str())
                            .is_some_and(|e| IMAGE_EXT.contains(&e.to_ascii_lowercase().as_str()))
                })
                .collect();
            files.sort();
            out.extend(files);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            anyhow::bail!("{}: no such image or folder", p.display());
        }
    }
    anyhow::ensure!(!out.is_empty(), "no images found in {:?}", inputs);
    Ok(out)
}

/// Each layer's descriptors as an `images x dim` matrix, moved out of the row buffers (no copy).
fn matrices(n: usize, rows: Vec<Vec<f32>>, dims: &[usize]) -> anyhow::Result<Vec<Array2<f32>>> {
    rows.into_iter()
        .zip(dims)
        .map(|(r, &d)| {
            Array2::from_shape_vec((n, d), r).context("descriptor rows do not form a matrix")
        })
        .collect()
}

/// Writes every layer into one `.npz` (a stored zip of `.npy` entries, as `numpy.savez`
/// writes): entry `LAYER.npy` per layer, so `numpy.load(path)[LAYER]` is its `images x dim`
/// little-endian f32 matrix.
fn write_npz(path: &Path, layers: &[String], mats: &[Array2<f32>]) -> anyhow::Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("{}: cannot write", path.display()))?;
    let mut npz = NpzWriter::new(std::io::BufWriter::new(file));
    for (layer, m) in layers.iter().zip(mats) {
        npz.add_array(layer.as_str(), m)
            .with_context(|| format!("{}: cannot write layer {layer}", path.display()))?;
    }
    let mut out = npz.finish().with_context(|| format!("{}: cannot write", path.display()))?;
    out.flush().with_context(|| format!("{}: cannot write", path.display()))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    let mut model = args.model.load()?;
    if args.center_crop {
        model.preprocess.resize = dejavu_net::ResizeMode::CenterCrop;
    }
    if !model.is_pretrained() {
        eprintln!(
            "warning: model {} has SEEDED RANDOM weights: descriptors mean nothing",
            model.name
        );
    }
    let images = expand(&args.inputs)?;
    let backend = open_backend(args.backend, &model, args.threads)?;
    let mut ex = Extractor::new(model, backend);
    let mut rows: Vec<Vec<f32>> = vec![Vec::new(); args.layer.len()];
    let mut dims = vec![0usize; args.layer.len()];
    let bar = ProgressBar::new(images.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} images ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("describe");
    for chunk in images.chunks(args.batch) {
        let decoded =
            chunk.iter().map(|p| dejavu_image::load_rgb(p)).collect::<Result<Vec<_>, _>>()?;
        let descs = ex.describe(&decoded, &args.layer)?;
        for ((d, acc), dim) in descs.into_iter().zip(&mut rows).zip(&mut dims) {
            *dim = d.dim;
            acc.extend_from_slice(&d.data);
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let n = images.len();
    let mats = matrices(n, rows, &dims)?;
    let is_npz = args.out.extension().is_some_and(|e| e == "npz");
    let mut written = Vec::new();
    if is_npz {
        write_npz(&args.out, &args.layer, &mats)?;
        written.push(args.out.clone());
    } else {
        for (l, m) in args.layer.iter().zip(&mats) {
            let path = if args.layer.len() == 1 {
                args.out.clone()
            } else {
                let stem = args.out.with_extension("");
                PathBuf::from(format!("{}.{}.npy", stem.display(), l.replace('/', "_")))
            };
            write_npy(&path, m).with_context(|| format!("{}: cannot write", path.display()))?;
            written.push(path);
        }
    }
    let list = args.out.with_extension("images.txt");
    let mut f = std::fs::File::create(&list)
        .with_context(|| format!("{}: cannot write", list.display()))?;
    for p in &images {
        writeln!(f, "{}", p.display())?;
    }
    for (p, (l, d)) in written.iter().zip(args.layer.iter().zip(&dims)) {
        if is_npz {
            break;
        }
        println!("{}: {n} x {d} ({l})", p.display());
    }
    if is_npz {
        println!(
            "{}: {} layers x {n} rows ({})",
            args.out.display(),
            args.layer.len(),
            args.layer.join(", ")
        );
    }
    println!("{}: image list in row order", list.display());
    Ok(())
}
