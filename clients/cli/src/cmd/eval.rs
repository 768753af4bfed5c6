//! `dejavu eval`: offline loop-closure / place-recognition evaluation of CNN layers and
//! hand-crafted descriptors on datasets described by manifests (docs/MANIFEST.md). Writes
//! `results.csv`, `report.md` and PR plots to `--out` atomically; descriptors are cached on disk
//! so a re-run only matches.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use dejavu_eval::cache::Cache;
use dejavu_eval::describers::{CnnDescriber, HandcraftedDescriber, descriptor_layers};
use dejavu_eval::report::RunInfo;
use dejavu_eval::run::{self, Describer};
use dejavu_eval::sequence::Matcher;
use dejavu_eval::{Dataset, Manifest};

#[derive(clap::Args)]
pub struct Args {
    /// Dataset manifest(s) (TOML, see docs/MANIFEST.md); repeat or separate with commas.
    #[arg(long, required = true, value_delimiter = ',')]
    pub dataset: Vec<PathBuf>,
    /// CNN model(s): registry names or model folders; repeat or separate with commas
    /// (default squeezenet when the descriptors include cnn).
    #[arg(long, value_delimiter = ',')]
    pub model: Vec<String>,
    /// CNN layers (blob or layer names, comma-separated), or `all`: every pooling, concat,
    /// convolution and inner-product output that is not an inner branch of a fire / inception
    /// module (see docs/algorithms/evaluation.md).
    #[arg(long, default_value = "all")]
    pub layers: String,
    /// Descriptor families: cnn, gist, bovw, vlad, fv (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "cnn")]
    pub descriptor: Vec<String>,
    /// Output folder (replaced atomically).
    #[arg(long, default_value = "reports/eval")]
    pub out: PathBuf,
    /// Match tolerance in frames, replacing the manifests' `tolerance`.
    #[arg(long)]
    pub tolerance: Option<usize>,
    /// Also run the SYNTHETIC lighting suite (seeded photometric transforms of the queries).
    #[arg(long)]
    pub lighting: bool,
    /// Root for manifests' `data_dir` (default: $DEJAVU_DATA_ROOT, else ../shared/datasets when it exists).
    #[arg(long)]
    pub data_root: Option<PathBuf>,
    /// Descriptor cache folder (default: $DEJAVU_CACHE, else ~/.cache/dejavu/descriptors).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Folder of training images for the BoVW / VLAD / FV vocabularies; they must never be
    /// evaluated queries.
    #[arg(long)]
    pub vocab_train: Option<PathBuf>,
    /// Extra folders searched for models.
    #[arg(long)]
    pub models_dir: Vec<PathBuf>,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// Matchers evaluated for every descriptor: `single` (the paper's nearest neighbour under a
    /// swept distance threshold) and `sequence` (dejavu-sequence, docs/algorithms/sequence.md).
    #[arg(long, value_delimiter = ',', default_value = "single,sequence")]
    pub matcher: Vec<Matcher>,
    /// Settings of the sequence matcher: a TOML file with the keys of `[mapper.sequence]`
    /// (default: the built-in defaults, the same as the mapper's).
    #[arg(long)]
    pub sequence_config: Option<PathBuf>,
    /// Which sequence matcher decides: `dense` (every place of each row, as the mapper's below
    /// 100 000 places) or `sparse` (each row's 32 nearest places, as the mapper's
    /// `mapper.sequence_matcher = "sparse"` runs at a million places;
    /// docs/algorithms/sequence.md).
    #[arg(long, default_value = "dense")]
    pub sequence_matcher: dejavu_eval::sequence::Engine,
    /// Also run the speed suite: the queries re-timed (every 2nd frame, every frame twice,
    /// random stops, random drops, and the same drops with each gap told to the matcher as
    /// capture times would; seeded), AP per variant, tabulated in report.md and plotted in
    /// speed.png / speed.svg.
    #[arg(long)]
    pub speed: bool,
    /// Also write `decisions.csv`: every sequence decision at the main tolerance, one line per
    /// query frame of each evaluated traversal (the speed suite's re-timings and the lighting
    /// suite's included), with its place, whether the truth counts it right, how far outside
    /// the truth it fell, its status, confidence, velocity and line length.
    #[arg(long)]
    pub decisions: bool,
    /// A projection (`dejavu train-projection`, docs/algorithms/projection.md) applied to the
    /// cached descriptors of its model's layer before matching: the rows of that layer then
    /// have its D dimensions.
    #[arg(long)]
    pub projection: Option<PathBuf>,
    /// Which reference frames are places, as the mapper's `mapper.keyframes`: `off` (every
    /// frame) or `auto` (a frame is a place when it differs enough from the last kept one,
    /// docs/algorithms/keyframes.md). With `auto`, pairings are tagged ` [keyframes]` and the
    /// report notes the places kept per traversal.
    #[arg(long, value_enum, default_value = "off")]
    pub keyframes: KeyframesArg,
    /// With `--keyframes auto`: a fixed distance to the last place from which a frame is kept
    /// (the mapper's `mapper.keyframe_distance`).
    #[arg(long, value_name = "DISTANCE")]
    pub keyframe_distance: Option<f64>,
}

/// `--keyframes`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum KeyframesArg {
    /// Every frame is a place.
    Off,
    /// The keyframe rule.
    Auto,
}

impl Args {
    /// The keyframe rule of `--keyframes` and `--keyframe-distance`.
    fn keyframe_rule(&self) -> anyhow::Result<dejavu_sequence::KeyframeRule> {
        use dejavu_sequence::KeyframeRule;
        match (self.keyframes, self.keyframe_distance) {
            (KeyframesArg::Off, None) => Ok(KeyframeRule::Off),
            (KeyframesArg::Off, Some(_)) => {
                bail!("--keyframe-distance needs --keyframes auto")
            }
            (KeyframesArg::Auto, None) => Ok(KeyframeRule::Auto),
            (KeyframesArg::Auto, Some(d)) => KeyframeRule::Distance(d)
                .validated()
                .map_err(|e| anyhow::anyhow!("--keyframe-distance: {e}")),
        }
    }
}

impl Args {
    fn sequence_params(&self) -> anyhow::Result<dejavu_sequence::Params> {
        let Some(path) = &self.sequence_config else { return Ok(Default::default()) };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--sequence-config {}", path.display()))?;
        let p: dejavu_sequence::Params = toml::from_str(&text)
            .with_context(|| format!("--sequence-config {}", path.display()))?;
        p.validate().with_context(|| format!("--sequence-config {}", path.display()))?;
        Ok(p)
    }
}

fn dedup(matchers: &[Matcher]) -> Vec<Matcher> {
    let mut out: Vec<Matcher> = matchers.to_vec();
    out.sort();
    out.dedup();
    out
}

pub(crate) fn default_cache() -> PathBuf {
    if let Some(p) = std::env::var_os("DEJAVU_CACHE") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(p).join("dejavu/descriptors");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache/dejavu/descriptors"),
        None => PathBuf::from(".dejavu-cache"),
    }
}

/// Loads a model through the registry / search path and wraps it for evaluation on the CPU backend.
pub(crate) fn cnn_describer(
    name: &str,
    models_dir: &[PathBuf],
    layers: &str,
    batch: usize,
) -> anyhow::Result<CnnDescriber> {
    let search = dejavu_net::SearchPath::standard(models_dir, "--models-dir");
    let model = dejavu_net::load_model(name, &search)?;
    let layers: Vec<String> = if layers.trim() == "all" {
        descriptor_layers(&model.net)
    } else {
        layers.split(',').map(|l| l.trim().to_string()).filter(|l| !l.is_empty()).collect()
    };
    let backend = dejavu_engine::CpuBackend::new(&model, 0)?;
    let extractor = dejavu_engine::Extractor::new(model, Box::new(backend));
    Ok(CnnDescriber::new(extractor, layers, batch)?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let started = Instant::now();
    let data_root = dejavu_dataset::resolve_data_root(args.data_root.as_deref());
    // Read and check every dataset before any work, so a bad manifest costs nothing.
    let mut datasets = Vec::new();
    for path in &args.dataset {
        let m = Manifest::load(path, data_root.as_deref())?;
        let d = Dataset::open(&m)?;
        eprintln!(
            "dataset {} ({}): {} queries, {} references, {} with a true loop",
            m.name,
            m.pairing,
            d.queries.len(),
            d.reference_images().len(),
            d.truth.queries_with_loop()
        );
        datasets.push(d);
    }
    let mut families: Vec<String> = Vec::new();
    for f in &args.descriptor {
        let f = f.trim().to_ascii_lowercase();
        if !["cnn", "gist", "bovw", "vlad", "fv"].contains(&f.as_str()) {
            bail!("--descriptor {f:?}: expected cnn, gist, bovw, vlad or fv");
        }
        if !families.contains(&f) {
            families.push(f);
        }
    }
    if !args.model.is_empty() && !families.iter().any(|f| f == "cnn") {
        families.insert(0, "cnn".into());
    }
    let cache = Cache::new(args.cache.clone().unwrap_or_else(default_cache));
    let progress = !args.quiet;
    let mut describers: Vec<Box<dyn Describer>> = Vec::new();
    let mut backend_names: Vec<String> = Vec::new();
    for f in &families {
        if f == "cnn" {
            let models = if args.model.is_empty() {
                vec!["squeezenet".to_string()]
            } else {
                args.model.clone()
            };
            for name in &models {
                let d = cnn_describer(name, &args.models_dir, &args.layers, args.batch)?;
                backend_names.push(format!("{name}: {}", d.backend_name()));
                describers.push(Box::new(d));
            }
        } else {
            let method: dejavu_handcrafted::Method =
                f.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
            let training = match (&args.vocab_train, method.needs_vocabulary()) {
                (Some(dir), true) => dejavu_dataset::list_images(dir)?,
                _ => Vec::new(),
            };
            let vocab_dir = cache.dir().join("vocabularies");
            let d = HandcraftedDescriber::new(method, &vocab_dir, &training, progress)
                .with_context(|| format!("preparing {method}"))?;
            describers.push(Box::new(d));
        }
    }
    let opts = run::Options {
        cache,
        tolerance: args.tolerance,
        lighting: args.lighting,
        progress,
        matchers: dedup(&args.matcher),
        sequence: args.sequence_params()?,
        engine: args.sequence_matcher,
        speed: args.speed,
        keyframes: args.keyframe_rule()?,
        decisions: args.decisions,
    };
    let mut notes = Vec::new();
    let projection = match &args.projection {
        Some(path) => {
            let p = dejavu_projection::Projection::load(path)?;
            let source = path.display().to_string();
            dejavu_eval::projection::check_describers(&p, &source, &describers)?;
            let m = p.meta();
            let note = format!(
                "projection {source} (id {}): {} {} {} -> {} ({}, whitening {}, training: {})",
                p.id(),
                m.model,
                m.layer,
                p.input_dim(),
                p.out_dim(),
                m.kind.name(),
                m.whitening,
                m.training
            );
            eprintln!("{note}");
            notes.push(note);
            Some(p)
        }
        None => None,
    };
    let eval = run::evaluate_projected(&datasets, &mut describers, &opts, projection.as_ref())?;
    for (what, kept, of) in &eval.keyframes {
        let note = format!(
            "keyframes ({:?}): {what}: {kept} of {of} places kept ({:.1} %)",
            opts.keyframes,
            100.0 * *kept as f64 / (*of).max(1) as f64
        );
        eprintln!("{note}");
        notes.push(note);
    }
    let info = RunInfo {
        command: std::env::args().collect::<Vec<_>>().join(" "),
        backend: backend_names.join("; "),
        wall_seconds: started.elapsed().as_secs_f64(),
        notes,
    };
    let files = dejavu_eval::output::write_outputs(&args.out, &eval, &info)?;
    println!("{}", dejavu_eval::report::to_csv(&eval.rows).trim_end());
    eprintln!(
        "wrote {} files to {} in {:.1} s (cache {})",
        files.len(),
        args.out.display(),
        started.elapsed().as_secs_f64(),
        opts.cache.dir().display()
    );
    Ok(())
}
