//! Result rows, `results.csv` and `report.md` (the paper's Table I: AP with rows = dataset and
//! pairing, columns = layers; Table III: extraction time per image).

use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Exactly the columns of `results.csv`.
pub const CSV_HEADER: &str = "dataset,pairing,descriptor,model,layer,dim,ap,recall_at_100p,\
recall_at_1,ms_per_image,matcher,precision_default,recall_default";

/// One evaluated (dataset, pairing, descriptor) combination.
#[derive(Clone, Debug, PartialEq)]
pub struct ResultRow {
    /// The manifest's `name`.
    pub dataset: String,
    /// The pairing label (`day_left->day_right`, `single-run`, with ` tolN` for a tolerance).
    pub pairing: String,
    /// `cnn`, or a hand-crafted method (`gist`, `bovw`, `vlad`, `fv`).
    pub descriptor: String,
    /// Model name for `cnn` rows, empty for hand-crafted ones.
    pub model: String,
    /// Layer (blob) name for `cnn` rows, empty for hand-crafted ones.
    pub layer: String,
    /// Values per descriptor.
    pub dim: usize,
    /// Non-interpolated average precision.
    pub ap: f64,
    /// The highest recall at 100 % precision.
    pub recall_at_100p: f64,
    /// Recall@1.
    pub recall_at_1: f64,
    /// Recall@5.
    pub recall_at_5: f64,
    /// Recall@10.
    pub recall_at_10: f64,
    /// Descriptor extraction time per image, in milliseconds.
    pub ms_per_image: f64,
    /// Name of the synthetic photometric transform applied to the queries, if any.
    pub synthetic: Option<String>,
    /// `single` (the paper's nearest neighbour) or `sequence` (dejavu-sequence).
    pub matcher: String,
    /// Name of the speed-suite re-timing of the queries, if any.
    pub speed: Option<String>,
    /// Precision and recall of the matcher's own accept rule (the sequence matcher's
    /// self-calibrated decision; none for the single-frame rule, which needs a threshold).
    pub operating_point: Option<(f64, f64)>,
}

impl ResultRow {
    /// The curve/column label: `model layer` for CNN rows, the method for hand-crafted ones.
    pub fn label(&self) -> String {
        let base = if self.descriptor == "cnn" {
            format!("{} {}", self.model, self.layer)
        } else {
            self.descriptor.clone()
        };
        if self.matcher == "sequence" { format!("{base} + sequence") } else { base }
    }
}

pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `results.csv`: the header and one line per row.
pub fn to_csv(rows: &[ResultRow]) -> String {
    let mut out = String::from(CSV_HEADER);
    out.push('\n');
    for r in rows {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.2},{},{},{}",
            csv_field(&r.dataset),
            csv_field(&r.pairing),
            csv_field(&r.descriptor),
            csv_field(&r.model),
            csv_field(&r.layer),
            r.dim,
            r.ap,
            r.recall_at_100p,
            r.recall_at_1,
            r.ms_per_image,
            csv_field(&r.matcher),
            r.operating_point.map_or(String::new(), |(p, _)| format!("{p:.4}")),
            r.operating_point.map_or(String::new(), |(_, r)| format!("{r:.4}")),
        );
    }
    out
}

/// Facts about the run printed at the top of the report.
#[derive(Clone, Debug, Default)]
pub struct RunInfo {
    /// The command line that produced the report.
    pub command: String,
    /// The engine backend the CNN ran on.
    pub backend: String,
    /// Wall-clock time of the whole run.
    pub wall_seconds: f64,
    /// Further lines printed under the header (such as the projection applied).
    pub notes: Vec<String>,
}

/// `report.md`: Table I per model (rows = dataset / pairing, columns = layers, best per row in
/// bold), the hand-crafted table, recall details, the synthetic lighting table and Table III.
pub fn to_markdown(rows: &[ResultRow], info: &RunInfo) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# dejavu evaluation report\n");
    if !info.command.is_empty() {
        let _ = writeln!(md, "Command: `{}`\n", info.command);
    }
    if !info.backend.is_empty() {
        let _ = writeln!(md, "Backend: {}; wall time {:.1} s.\n", info.backend, info.wall_seconds);
    }
    for n in &info.notes {
        let _ = writeln!(md, "{n}\n");
    }
    let _ = writeln!(
        md,
        "AP = area under the non-interpolated precision-recall curve (nearest neighbour per query, \
         threshold swept over its distance; recall over queries that have a true loop). \
         See docs/MANIFEST.md and docs/algorithms/evaluation.md.\n"
    );
    let real: Vec<&ResultRow> =
        rows.iter().filter(|r| r.synthetic.is_none() && r.speed.is_none()).collect();
    let synthetic: Vec<&ResultRow> = rows.iter().filter(|r| r.synthetic.is_some()).collect();

    // Table I, one per model.
    let mut models: Vec<&str> = Vec::new();
    for r in real.iter().filter(|r| r.descriptor == "cnn") {
        if !models.contains(&r.model.as_str()) {
            models.push(&r.model);
        }
    }
    for m in &models {
        let these: Vec<&ResultRow> =
            real.iter().copied().filter(|r| r.descriptor == "cnn" && r.model == *m).collect();
        let _ = writeln!(md, "## Table I - AP per layer: {m}\n");
        table(&mut md, &these, |r| r.layer.clone(), |r| r.ap, true);
        let _ = writeln!(md, "Descriptor dimension per layer: {}\n", dims(&these));
    }
    let hand: Vec<&ResultRow> = real.iter().copied().filter(|r| r.descriptor != "cnn").collect();
    if !hand.is_empty() {
        let _ = writeln!(md, "## Table I - AP of the hand-crafted descriptors\n");
        table(&mut md, &hand, |r| r.descriptor.clone(), |r| r.ap, true);
    }
    if !real.is_empty() {
        let _ = writeln!(md, "## Best descriptor per dataset and pairing\n");
        let _ = writeln!(md, "| dataset | pairing | best | dim | AP | R@100P | R@1 | R@5 | R@10 |");
        let _ = writeln!(md, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |");
        for ((d, p), group) in group_rows(&real) {
            let Some(best) = group.iter().max_by(|a, b| a.ap.total_cmp(&b.ap)) else { continue };
            let _ = writeln!(
                md,
                "| {d} | {p} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                best.label(),
                best.dim,
                best.ap,
                best.recall_at_100p,
                best.recall_at_1,
                best.recall_at_5,
                best.recall_at_10
            );
        }
        let _ = writeln!(md);
    }
    matchers_table(&mut md, &real);
    speed_table(&mut md, rows);
    if !synthetic.is_empty() {
        let _ = writeln!(md, "## SYNTHETIC lighting suite - AP per transform (not real data)\n");
        let _ = writeln!(
            md,
            "Queries transformed by seeded photometric transforms (dejavu_image::photometric); the \
             references are untouched. Rows: dataset / pairing / transform; columns: descriptor.\n"
        );
        let _ = writeln!(
            md,
            "| dataset | pairing | transform (synthetic) | {} |",
            column_names(&synthetic).join(" | ")
        );
        let cols = column_names(&synthetic);
        let _ = writeln!(md, "| --- | --- | --- |{}", " ---: |".repeat(cols.len()));
        let mut groups: BTreeMap<(String, String, String), Vec<&ResultRow>> = BTreeMap::new();
        for r in &synthetic {
            let t = r.synthetic.clone().unwrap_or_default();
            groups.entry((r.dataset.clone(), base_pairing(&r.pairing), t)).or_default().push(r);
        }
        for ((d, p, t), g) in groups {
            let cells: Vec<String> = cols
                .iter()
                .map(|c| {
                    g.iter()
                        .find(|r| &r.label() == c)
                        .map_or("-".to_string(), |r| format!("{:.3}", r.ap))
                })
                .collect();
            let _ = writeln!(md, "| {d} | {p} | {t} | {} |", cells.join(" | "));
        }
        let _ = writeln!(md);
    }
    // Table III.
    let _ = writeln!(md, "## Table III - extraction time per image\n");
    let _ = writeln!(
        md,
        "Wall time of extraction (decode + resize + forward pass computing every requested layer in one \
         pass, or the hand-crafted pipeline) divided by the number of images, measured on the cold run \
         and kept in the descriptor cache.\n"
    );
    let _ = writeln!(md, "| descriptor | model | ms / image |");
    let _ = writeln!(md, "| --- | --- | ---: |");
    let mut seen: BTreeMap<(String, String), f64> = BTreeMap::new();
    for r in &real {
        let e = seen.entry((r.descriptor.clone(), r.model.clone())).or_insert(0.0);
        *e = e.max(r.ms_per_image);
    }
    for ((d, m), ms) in seen {
        let _ = writeln!(md, "| {d} | {} | {ms:.1} |", if m.is_empty() { "-" } else { &m });
    }
    md
}

/// Single frame against sequence, side by side: AP, recall at 100 % precision and, for the
/// sequence matcher, the precision and recall of its own decisions (no threshold set by hand).
fn matchers_table(md: &mut String, real: &[&ResultRow]) {
    if !real.iter().any(|r| r.matcher == "sequence") {
        return;
    }
    let _ = writeln!(md, "## Single frame and sequence matching\n");
    let _ = writeln!(
        md,
        "AP and R@100P sweep each matcher's ranking key (distance; expected chance matches). \
         `decisions` is the sequence matcher's own accept rule with its default settings: \
         precision / recall of what it accepts, with no threshold set per dataset.\n"
    );
    let _ = writeln!(
        md,
        "| dataset | pairing | descriptor | single AP | single R@100P | sequence AP | sequence R@100P | decisions P / R |"
    );
    let _ = writeln!(md, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |");
    for ((d, p), group) in group_rows(real) {
        for single in group.iter().filter(|r| r.matcher == "single") {
            let seq = group.iter().find(|r| {
                r.matcher == "sequence"
                    && r.descriptor == single.descriptor
                    && r.model == single.model
                    && r.layer == single.layer
            });
            let cell =
                |f: fn(&ResultRow) -> f64| seq.map_or("-".into(), |r| format!("{:.3}", f(r)));
            let op = seq
                .and_then(|r| r.operating_point)
                .map_or("-".into(), |(pr, rc)| format!("{pr:.3} / {rc:.3}"));
            let _ = writeln!(
                md,
                "| {d} | {p} | {} | {:.3} | {:.3} | {} | {} | {op} |",
                single.label(),
                single.ap,
                single.recall_at_100p,
                cell(|r| r.ap),
                cell(|r| r.recall_at_100p),
            );
        }
    }
    let _ = writeln!(md);
}

/// The speed suite's AP, one line per evaluated (dataset, pairing, descriptor) that was
/// re-timed: what the report's table and the `speed` plot show.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SpeedSuite {
    /// The re-timings, in the order they were run.
    pub variants: Vec<String>,
    /// One line per re-timed (dataset, pairing, descriptor).
    pub lines: Vec<SpeedLine>,
}

/// One (dataset, pairing, descriptor) of the speed suite.
#[derive(Clone, Debug, PartialEq)]
pub struct SpeedLine {
    /// The manifest's `name`.
    pub dataset: String,
    /// The pairing label.
    pub pairing: String,
    /// [`ResultRow::label`].
    pub label: String,
    /// AP at the original timing.
    pub constant: f64,
    /// AP per [`SpeedSuite::variants`] entry (`None`: not run for this line).
    pub ap: Vec<Option<f64>>,
}

/// The speed suite among `rows` (empty when none was run).
pub fn speed_suite(rows: &[ResultRow]) -> SpeedSuite {
    let speed: Vec<&ResultRow> = rows.iter().filter(|r| r.speed.is_some()).collect();
    let real: Vec<&ResultRow> =
        rows.iter().filter(|r| r.synthetic.is_none() && r.speed.is_none()).collect();
    let mut variants: Vec<String> = Vec::new();
    for r in &speed {
        let v = r.speed.clone().unwrap_or_default();
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    let mut lines = Vec::new();
    for ((d, p), group) in group_rows(&real) {
        for base in group {
            let ap: Vec<Option<f64>> = variants
                .iter()
                .map(|v| {
                    speed
                        .iter()
                        .find(|r| {
                            r.speed.as_deref() == Some(v.as_str())
                                && r.dataset == base.dataset
                                && base_speed_pairing(&r.pairing) == base.pairing
                                && r.label() == base.label()
                        })
                        .map(|r| r.ap)
                })
                .collect();
            if ap.iter().all(Option::is_none) {
                continue;
            }
            lines.push(SpeedLine {
                dataset: d.clone(),
                pairing: p.clone(),
                label: base.label(),
                constant: base.ap,
                ap,
            });
        }
    }
    SpeedSuite { variants, lines }
}

/// The speed suite: AP per re-timing of the queries, beside AP at constant speed.
fn speed_table(md: &mut String, rows: &[ResultRow]) {
    let suite = speed_suite(rows);
    if suite.lines.is_empty() {
        return;
    }
    let _ = writeln!(md, "## Speed suite - AP per re-timing of the queries\n");
    let _ = writeln!(
        md,
        "Queries re-timed (seeded): every 2nd frame, every frame twice, random stops of 5-20 \
         frames, 10 % random drops, and the same drops with the matcher told each frame's gap \
         (`stamped`, as capture times tell it); a single run is re-timed as a whole. \
         `constant` is the original timing. Plotted in `speed.png` / `speed.svg`.\n"
    );
    let _ = writeln!(
        md,
        "| dataset | pairing | descriptor | constant | {} |",
        suite.variants.join(" | ")
    );
    let _ = writeln!(md, "| --- | --- | --- | ---: |{}", " ---: |".repeat(suite.variants.len()));
    for l in &suite.lines {
        let cells: Vec<String> =
            l.ap.iter().map(|a| a.map_or("-".into(), |a| format!("{a:.3}"))).collect();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.3} | {} |",
            l.dataset,
            l.pairing,
            l.label,
            l.constant,
            cells.join(" | ")
        );
    }
    let _ = writeln!(md);
}

/// A speed-suite pairing label is `<pairing> [speed: <variant>]`.
fn base_speed_pairing(p: &str) -> String {
    p.split(" [speed").next().unwrap_or(p).to_string()
}

/// A synthetic pairing label is `<pairing> [synthetic: <transform>]`.
fn base_pairing(p: &str) -> String {
    p.split(" [synthetic").next().unwrap_or(p).to_string()
}

fn group_rows<'a>(rows: &[&'a ResultRow]) -> Vec<((String, String), Vec<&'a ResultRow>)> {
    let mut order: Vec<(String, String)> = Vec::new();
    let mut groups: BTreeMap<(String, String), Vec<&ResultRow>> = BTreeMap::new();
    for r in rows {
        let key = (r.dataset.clone(), r.pairing.clone());
        if !groups.contains_key(&key) {
            order.push(key.clone());
        }
        groups.entry(key).or_default().push(r);
    }
    order.into_iter().filter_map(|k| groups.remove(&k).map(|g| (k, g))).collect()
}

fn column_names(rows: &[&ResultRow]) -> Vec<String> {
    let mut cols: Vec<String> = Vec::new();
    for r in rows {
        let l = r.label();
        if !cols.contains(&l) {
            cols.push(l);
        }
    }
    cols
}

fn dims(rows: &[&ResultRow]) -> String {
    let mut seen: Vec<String> = Vec::new();
    for r in rows {
        let s = format!("{} {}", r.layer, r.dim);
        if !seen.contains(&s) {
            seen.push(s);
        }
    }
    seen.join(", ")
}

fn table(
    md: &mut String,
    rows: &[&ResultRow],
    col: impl Fn(&ResultRow) -> String,
    val: impl Fn(&ResultRow) -> f64,
    bold_best: bool,
) {
    let mut cols: Vec<String> = Vec::new();
    for r in rows {
        let c = col(r);
        if !cols.contains(&c) {
            cols.push(c);
        }
    }
    let _ = writeln!(md, "| dataset | pairing | {} |", cols.join(" | "));
    let _ = writeln!(md, "| --- | --- |{}", " ---: |".repeat(cols.len()));
    for ((d, p), group) in group_rows(rows) {
        let best = group.iter().map(|r| val(r)).fold(f64::NEG_INFINITY, f64::max);
        let cells: Vec<String> = cols
            .iter()
            .map(|c| match group.iter().find(|r| &col(r) == c) {
                Some(r) if bold_best && val(r) == best => format!("**{:.3}**", val(r)),
                Some(r) => format!("{:.3}", val(r)),
                None => "-".into(),
            })
            .collect();
        let _ = writeln!(md, "| {d} | {p} | {} |", cells.join(" | "));
    }
    let _ = writeln!(md);
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn row(d: &str, p: &str, layer: &str, ap: f64) -> ResultRow {
        ResultRow {
            dataset: d.into(),
            pairing: p.into(),
            descriptor: "cnn".into(),
            model: "squeezenet".into(),
            layer: layer.into(),
            dim: 10,
            ap,
            recall_at_100p: 0.1,
            recall_at_1: 0.5,
            recall_at_5: 0.6,
            recall_at_10: 0.7,
            ms_per_image: 12.345,
            synthetic: None,
            matcher: "single".into(),
            speed: None,
            operating_point: None,
        }
    }

    #[test]
    fn csv_has_exact_columns() {
        let csv = to_csv(&[row("gp", "a->b tol2", "fire6/concat", 0.81149)]);
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some(CSV_HEADER));
        assert_eq!(
            lines.next(),
            Some("gp,a->b tol2,cnn,squeezenet,fire6/concat,10,0.8115,0.1000,0.5000,12.35,single,,")
        );
        let seq = ResultRow {
            matcher: "sequence".into(),
            operating_point: Some((1.0, 0.825)),
            ..row("gp", "a->b tol2", "pool5", 0.99)
        };
        let csv = to_csv(&[seq]);
        assert!(csv.ends_with(",sequence,1.0000,0.8250\n"), "{csv}");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
    }

    /// A sequence row of `p`, re-timed by `variant` when given.
    pub(crate) fn retimed(p: &str, variant: Option<&str>, ap: f64) -> ResultRow {
        let pairing = variant.map_or(p.to_string(), |v| format!("{p} [speed: {v}]"));
        ResultRow {
            matcher: "sequence".into(),
            speed: variant.map(str::to_string),
            ..row("gp", &pairing, "pool5", ap)
        }
    }

    #[test]
    fn the_speed_suite_lines_each_retiming_up_with_its_constant_row() {
        let rows = vec![
            retimed("a->b tol2", None, 1.0),
            retimed("a->b tol2", Some("every 2nd frame"), 0.97),
            retimed("c->d tol2", None, 0.9),
            retimed("a->b tol2", Some("10 % dropped"), 0.95),
            retimed("c->d tol2", Some("10 % dropped"), 0.8),
            row("gp", "e->f tol2", "pool5", 0.5),
        ];
        let suite = speed_suite(&rows);
        assert_eq!(suite.variants, ["every 2nd frame", "10 % dropped"]);
        let got: Vec<(&str, f64, &[Option<f64>])> =
            suite.lines.iter().map(|l| (l.pairing.as_str(), l.constant, &l.ap[..])).collect();
        assert_eq!(
            got,
            [
                ("a->b tol2", 1.0, &[Some(0.97), Some(0.95)][..]),
                ("c->d tol2", 0.9, &[None, Some(0.8)][..])
            ]
        );
        let md = to_markdown(&rows, &RunInfo::default());
        assert!(
            md.contains("| gp | c->d tol2 | squeezenet pool5 + sequence | 0.900 | - | 0.800 |"),
            "{md}"
        );
        assert!(speed_suite(&rows[2..3]).lines.is_empty());
    }

    #[test]
    fn markdown_table_bolds_best_layer() {
        let rows = vec![
            row("gp", "x", "pool3", 0.3),
            row("gp", "x", "pool5", 0.7),
            row("lip6", "single-run", "pool5", 0.2),
        ];
        let md = to_markdown(&rows, &RunInfo::default());
        assert!(md.contains("| dataset | pairing | pool3 | pool5 |"), "{md}");
        assert!(md.contains("| gp | x | 0.300 | **0.700** |"), "{md}");
        assert!(md.contains("| lip6 | single-run | - | **0.200** |"), "{md}");
        assert!(md.contains("Table III"));
    }
}
