//! # dejavu
//!
//! The user's front door to dejavu: model tools (`models`, `inspect`, `classify`, `describe`,
//! `bench`), offline evaluation (`eval`, `train-projection`), the running system (`up`, `watch`, `query`,
//! `stats`, `profile`) and its map file (`map info | merge | compact`). Each subcommand lives in its own module under `cmd/`.

mod cmd;
mod duration;

use clap::{Parser, Subcommand};

/// dejavu: "have I been here before?" - CNN place recognition for loop closure.
#[derive(Parser)]
#[command(name = "dejavu", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List bundled and found models, with where each came from.
    Models(cmd::models::Args),
    /// Per layer: name, type, output CxHxW and descriptor dimension.
    Inspect(cmd::inspect::Args),
    /// Top-5 labels with probabilities for each image.
    Classify(cmd::classify::Args),
    /// Write L2-normalised descriptors of one or more layers to .npy / .npz.
    Describe(cmd::describe::Args),
    /// Time the forward pass: median and p90 ms/image, GFLOP/s.
    Bench(cmd::bench::Args),
    /// Evaluate loop closure on dataset manifests: AP per layer, PR plots, report.
    Eval(cmd::eval::Args),
    /// Train a compact-descriptor projection (PCA + whitening, or random) to a safetensors file.
    TrainProjection(cmd::train_projection::Args),
    /// Start ingest, extractor and mapper as supervised processes; print a summary at the end.
    Up(cmd::up::Args),
    /// Print loop closures as the running mapper publishes them.
    Watch(cmd::watch::Args),
    /// Best k matches of a stored frame, from the running mapper.
    Query(cmd::query::Args),
    /// Map statistics and per-stage latency of the running pipeline.
    Stats(cmd::stats::Args),
    /// Run a sequence per backend and write the per-stage latency table (Table III).
    Profile(cmd::profile::Args),
    /// ROS 2 bags: `bag info FILE` lists the image topics with message counts.
    Bag(cmd::bag::Args),
    /// Map files offline: `map info FILE`, `map merge A B --out C`, `map compact FILE`.
    Map(cmd::map::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Models(a) => cmd::models::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Classify(a) => cmd::classify::run(a),
        Command::Describe(a) => cmd::describe::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::TrainProjection(a) => cmd::train_projection::run(a),
        Command::Up(a) => cmd::up::run(a),
        Command::Watch(a) => cmd::watch::run(a),
        Command::Query(a) => cmd::query::run(a),
        Command::Stats(a) => cmd::stats::run(a),
        Command::Profile(a) => cmd::profile::run(a),
        Command::Bag(a) => cmd::bag::run(a),
        Command::Map(a) => cmd::map::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", dejavu_telemetry::error_chain(e.as_ref()));
            // a service's permanent error: a supervisor of `dejavu up` must not restart it either
            if e.downcast_ref::<cmd::up::Permanent>().is_some() {
                std::process::ExitCode::from(dejavu_protocol::EXIT_PERMANENT)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}
