//! `dejavu inspect`: per layer of a model, its name, type, output C x H x W and descriptor
//! dimension (the blob flattened), plus where the model and its weights came from.

use super::models::ModelArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let model = args.model.load()?;
    let shapes = model.net.blob_shapes()?;
    println!("model    {} ({})", model.name, model.net.name);
    println!("source   {}", model.source);
    println!("weights  {}, {} parameters", model.weights_label(), model.weights.num_params());
    let p = &model.preprocess;
    println!(
        "input    {}x{}x{} BGR, mean ({}, {}, {}), scale {}, resize {:?}",
        3, p.input_h, p.input_w, p.mean_bgr[0], p.mean_bgr[1], p.mean_bgr[2], p.scale, p.resize
    );
    println!();
    let nw = model.net.layers.iter().map(|l| l.name.len()).max().unwrap_or(5).max(5);
    let tw = model.net.layers.iter().map(|l| l.tops.join(",").len()).max().unwrap_or(3).max(3);
    println!(
        "{:nw$}  {:12}  {:tw$}  {:>14}  {:>10}",
        "layer", "type", "top", "output CxHxW", "dim"
    );
    for (i, layer) in model.net.layers.iter().enumerate() {
        let Some(shape) = shapes.layer_outputs.get(i).and_then(|s| s.first()) else { continue };
        let top = layer.tops.join(",");
        let in_place = if layer.bottoms.first() == layer.tops.first() { " (in place)" } else { "" };
        println!(
            "{:nw$}  {:12}  {:tw$}  {:>14}  {:>10}{in_place}",
            layer.name,
            layer.kind.type_name(),
            top,
            shape.to_string(),
            shape.len()
        );
    }
    if !model.is_pretrained() {
        println!();
        println!("note: {}", model.weights_label());
    }
    Ok(())
}
