//! `dejavu train-projection`: trains a compact-descriptor projection (docs/algorithms/projection.md)
//! on the descriptors of image folders that are never evaluated, and writes it as safetensors.
//! Descriptors come from (and go to) the same on-disk cache as `dejavu eval`'s.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use dejavu_eval::run::Describer;
use dejavu_projection::{PcaParams, Purpose};

/// Which projection to make.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    /// PCA with regularised whitening (needs the images).
    Pca,
    /// A seeded orthogonal random projection (data-independent: the images only give the layer's size).
    Random,
}

#[derive(clap::Args)]
pub struct Args {
    /// CNN model: a registry name or a model folder.
    #[arg(long, default_value = "squeezenet")]
    pub model: String,
    /// The layer (tap) whose descriptors are projected, as in `model.layers`.
    #[arg(long)]
    pub layer: String,
    /// Image folders to train on (each listed as `dejavu eval` lists a folder); repeat or separate
    /// with commas. Never a sequence the projection is then evaluated on.
    #[arg(long, required = true, value_delimiter = ',')]
    pub images: Vec<PathBuf>,
    /// D: the output dimension.
    #[arg(long)]
    pub dim: usize,
    /// The projection file to write (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// PCA with whitening, or a data-independent orthogonal random projection.
    #[arg(long, value_enum, default_value_t = KindArg::Pca)]
    pub kind: KindArg,
    /// Whiten, with shrinkage ρ: output i is weighted 1/sqrt(λᵢ + ρ·mean λ) (0 = full
    /// whitening). Absent: no whitening, the default (it lost AP on every held-out pairing
    /// measured, docs/algorithms/projection.md).
    #[arg(long)]
    pub shrinkage: Option<f64>,
    /// Signed square root (then L2) of the layer's descriptor before projecting.
    #[arg(long, default_value_t = dejavu_projection::train::DEFAULT_INPUT_SQRT, action = clap::ArgAction::Set)]
    pub input_sqrt: bool,
    /// Signed square root of the projected values before their L2 normalisation.
    #[arg(long, default_value_t = dejavu_projection::train::DEFAULT_OUTPUT_SQRT, action = clap::ArgAction::Set)]
    pub output_sqrt: bool,
    /// L2 normalisation of the projected values (PCA only).
    #[arg(long, default_value_t = dejavu_projection::train::DEFAULT_OUTPUT_L2, action = clap::ArgAction::Set)]
    pub output_l2: bool,
    /// Seed of the random projection.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Descriptor cache folder (default: $DEJAVU_CACHE, else ~/.cache/dejavu/descriptors).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Extra folders searched for models.
    #[arg(long)]
    pub models_dir: Vec<PathBuf>,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let started = Instant::now();
    if args.dim == 0 {
        bail!("--dim 0: the projection needs at least one output dimension");
    }
    let mut describer =
        super::eval::cnn_describer(&args.model, &args.models_dir, &args.layer, args.batch)
            .with_context(|| format!("--model {} --layer {}", args.model, args.layer))?;
    let model = describer.model();
    let cache = dejavu_eval::cache::Cache::new(
        args.cache.clone().unwrap_or_else(super::eval::default_cache),
    );
    let mut data = Vec::new();
    let mut dim = 0;
    let mut parts = Vec::new();
    for dir in &args.images {
        let images = dejavu_dataset::list_images(dir)?;
        let label = format!("{model} {} {}", args.layer, dir.display());
        eprintln!("{}: {} images", dir.display(), images.len());
        let m = dejavu_eval::projection::cached_descriptors(
            &mut describer,
            &images,
            &args.layer,
            &label,
            &cache,
            !args.quiet,
        )?;
        if dim != 0 && m.ncols() != dim {
            bail!(
                "{}: {} values per descriptor, the other folders gave {dim}",
                dir.display(),
                m.ncols()
            );
        }
        dim = m.ncols();
        parts.push(format!("{} ({} images)", dir.display(), images.len()));
        data.extend(m.iter().copied());
        if args.kind == KindArg::Random {
            break; // the layer's size is all a random projection needs
        }
    }
    let rows = data.len().checked_div(dim).unwrap_or(0);
    let purpose =
        Purpose { model: model.clone(), layer: args.layer.clone(), training: parts.join(", ") };
    eprintln!(
        "descriptors ready: {rows} x {dim} ({:.1} s); training {:?} to {} dimensions",
        started.elapsed().as_secs_f64(),
        args.kind,
        args.dim
    );
    let t = Instant::now();
    let p = match args.kind {
        KindArg::Pca => {
            let params = PcaParams {
                dim: args.dim,
                shrinkage: args.shrinkage,
                input_sqrt: args.input_sqrt,
                output_sqrt: args.output_sqrt,
                output_l2: args.output_l2,
            };
            dejavu_projection::train_pca(&data, dim, &params, purpose)?
        }
        KindArg::Random => dejavu_projection::random_orthogonal(
            dim,
            args.dim,
            args.seed,
            args.input_sqrt,
            args.output_sqrt,
            Purpose { training: "none".into(), ..purpose },
        )?,
    };
    p.save(&args.out)?;
    let v = p.variance();
    let total: f32 = v.iter().sum();
    eprintln!(
        "trained in {:.1} s: {} {} {} -> {} ({}, whitening {}); variance of component 1: {:.3e}, of component {}: {:.3e}, sum {:.3e}",
        t.elapsed().as_secs_f64(),
        model,
        args.layer,
        p.input_dim(),
        p.out_dim(),
        p.meta().kind.name(),
        p.meta().whitening,
        v.first().copied().unwrap_or(0.0),
        v.len(),
        v.last().copied().unwrap_or(0.0),
        total
    );
    println!("{} {}", p.id(), args.out.display());
    Ok(())
}
