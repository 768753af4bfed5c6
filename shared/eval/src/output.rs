//! Writing an evaluation's outputs atomically: `results.csv`, `report.md`, the PR plots, the
//! speed suite's plot when it ran and, when the decisions were kept, `decisions.csv` are
//! written into a temporary folder beside `DIR` and renamed into place only when all are
//! complete, so an error leaves either the previous `DIR` or none, never a half-written one.

use std::path::{Path, PathBuf};

use crate::decisions;
use crate::error::{EvalError, Result};
use crate::plot;
use crate::report::{self, RunInfo};
use crate::run::Evaluation;
use crate::speed_plot;

/// An output error renamed to the file's final place, `dir/file` (a plot is drawn in the
/// staging folder).
fn named(dir: &Path, file: &str) -> impl Fn(EvalError) -> EvalError {
    let path = dir.join(file);
    move |e| match e {
        EvalError::Output { message, .. } => EvalError::Output { path: path.clone(), message },
        other => other,
    }
}

/// Draws one plot into the staging folder `tmp`; errors name the file's final place in `dir`.
fn write_plot(
    tmp: &Path,
    dir: &Path,
    stem: &str,
    title: &str,
    curves: &[plot::Curve],
    files: &mut Vec<String>,
) -> Result<()> {
    plot::write_pr_plot(&tmp.join(stem), title, curves)
        .map_err(named(dir, &format!("{stem}.png")))?;
    files.push(format!("{stem}.png"));
    files.push(format!("{stem}.svg"));
    Ok(())
}

/// `pr_<dataset>_<pairing>` with every character outside `[A-Za-z0-9._-]` replaced by `_`
/// (`->` becomes `-`).
pub fn plot_stem(dataset: &str, pairing: &str) -> String {
    let clean = |s: &str| -> String {
        s.replace("->", "-")
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '_' })
            .collect()
    };
    format!("pr_{}_{}", clean(dataset), clean(pairing))
}

/// Writes every output of `eval` to `dir`, replacing what was there. Returns the files written.
pub fn write_outputs(dir: &Path, eval: &Evaluation, info: &RunInfo) -> Result<Vec<PathBuf>> {
    let out_err = |path: &Path, e: std::io::Error| EvalError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| out_err(&parent, e))?;
    let name =
        dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}.partial-"))
        .tempdir_in(&parent)
        .map_err(|e| out_err(&parent, e))?;
    let mut files = vec!["results.csv".to_string(), "report.md".to_string()];
    std::fs::write(tmp.path().join("results.csv"), report::to_csv(&eval.rows))
        .map_err(|e| out_err(dir, e))?;
    std::fs::write(tmp.path().join("report.md"), report::to_markdown(&eval.rows, info))
        .map_err(|e| out_err(dir, e))?;
    if !eval.decisions.is_empty() {
        std::fs::write(tmp.path().join("decisions.csv"), decisions::to_csv(&eval.decisions))
            .map_err(|e| out_err(dir, e))?;
        files.push("decisions.csv".to_string());
    }
    for p in eval.plots.iter().filter(|p| !p.curves.is_empty()) {
        let stem = plot_stem(&p.dataset, &p.pairing);
        let title = format!("{} - {}", p.dataset, p.pairing);
        write_plot(tmp.path(), dir, &stem, &title, &p.curves, &mut files)?;
        // With several layers per model, also the best layer of each model / method alone.
        let best = plot::best_per_group(&p.curves);
        if best.len() < p.curves.len() {
            write_plot(
                tmp.path(),
                dir,
                &format!("{stem}_best"),
                &format!("{title} (best layer of each)"),
                &best,
                &mut files,
            )?;
        }
    }
    let suite = report::speed_suite(&eval.rows);
    if !suite.lines.is_empty() {
        let title = "Speed suite: AP per re-timing of the queries";
        speed_plot::write_speed_plot(&tmp.path().join("speed"), title, &suite)
            .map_err(named(dir, "speed.png"))?;
        files.push("speed.png".to_string());
        files.push("speed.svg".to_string());
    }
    // Swap into place: old DIR aside, new one in, old one removed.
    let staged = tmp.keep();
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    let had_old = dir.exists();
    if had_old {
        std::fs::rename(dir, &old).map_err(|e| out_err(dir, e))?;
    }
    if let Err(e) = std::fs::rename(&staged, dir) {
        if had_old {
            let _ = std::fs::rename(&old, dir);
        }
        let _ = std::fs::remove_dir_all(&staged);
        return Err(out_err(dir, e));
    }
    if had_old {
        std::fs::remove_dir_all(&old).map_err(|e| out_err(&old, e))?;
    }
    Ok(files.into_iter().map(|f| dir.join(f)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stems_are_file_safe() {
        assert_eq!(
            plot_stem("gardens_point", "day_left->day_right tol2"),
            "pr_gardens_point_day_left-day_right_tol2"
        );
        assert_eq!(plot_stem("x/y", "a [synthetic: b]"), "pr_x_y_a__synthetic__b_");
    }

    #[test]
    fn a_speed_suite_is_plotted_beside_the_report() {
        use crate::report::tests::retimed;
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("report");
        let eval = Evaluation {
            rows: vec![
                retimed("a->b tol2", None, 1.0),
                retimed("a->b tol2", Some("10 % dropped"), 0.95),
            ],
            ..Evaluation::default()
        };
        let files = write_outputs(&out, &eval, &RunInfo::default()).expect("write");
        for f in ["speed.png", "speed.svg"] {
            assert!(files.contains(&out.join(f)) && out.join(f).is_file(), "{f}");
        }
        let without = write_outputs(&out, &Evaluation::default(), &RunInfo::default());
        assert!(!without.expect("write").iter().any(|f| f.ends_with("speed.png")));
    }

    #[test]
    fn replaces_previous_outputs_whole() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("report");
        std::fs::create_dir_all(&out).expect("mkdir");
        std::fs::write(out.join("stale.txt"), "old").expect("write");
        let files =
            write_outputs(&out, &Evaluation::default(), &RunInfo::default()).expect("write");
        assert_eq!(files.len(), 2);
        assert!(out.join("results.csv").is_file() && !out.join("stale.txt").exists());
        let left: Vec<_> = std::fs::read_dir(dir.path()).expect("ls").collect();
        assert_eq!(left.len(), 1, "no temporary folders left behind");
    }
}
