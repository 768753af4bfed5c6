//! PR-curve plots (PNG and SVG, plotters) with one curve per descriptor/layer, a legend and
//! labelled axes. The font (DejaVu Sans, Bitstream Vera licence in `assets/LICENSE-DejaVu.txt`)
//! is compiled in, so no system font is needed.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{EvalError, Result};
use crate::metrics::PrCurve;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();
pub(crate) const FAMILY: &str = "sans-serif";

/// One curve of a plot.
#[derive(Clone, Debug)]
pub struct Curve {
    /// The legend entry.
    pub label: String,
    /// What the curve is one variant of: the model for CNN layers, the method otherwise
    /// ([`best_per_group`] keeps the best-AP curve of each group).
    pub group: String,
    /// The points drawn.
    pub curve: PrCurve,
}

/// The highest-AP curve of each group, in order of first appearance: the readable summary of a
/// plot with every layer of several networks on it.
pub fn best_per_group(curves: &[Curve]) -> Vec<Curve> {
    let mut best: Vec<(f64, &Curve)> = Vec::new();
    for c in curves {
        let ap = c.curve.average_precision();
        match best.iter_mut().find(|(_, b)| b.group == c.group) {
            Some(slot) if ap > slot.0 => *slot = (ap, c),
            Some(_) => {}
            None => best.push((ap, c)),
        }
    }
    best.into_iter().map(|(_, c)| c.clone()).collect()
}

/// Legend geometry (pixels).
const LEGEND_ROW: u32 = 22;
const LEGEND_TOP: u32 = 50;

fn register_font() {
    REGISTER.call_once(|| {
        // The font is compiled in; a failure here would be a broken build, and plotters then
        // reports the missing font on first use.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
    });
}

/// A figure drawn the same on any plotters backend.
pub(crate) trait Figure {
    /// Draws the whole figure on `root`; an error is plotters' message.
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>;
}

/// Draws `figure` at `size` pixels into `stem.png` and `stem.svg`; errors name the file.
pub(crate) fn write_png_and_svg(stem: &Path, size: (u32, u32), figure: &impl Figure) -> Result<()> {
    register_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let err =
        |path: &Path, message: String| EvalError::Output { path: path.to_path_buf(), message };
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        figure.draw(&root).map_err(|m| err(&png, m))?;
        root.present().map_err(|e| err(&png, e.to_string()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        figure.draw(&root).map_err(|m| err(&svg, m))?;
        root.present().map_err(|e| err(&svg, e.to_string()))?;
    }
    Ok(())
}

/// A PR plot: its title and curves.
struct PrFigure<'a> {
    title: &'a str,
    curves: &'a [Curve],
}

/// Draws `curves` into `path.png` and `path.svg` (`stem` without extension).
pub fn write_pr_plot(stem: &Path, title: &str, curves: &[Curve]) -> Result<()> {
    // Tall enough for a legend row per curve (every layer of three networks is ~50 curves).
    let size = (1200, 720u32.max(LEGEND_TOP + LEGEND_ROW * curves.len() as u32 + 16));
    write_png_and_svg(stem, size, &PrFigure { title, curves })
}

/// Hues spaced by the golden ratio, so neighbouring legend entries (adjacent layers) differ
/// clearly however many curves there are; lightness alternates for a second cue.
pub(crate) fn colour(i: usize) -> RGBColor {
    let hue = (i as f64 * 0.618_033_988_75).fract();
    let light = if i.is_multiple_of(2) { 0.40 } else { 0.55 };
    let hsl = HSLColor(hue, 0.8, light);
    let (r, g, b) = hsl.rgb();
    RGBColor(r, g, b)
}

impl Figure for PrFigure<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        let (title, curves) = (self.title, self.curves);
        let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
        root.fill(&WHITE).map_err(e)?;
        let (w, _) = root.dim_in_pixel();
        let (plot, legend) = root.split_horizontally(w.saturating_sub(380));
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, (FAMILY, 22))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("recall")
            .y_desc("precision")
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 18))
            .x_labels(11)
            .y_labels(11)
            .draw()
            .map_err(e)?;
        for (i, c) in curves.iter().enumerate() {
            let col = colour(i);
            // Step curve: precision holds until the next recall level.
            let mut pts: Vec<(f64, f64)> = Vec::with_capacity(c.curve.points.len() * 2 + 1);
            let mut prev_r = 0.0;
            for p in &c.curve.points {
                if pts.is_empty() {
                    pts.push((0.0, p.precision));
                }
                pts.push((prev_r, p.precision));
                pts.push((p.recall, p.precision));
                prev_r = p.recall;
            }
            chart.draw_series(LineSeries::new(pts, col.stroke_width(2))).map_err(e)?;
        }
        legend.fill(&WHITE).map_err(e)?;
        let (row, top) = (LEGEND_ROW as i32, LEGEND_TOP as i32);
        legend
            .draw(&Text::new("descriptor / layer (AP)", (8, top - 28), (FAMILY, 16).into_font()))
            .map_err(e)?;
        for (i, c) in curves.iter().enumerate() {
            let y = top + row * i as i32;
            let col = colour(i);
            legend
                .draw(&PathElement::new(vec![(8, y + 8), (38, y + 8)], col.stroke_width(3)))
                .map_err(e)?;
            let label = format!("{} ({:.3})", c.label, c.curve.average_precision());
            legend.draw(&Text::new(label, (46, y), (FAMILY, 14).into_font())).map_err(e)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_png_and_svg_with_text() {
        let dir = tempfile::tempdir().expect("tempdir");
        let c = PrCurve::from_scores(&[(0.1, true), (0.2, false), (0.3, true)], 3);
        let curves = vec![
            Curve {
                label: "cnn squeezenet pool5".into(),
                group: "squeezenet".into(),
                curve: c.clone(),
            },
            Curve { label: "gist".into(), group: "gist".into(), curve: c },
        ];
        let stem = dir.path().join("pr_test_pairing");
        write_pr_plot(&stem, "test: pairing", &curves).expect("plot");
        let png = std::fs::read(stem.with_extension("png")).expect("png");
        assert_eq!(png.get(1..4), Some(&b"PNG"[..]));
        let svg = std::fs::read_to_string(stem.with_extension("svg")).expect("svg");
        assert!(svg.contains("recall") && svg.contains("precision") && svg.contains("gist"));
    }

    #[test]
    fn best_per_group_keeps_the_highest_ap_of_each_group_in_first_seen_order() {
        let good = PrCurve::from_scores(&[(0.1, true), (0.2, true)], 2);
        let bad = PrCurve::from_scores(&[(0.1, false), (0.2, true)], 2);
        let c = |label: &str, group: &str, curve: &PrCurve| Curve {
            label: label.into(),
            group: group.into(),
            curve: curve.clone(),
        };
        let curves = vec![
            c("s conv1", "s", &bad),
            c("gist", "gist", &bad),
            c("s pool5", "s", &good),
            c("s fc", "s", &bad),
        ];
        let best: Vec<String> = best_per_group(&curves).into_iter().map(|c| c.label).collect();
        assert_eq!(best, ["s pool5", "gist"]);
    }
}
