//! `dejavu models`: the registry's models and the model folders found in the search path, with
//! where each definition and each set of weights comes from. Also home of [`ModelArgs`], the
//! model-selection arguments every model-using subcommand flattens in.

use std::path::PathBuf;

use anyhow::Context;
use dejavu_net::{Model, SearchPath, WeightsStatus, list_models, load_model};

/// Which model to use and where to look for weights (flatten into a subcommand's Args).
#[derive(clap::Args, Clone, Debug)]
pub struct ModelArgs {
    /// Model: squeezenet (bundled), googlenet, squeezenet-places365, alexnet, caffenet,
    /// places365-alexnet, places205-alexnet, places365-googlenet, or a folder holding a
    /// prototxt and weights.
    #[arg(long, short = 'm', default_value = "squeezenet")]
    pub model: String,
    /// Extra directory to search for model weights and folders (repeatable); searched before
    /// DEJAVU_MODELS and ../shared/models.
    #[arg(long = "models-dir", value_name = "DIR")]
    pub models_dir: Vec<PathBuf>,
}

impl ModelArgs {
    /// The search path these arguments describe.
    pub fn search_path(&self) -> SearchPath {
        SearchPath::standard(&self.models_dir, "--models-dir")
    }

    /// Load the selected model.
    pub fn load(&self) -> anyhow::Result<Model> {
        load_model(&self.model, &self.search_path())
            .with_context(|| format!("loading model '{}'", self.model))
    }
}

#[derive(clap::Args)]
pub struct Args {
    /// Extra directory to search for model weights and folders (repeatable).
    #[arg(long = "models-dir", value_name = "DIR")]
    pub models_dir: Vec<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let search = SearchPath::standard(&args.models_dir, "--models-dir");
    println!("search path: {}", search.describe());
    println!();
    let entries = list_models(&search);
    let width = entries.iter().map(|e| e.name.len()).max().unwrap_or(4).max(4);
    println!("{:width$}  {:20}  about / where", "name", "weights");
    for e in entries {
        let (status, place) = match &e.weights {
            WeightsStatus::Bundled => {
                ("bundled".to_string(), format!("definition {}", e.definition))
            }
            WeightsStatus::Found(p) => (
                "found".to_string(),
                format!("definition {}, weights {}", e.definition, p.display()),
            ),
            WeightsStatus::ArchitectureOnly => (
                "architecture only".to_string(),
                format!(
                    "definition {}; weights not found: runs with SEEDED RANDOM weights (inspect/bench only)",
                    e.definition
                ),
            ),
        };
        println!("{:width$}  {:20}  {}", e.name, status, e.about);
        println!("{:width$}  {:20}  {}", "", "", place);
    }
    Ok(())
}
