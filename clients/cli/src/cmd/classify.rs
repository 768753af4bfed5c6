//! `dejavu classify`: the top-5 classes of each image with their probabilities.

use std::path::PathBuf;

use anyhow::Context;
use dejavu_config::Backend;
use dejavu_image::Preprocessor;

use super::bench::open_backend;
use super::models::ModelArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Images to classify (JPEG, PNG, PPM/PGM).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Resize the whole image (default for descriptors) or resize + centre crop (the usual
    /// classification protocol).
    #[arg(long)]
    pub center_crop: bool,
    /// How many classes to print per image.
    #[arg(long, default_value_t = 5)]
    pub top: usize,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub backend: Backend,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut model = args.model.load()?;
    if args.center_crop {
        model.preprocess.resize = dejavu_net::ResizeMode::CenterCrop;
    }
    if !model.is_pretrained() {
        eprintln!(
            "warning: model {} has SEEDED RANDOM weights: these classes mean nothing",
            model.name
        );
    }
    let last = model
        .net
        .layers
        .last()
        .and_then(|l| l.tops.first())
        .cloned()
        .with_context(|| format!("model {} has no layers", model.name))?;
    let softmax_last =
        matches!(model.net.layers.last().map(|l| &l.kind), Some(dejavu_net::LayerKind::Softmax));
    let mut backend = open_backend(args.backend, &model, args.threads)?;
    let mut pre = Preprocessor::new(model.preprocess.clone())?;
    let mut input = vec![0.0; pre.input_len()];
    for path in &args.images {
        let img = dejavu_image::load_rgb(path)?;
        pre.run(&img, &mut input).with_context(|| format!("{}: preprocessing", path.display()))?;
        let out = backend.forward(&input, 1, &[&last])?;
        let mut scores = out.into_iter().next().unwrap_or_default();
        if !softmax_last {
            softmax(&mut scores);
        }
        println!("{}:", path.display());
        for (i, p) in dejavu_engine::top_k(&scores, args.top) {
            let label =
                model.labels.as_ref().and_then(|l| l.get(i)).map(String::as_str).unwrap_or("?");
            println!("  {p:7.4}  {i:4}  {label}");
        }
    }
    Ok(())
}

fn softmax(v: &mut [f32]) {
    let m = v.iter().copied().fold(f32::MIN, f32::max);
    let mut s = 0.0;
    for x in v.iter_mut() {
        *x = (*x - m).exp();
        s += *x;
    }
    v.iter_mut().for_each(|x| *x /= s);
}
