//! The evaluation run: for every dataset and describer, extract (or load from the cache) the
//! descriptors of every image set, match, score at every tolerance, and collect result rows and
//! PR curves. With `lighting`, the queries are also run through the SYNTHETIC photometric suite
//! (`dejavu_image::photometric`) and matched against the untouched references.

use std::time::Instant;

use image::RgbImage;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use dejavu_dataset::{Dataset, GroundTruth, Kind};
use dejavu_image::photometric::{self, Transform};

use crate::cache::{self, Cache};
use crate::decisions::{DecisionTable, explain};
use crate::error::{EvalError, Result};
use crate::plot::Curve;
use crate::protocol::{self, DescriptorMatrix};
use crate::report::ResultRow;
use crate::sequence::{self, Matcher, Speed};
use dejavu_sequence::{Decision, KeyframeRule};

/// Seed of the synthetic lighting suite (image `i` uses `LIGHTING_SEED + i`).
pub const LIGHTING_SEED: u64 = 20150801;

/// Something that turns images into L2-normalised whole-image descriptors: the CNN (one row per
/// image for each requested layer) or a hand-crafted method (one unnamed layer `""`).
pub trait Describer {
    /// `cnn` or the hand-crafted method (`gist`, `bovw`, `vlad`, `fv`).
    fn descriptor(&self) -> String;
    /// The model name for CNN rows, empty otherwise.
    fn model(&self) -> String;
    /// Everything besides the layer and the images that changes the output (model name and
    /// weights, preprocessing, vocabulary...): part of the cache key.
    fn cache_id(&self) -> String;
    /// The layers it is asked for (`[""]` for a single-output describer).
    fn layers(&self) -> Vec<String>;
    /// Images per [`Describer::describe`] call.
    fn batch_size(&self) -> usize;
    /// Descriptors of `layers` for `images`, one matrix per layer, rows in image order.
    fn describe(&mut self, images: &[RgbImage], layers: &[String])
    -> Result<Vec<DescriptorMatrix>>;
}

/// Decodes an image file to 8-bit RGB (grey becomes three channels), via `dejavu-image`.
pub fn decode(path: &std::path::Path) -> Result<RgbImage> {
    dejavu_image::load_rgb(path)
        .map_err(|e| EvalError::Images { path: path.to_path_buf(), message: e.to_string() })
}

/// How an evaluation runs.
#[derive(Clone, Debug)]
pub struct Options {
    /// Where descriptors are cached between runs.
    pub cache: Cache,
    /// Replaces the manifest's main tolerance.
    pub tolerance: Option<usize>,
    /// Also run the synthetic lighting suite on the queries.
    pub lighting: bool,
    /// Show progress bars.
    pub progress: bool,
    /// The matchers evaluated for every descriptor (`single`, `sequence`).
    pub matchers: Vec<Matcher>,
    /// Settings of the sequence matcher.
    pub sequence: dejavu_sequence::Params,
    /// Which sequence matcher decides (dense, or sparse over each row's nearest places).
    pub engine: sequence::Engine,
    /// Also run the speed suite (re-timed queries, `sequence::Speed`).
    pub speed: bool,
    /// Which reference frames are places (`dejavu_sequence::keyframes`, the mapper's
    /// `mapper.keyframes`): with a rule, each matcher sees only the kept places (a single run:
    /// the kept frames; two runs: the kept reference frames) and the pairing is tagged
    /// ` [keyframes]`. Off: every frame is a place.
    pub keyframes: KeyframeRule,
    /// Keep every sequence decision, explained ([`Evaluation::decisions`], `decisions.csv`).
    pub decisions: bool,
}

/// A plot to draw: one per (dataset, pairing).
#[derive(Clone, Debug)]
pub struct PlotSpec {
    /// The manifest's `name`.
    pub dataset: String,
    /// The pairing label.
    pub pairing: String,
    /// One curve per (describer, layer, matcher) evaluated on it.
    pub curves: Vec<Curve>,
}

/// What an evaluation produced: the result rows and the plots to draw.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    /// One row per (dataset, pairing, descriptor, matcher, variant).
    pub rows: Vec<ResultRow>,
    /// One plot per (dataset, pairing).
    pub plots: Vec<PlotSpec>,
    /// With keyframes: per evaluated traversal (label), the places kept and the frames.
    pub keyframes: Vec<(String, usize, usize)>,
    /// With [`Options::decisions`]: the sequence matcher's decisions of every evaluated
    /// traversal at its main tolerance, explained.
    pub decisions: Vec<DecisionTable>,
}

/// Where a traversal's decisions were made: (dataset, model, layer).
type Origin<'a> = (&'a str, &'a str, &'a str);

/// With `opts.decisions`, keeps one traversal's decisions, explained against `truth`
/// (`frames[q]`: query q's recorded frame, for a re-timed traversal).
fn keep_decisions(
    eval: &mut Evaluation,
    opts: &Options,
    (dataset, model, layer): Origin<'_>,
    pairing: &str,
    truth: &GroundTruth,
    decisions: &[Decision],
    frames: Option<&[usize]>,
) {
    if opts.decisions {
        eval.decisions.push(DecisionTable {
            dataset: dataset.to_string(),
            pairing: pairing.to_string(),
            model: model.to_string(),
            layer: layer.to_string(),
            rows: explain(truth, decisions, frames),
        });
    }
}

/// The cache keys of one image set for one describer, and whether each layer is present.
pub(crate) struct SetKeys {
    hashes: Vec<[u8; 32]>,
}

fn progress_bar(show: bool, len: usize, msg: String) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
    {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(msg);
    pb
}

/// Makes sure every layer of `describer` is cached for `images` (under `transform`), extracting
/// the missing layers in one pass. Returns the hashes that key the set.
pub(crate) fn ensure_cached(
    describer: &mut dyn Describer,
    images: &[std::path::PathBuf],
    transform: Option<&Transform>,
    label: &str,
    opts: &Options,
) -> Result<SetKeys> {
    let hashes = cache::hash_files(images)?;
    let id = describer.cache_id();
    let tname = transform.map(|t| t.name).unwrap_or("");
    let missing: Vec<String> = describer
        .layers()
        .into_iter()
        .filter(|l| !opts.cache.contains(&cache::key(&id, l, tname, &hashes)))
        .collect();
    if missing.is_empty() {
        return Ok(SetKeys { hashes });
    }
    let pb = progress_bar(opts.progress, images.len(), label.to_string());
    let start = Instant::now();
    let mut writers: Vec<Option<cache::CacheWriter>> = missing.iter().map(|_| None).collect();
    let batch = describer.batch_size().max(1);
    for (chunk_no, chunk) in images.chunks(batch).enumerate() {
        let decoded: Vec<RgbImage> = chunk
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                let img = decode(p)?;
                Ok(match transform {
                    Some(t) => t.op.apply(&img, LIGHTING_SEED + (chunk_no * batch + i) as u64),
                    None => img,
                })
            })
            .collect::<Result<_>>()?;
        let out = describer.describe(&decoded, &missing)?;
        if out.len() != missing.len() {
            return Err(EvalError::Descriptors {
                what: label.to_string(),
                message: format!("asked for {} layers, got {}", missing.len(), out.len()),
            });
        }
        for ((m, w), layer) in out.iter().zip(writers.iter_mut()).zip(&missing) {
            if m.nrows() != chunk.len() {
                return Err(EvalError::Descriptors {
                    what: format!("{label} layer {layer}"),
                    message: format!("{} rows for {} images", m.nrows(), chunk.len()),
                });
            }
            let writer = match w {
                Some(w) => w,
                None => {
                    w.insert(opts.cache.writer(&cache::key(&id, layer, tname, &hashes), m.ncols())?)
                }
            };
            writer.append(&protocol::values(m))?;
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    let ms = start.elapsed().as_secs_f64() * 1000.0 / images.len().max(1) as f64;
    for w in writers.into_iter().flatten() {
        w.finish(ms)?;
    }
    Ok(SetKeys { hashes })
}

pub(crate) fn load(
    opts: &Options,
    id: &str,
    layer: &str,
    transform: &str,
    keys: &SetKeys,
) -> Result<cache::Cached> {
    let key = cache::key(id, layer, transform, &keys.hashes);
    opts.cache.load(&key)?.ok_or_else(|| EvalError::Cache {
        path: opts.cache.dir().join(&key),
        message: format!("entry for layer '{layer}' vanished while the run was using it"),
    })
}

/// Evaluates every describer on every dataset.
pub fn evaluate(
    datasets: &[Dataset],
    describers: &mut [Box<dyn Describer>],
    opts: &Options,
) -> Result<Evaluation> {
    evaluate_projected(datasets, describers, opts, None)
}

/// As [`evaluate`], with `projection` applied to the cached descriptors of its model's layer
/// before matching (`crate::projection`; the describers were checked with
/// `projection::check_describers`).
pub fn evaluate_projected(
    datasets: &[Dataset],
    describers: &mut [Box<dyn Describer>],
    opts: &Options,
    projection: Option<&dejavu_projection::Projection>,
) -> Result<Evaluation> {
    let mut eval = Evaluation::default();
    let suite = if opts.lighting { photometric::suite() } else { Vec::new() };
    for d in datasets {
        let m = &d.manifest;
        let main_tol = opts.tolerance.unwrap_or(m.tolerance);
        let tag = if opts.keyframes == KeyframeRule::Off { "" } else { " [keyframes]" };
        let pairing_label = |t: usize| format!("{}{tag}", m.pairing_label(t));
        let mut tolerances = vec![main_tol];
        tolerances.extend(m.extra_tolerances.iter().copied().filter(|t| *t != main_tol));
        let plot_start = eval.plots.len();
        for t in &tolerances {
            eval.plots.push(PlotSpec {
                dataset: m.name.clone(),
                pairing: pairing_label(*t),
                curves: Vec::new(),
            });
        }
        for describer in describers.iter_mut() {
            let id = describer.cache_id();
            let who = match describer.model() {
                m if m.is_empty() => describer.descriptor(),
                m => m,
            };
            let set_label = |role: &str| format!("{who} {}/{role}", m.name);
            // Extract (or find cached) every image set.
            let q_keys =
                ensure_cached(describer.as_mut(), &d.queries, None, &set_label("queries"), opts)?;
            let r_keys = match d.kind() {
                Kind::SingleRun => None,
                Kind::TwoRun => Some(ensure_cached(
                    describer.as_mut(),
                    &d.references,
                    None,
                    &set_label("references"),
                    opts,
                )?),
            };
            let mut lit_keys = Vec::new();
            for t in &suite {
                let label = set_label(&format!("queries [synthetic {}]", t.name));
                lit_keys.push(ensure_cached(
                    describer.as_mut(),
                    &d.queries,
                    Some(t),
                    &label,
                    opts,
                )?);
            }
            for layer in describer.layers() {
                let model = describer.model();
                let project = |mut c: cache::Cached| -> Result<cache::Cached> {
                    c.matrix = crate::projection::project(projection, &model, &layer, c.matrix)?;
                    Ok(c)
                };
                let q = project(load(opts, &id, &layer, "", &q_keys)?)?;
                let r = match &r_keys {
                    Some(k) => Some(project(load(opts, &id, &layer, "", k)?)?),
                    None => None,
                };
                let ms = match &r {
                    Some(r) => {
                        let (nq, nr) = (d.queries.len() as f64, d.references.len() as f64);
                        (q.ms_per_image * nq + r.ms_per_image * nr) / (nq + nr).max(1.0)
                    }
                    None => q.ms_per_image,
                };
                let label = format!("{} {} {layer}", m.name, m.pairing);
                let exclude = match m.layout {
                    dejavu_dataset::manifest::Layout::SingleRun { exclude_recent, .. } => {
                        Some(exclude_recent)
                    }
                    dejavu_dataset::manifest::Layout::TwoRun { .. } => None,
                };
                let refs = r.as_ref().map_or(&q.matrix, |r| &r.matrix);
                let row = |pairing: String,
                           s: &protocol::Scores,
                           matcher: Matcher,
                           op: Option<(f64, f64)>,
                           synthetic: Option<String>,
                           speed: Option<String>| ResultRow {
                    dataset: m.name.clone(),
                    pairing,
                    descriptor: describer.descriptor(),
                    model: describer.model(),
                    layer: layer.clone(),
                    dim: q.matrix.ncols(),
                    ap: s.ap,
                    recall_at_100p: s.recall_at_100p,
                    recall_at_1: s.recall_at_1,
                    recall_at_5: s.recall_at_5,
                    recall_at_10: s.recall_at_10,
                    ms_per_image: ms,
                    synthetic,
                    matcher: matcher.name().to_string(),
                    speed,
                    operating_point: op,
                };
                let single = opts.matchers.contains(&Matcher::Single);
                let seq = opts.matchers.contains(&Matcher::Sequence);
                let origin = (m.name.as_str(), model.as_str(), layer.as_str());
                let kept = (opts.keyframes != KeyframeRule::Off)
                    .then(|| sequence::keyframes(opts.keyframes, refs.view()));
                if let Some(k) = &kept {
                    eval.keyframes.push((label.clone(), k.len(), refs.nrows()));
                }
                let full = if seq || opts.speed || kept.is_some() {
                    Some(sequence::full_matrix(&label, &q.matrix, refs)?)
                } else {
                    None
                };
                let kept_rows = match (&full, &kept) {
                    (Some(full), Some(k)) => {
                        Some(sequence::kept_rows(&sequence::rows_of(full.view(), exclude), k))
                    }
                    _ => None,
                };
                let neighbours = match (&kept_rows, &kept) {
                    _ if !single => None,
                    (Some(rows), Some(k)) => Some(sequence::keyframe_single(rows, k)),
                    _ => Some(protocol::search(d, &q.matrix, r.as_ref().map(|r| &r.matrix))?),
                };
                let decisions = match (&full, &kept_rows, &kept) {
                    _ if !seq => None,
                    (_, Some(rows), Some(k)) => Some(sequence::keyframe_decisions(
                        &label,
                        opts.engine,
                        &opts.sequence,
                        (rows, &[]),
                        k,
                        exclude.is_some(),
                    )?),
                    (Some(full), _, _) => {
                        let rows = sequence::rows_of(full.view(), exclude);
                        Some(sequence::decisions(
                            &label,
                            opts.engine,
                            &opts.sequence,
                            &rows,
                            exclude.is_some(),
                        )?)
                    }
                    _ => None,
                };
                for (i, t) in tolerances.iter().enumerate() {
                    let truth = d.truth.with_tolerance(*t);
                    let mut results = Vec::new();
                    if let Some(nn) = &neighbours {
                        let s = protocol::score_with(&truth, exclude, nn);
                        results.push((
                            row(pairing_label(*t), &s, Matcher::Single, None, None, None),
                            s.curve.clone(),
                        ));
                    }
                    if let Some(dec) = &decisions {
                        let o = sequence::score_decisions(&truth, exclude, dec);
                        let pairing = pairing_label(*t);
                        if *t == main_tol {
                            keep_decisions(&mut eval, opts, origin, &pairing, &truth, dec, None);
                        }
                        let op = o.operating_point;
                        results.push((
                            row(pairing, &o.scores, Matcher::Sequence, op, None, None),
                            o.scores.curve.clone(),
                        ));
                    }
                    for (r, curve) in results {
                        if let Some(p) = eval.plots.get_mut(plot_start + i) {
                            let group = if r.model.is_empty() {
                                r.descriptor.clone()
                            } else {
                                r.model.clone()
                            };
                            p.curves.push(Curve { label: r.label(), group, curve });
                        }
                        eval.rows.push(r);
                    }
                }
                // Synthetic lighting: transformed queries against untouched references (for a
                // single run, the untouched frames themselves).
                for (t, keys) in suite.iter().zip(&lit_keys) {
                    let lq = project(load(opts, &id, &layer, t.name, keys)?)?;
                    // (every reference frame a place: the suite is about lighting)
                    let pairing = format!("{} [synthetic: {}]", m.pairing_label(main_tol), t.name);
                    let truth = d.truth.with_tolerance(main_tol);
                    if single {
                        let nn = protocol::search_against(d, &lq.matrix, refs)?;
                        let s = protocol::score_with(&truth, exclude, &nn);
                        let synthetic = Some(t.name.to_string());
                        eval.rows.push(row(
                            pairing.clone(),
                            &s,
                            Matcher::Single,
                            None,
                            synthetic,
                            None,
                        ));
                    }
                    if seq {
                        let lit_full = sequence::full_matrix(&label, &lq.matrix, refs)?;
                        let rows = sequence::rows_of(lit_full.view(), exclude);
                        let dec = sequence::decisions(
                            &label,
                            opts.engine,
                            &opts.sequence,
                            &rows,
                            exclude.is_some(),
                        )?;
                        let o = sequence::score_decisions(&truth, exclude, &dec);
                        keep_decisions(&mut eval, opts, origin, &pairing, &truth, &dec, None);
                        let (op, synthetic) = (o.operating_point, Some(t.name.to_string()));
                        eval.rows.push(row(
                            pairing,
                            &o.scores,
                            Matcher::Sequence,
                            op,
                            synthetic,
                            None,
                        ));
                    }
                }
                // Speed suite: re-timed queries (for a single run, the re-timed traversal).
                if let (true, Some(full)) = (opts.speed, &full) {
                    let truth = d.truth.with_tolerance(main_tol);
                    for v in Speed::ALL {
                        let order = v.order(q.matrix.nrows());
                        let (rows, vtruth) =
                            sequence::retimed(full.view(), &truth, exclude, &order);
                        let pairing = format!("{} [speed: {}]", pairing_label(main_tol), v.name());
                        let speed = Some(v.name().to_string());
                        // the re-timed traversal's own keyframes (a single run), or the
                        // reference's (two runs)
                        let vkept = match (&kept, exclude) {
                            (Some(_), Some(_)) => {
                                let retimed = q.matrix.select(ndarray::Axis(0), &order);
                                let k = sequence::keyframes(opts.keyframes, retimed.view());
                                let what = format!("{label} [speed: {}]", v.name());
                                eval.keyframes.push((what, k.len(), order.len()));
                                Some(k)
                            }
                            (k, _) => k.clone(),
                        };
                        let rows = match &vkept {
                            Some(k) => sequence::kept_rows(&rows, k),
                            None => rows,
                        };
                        if single {
                            let nn = match &vkept {
                                Some(k) => sequence::keyframe_single(&rows, k),
                                None => sequence::single_from_rows(&rows),
                            };
                            let s = protocol::score_with(&vtruth, exclude, &nn);
                            eval.rows.push(row(
                                pairing.clone(),
                                &s,
                                Matcher::Single,
                                None,
                                None,
                                speed.clone(),
                            ));
                        }
                        if seq {
                            let k = vkept.clone().unwrap_or_else(|| sequence::every_place(&rows));
                            // with keyframes a place stands for a stretch of appearance, not a
                            // frame period: no gaps told (as the mapper's frame_gaps refuses)
                            let elapsed =
                                if vkept.is_some() { Vec::new() } else { v.elapsed(&order) };
                            let dec = sequence::keyframe_decisions(
                                &label,
                                opts.engine,
                                &opts.sequence,
                                (&rows, &elapsed),
                                &k,
                                exclude.is_some(),
                            )?;
                            let o = sequence::score_decisions(&vtruth, exclude, &dec);
                            let frames = Some(order.as_slice());
                            keep_decisions(
                                &mut eval, opts, origin, &pairing, &vtruth, &dec, frames,
                            );
                            let op = o.operating_point;
                            eval.rows.push(row(
                                pairing,
                                &o.scores,
                                Matcher::Sequence,
                                op,
                                None,
                                speed,
                            ));
                        }
                    }
                }
            }
        }
    }
    Ok(eval)
}
