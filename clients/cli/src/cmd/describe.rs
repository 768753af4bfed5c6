//! `dejavu describe`: L2-normalised descriptors of one or more layers for many images, written
//! as little-endian f32 `.npy` (N x D, one per layer) or one `.npz` holding every layer, plus a
//! text file listing the images in row order.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use dejavu_config::Backend;
use dejavu_engine::Extractor;
use indicatif::{ProgressBar, ProgressStyle};
use npyz::WriterBuilder;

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

/// The bytes of an N x D little-endian f32 `.npy` file.
fn npy_bytes(rows: usize, dim: usize, data: &[f32]) -> anyhow::Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(data.len() * 4 + 128);
    {
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[rows as u64, dim as u64])
            .writer(&mut buf)
            .begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()?;
    }
    Ok(buf)
}

/// Writes a stored (uncompressed) zip archive, which is what `numpy.load` reads as `.npz`.
fn write_npz(path: &Path, entries: &[(String, Vec<u8>)]) -> anyhow::Result<()> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let fname = format!("{name}.npy");
        let crc = crc32fast::hash(data);
        let size = u32::try_from(data.len()).context("npz entry over 4 GiB")?;
        let offset = u32::try_from(out.len()).context("npz over 4 GiB")?;
        let nlen = u16::try_from(fname.len()).context("layer name too long")?;
        let header = |sig: u32, central_dir: bool| {
            let mut h = Vec::new();
            h.extend_from_slice(&sig.to_le_bytes());
            if central_dir {
                h.extend_from_slice(&20u16.to_le_bytes()); // made by
            }
            h.extend_from_slice(&20u16.to_le_bytes()); // version needed
            h.extend_from_slice(&0u16.to_le_bytes()); // flags
            h.extend_from_slice(&0u16.to_le_bytes()); // stored
            h.extend_from_slice(&0u32.to_le_bytes()); // time, date
            h.extend_from_slice(&crc.to_le_bytes());
            h.extend_from_slice(&size.to_le_bytes());
            h.extend_from_slice(&size.to_le_bytes());
            h.extend_from_slice(&nlen.to_le_bytes());
            h.extend_from_slice(&0u16.to_le_bytes()); // extra
            if central_dir {
                h.extend_from_slice(&[0u8; 6]); // comment len, disk, internal attrs
                h.extend_from_slice(&0u32.to_le_bytes()); // external attrs
                h.extend_from_slice(&offset.to_le_bytes());
            }
            h.extend_from_slice(fname.as_bytes());
            h
        };
        out.extend(header(0x0403_4b50, false));
        out.extend_from_slice(data);
        central.extend(header(0x0201_4b50, true));
    }
    let cd_off = u32::try_from(out.len()).context("npz over 4 GiB")?;
    let cd_len = u32::try_from(central.len()).context("npz directory over 4 GiB")?;
    let n = u16::try_from(entries.len()).context("too many layers")?;
    out.extend(central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0u8; 4]);
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&cd_len.to_le_bytes());
    out.extend_from_slice(&cd_off.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    std::fs::write(path, out).with_context(|| format!("{}: cannot write", path.display()))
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
    let is_npz = args.out.extension().is_some_and(|e| e == "npz");
    let mut written = Vec::new();
    if is_npz {
        let entries = args
            .layer
            .iter()
            .zip(&rows)
            .zip(&dims)
            .map(|((l, r), &d)| Ok((l.clone(), npy_bytes(n, d, r)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        write_npz(&args.out, &entries)?;
        written.push(args.out.clone());
    } else {
        for ((l, r), &d) in args.layer.iter().zip(&rows).zip(&dims) {
            let path = if args.layer.len() == 1 {
                args.out.clone()
            } else {
                let stem = args.out.with_extension("");
                PathBuf::from(format!("{}.{}.npy", stem.display(), l.replace('/', "_")))
            };
            std::fs::write(&path, npy_bytes(n, d, r)?)
                .with_context(|| format!("{}: cannot write", path.display()))?;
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
