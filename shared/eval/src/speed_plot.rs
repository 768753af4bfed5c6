//! The speed suite as a plot (PNG and SVG, plotters): one band per evaluated (dataset, pairing,
//! descriptor), one horizontal bar per re-timing of the queries with constant speed first, AP
//! on the x axis and printed at each bar's end.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{EvalError, Result};
use crate::plot::{FAMILY, Figure, colour, write_png_and_svg};
use crate::report::SpeedSuite;

/// Pixels per bar, between bands, and for the labels left of the bars.
const BAR: u32 = 16;
const BAND_GAP: u32 = 14;
const LABEL_WIDTH: u32 = 420;
/// Pixels above the bars: the title and the legend.
const HEAD: u32 = 80;

/// Draws `suite` into `stem.png` and `stem.svg`; nothing to draw (no line) is an error.
pub fn write_speed_plot(stem: &Path, title: &str, suite: &SpeedSuite) -> Result<()> {
    if suite.lines.is_empty() {
        let path = stem.with_extension("png");
        return Err(EvalError::Output { path, message: "no speed-suite results".into() });
    }
    let bars = suite.variants.len() as u32 + 1;
    let height = HEAD + 90 + suite.lines.len() as u32 * (bars * BAR + BAND_GAP);
    write_png_and_svg(stem, (1200, height), &SpeedFigure { title, suite })
}

/// The speed suite's figure: its title and lines.
struct SpeedFigure<'a> {
    title: &'a str,
    suite: &'a SpeedSuite,
}

impl Figure for SpeedFigure<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        let (title, suite) = (self.title, self.suite);
        let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
        root.fill(&WHITE).map_err(e)?;
        let names: Vec<&str> =
            std::iter::once("constant").chain(suite.variants.iter().map(String::as_str)).collect();
        // the title and the legend (one swatch per re-timing) above the bars
        let (head, body) = root.split_vertically(HEAD);
        let (w, _) = head.dim_in_pixel();
        let title_font: TextStyle = (FAMILY, 22).into();
        let (tw, _) = head.estimate_text_size(title, &title_font).map_err(e)?;
        head.draw(&Text::new(title, ((w as i32 - tw as i32) / 2, 12), title_font)).map_err(e)?;
        let font: TextStyle = (FAMILY, 14).into();
        let mut x = 24;
        for (v, name) in names.iter().enumerate() {
            head.draw(&Rectangle::new([(x, 52), (x + 14, 66)], colour(v).filled())).map_err(e)?;
            head.draw(&Text::new(name.to_string(), (x + 20, 52), font.clone())).map_err(e)?;
            let (nw, _) = head.estimate_text_size(name, &font).map_err(e)?;
            x += 20 + nw as i32 + 18;
        }
        let per_band = names.len() as f64 + BAND_GAP as f64 / BAR as f64;
        let span = suite.lines.len() as f64 * per_band;
        let mut chart = ChartBuilder::on(&body)
            .margin(16)
            .x_label_area_size(56)
            .y_label_area_size(LABEL_WIDTH)
            .build_cartesian_2d(0f64..1.12f64, span..0f64)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("AP")
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 18))
            .x_labels(12)
            .x_label_formatter(&|x| if *x <= 1.0 { format!("{x:.1}") } else { String::new() })
            .y_labels(0)
            .disable_y_mesh()
            .light_line_style(WHITE)
            .draw()
            .map_err(e)?;
        for (b, line) in suite.lines.iter().enumerate() {
            let top = b as f64 * per_band;
            let values = std::iter::once(Some(line.constant)).chain(line.ap.iter().copied());
            for (v, ap) in values.enumerate() {
                let Some(ap) = ap.filter(|a| a.is_finite()) else { continue };
                let (y0, y1) = (top + v as f64 + 0.1, top + v as f64 + 0.9);
                let bar = Rectangle::new([(0.0, y0), (ap, y1)], colour(v).filled());
                chart.draw_series(std::iter::once(bar)).map_err(e)?;
                let value =
                    Text::new(format!("{ap:.3}"), (ap + 0.005, y0), (FAMILY, 12).into_font());
                chart.draw_series(std::iter::once(value)).map_err(e)?;
            }
            // the band's name, left of its bars (backend coordinates: drawn on the root)
            let (x, y) = chart.backend_coord(&(0.0, top + 0.2));
            let at = |dy: i32| (x - LABEL_WIDTH as i32 + 8, y + dy);
            let label = format!("{} {}", line.dataset, line.pairing);
            root.draw(&Text::new(label, at(0), (FAMILY, 14).into_font())).map_err(e)?;
            root.draw(&Text::new(line.label.clone(), at(18), (FAMILY, 12).into_font()))
                .map_err(e)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::SpeedLine;

    #[test]
    fn writes_png_and_svg_with_every_band_and_variant() {
        let dir = tempfile::tempdir().expect("tempdir");
        let suite = SpeedSuite {
            variants: vec!["every 2nd frame".into(), "10 % dropped".into()],
            lines: vec![
                SpeedLine {
                    dataset: "gardens_point".into(),
                    pairing: "day_left->night_right tol2".into(),
                    label: "squeezenet pool5 + sequence".into(),
                    constant: 1.0,
                    ap: vec![Some(0.969), Some(0.947)],
                },
                SpeedLine {
                    dataset: "lip6".into(),
                    pairing: "single-run".into(),
                    label: "squeezenet pool5 + sequence".into(),
                    constant: 0.238,
                    ap: vec![None, Some(0.172)],
                },
            ],
        };
        let stem = dir.path().join("speed");
        write_speed_plot(&stem, "speed suite", &suite).expect("plot");
        let png = std::fs::read(stem.with_extension("png")).expect("png");
        assert_eq!(png.get(1..4), Some(&b"PNG"[..]));
        let svg = std::fs::read_to_string(stem.with_extension("svg")).expect("svg");
        for text in [
            "day_left-&gt;night_right tol2",
            "single-run",
            "constant",
            "every 2nd frame",
            "10 % dropped",
            "0.969",
            "0.947",
            "0.238",
            "0.172",
        ] {
            assert!(svg.contains(text), "{text} missing from the plot");
        }
    }

    #[test]
    fn an_ap_that_is_not_a_number_is_left_out_not_drawn() {
        let dir = tempfile::tempdir().expect("tempdir");
        let suite = SpeedSuite {
            variants: vec!["10 % dropped".into()],
            lines: vec![SpeedLine {
                dataset: "d".into(),
                pairing: "p".into(),
                label: "l".into(),
                constant: f64::NAN,
                ap: vec![Some(0.5)],
            }],
        };
        let stem = dir.path().join("speed");
        write_speed_plot(&stem, "t", &suite).expect("plot");
        let svg = std::fs::read_to_string(stem.with_extension("svg")).expect("svg");
        assert!(svg.contains("0.500") && !svg.contains("NaN"), "{svg}");
    }

    #[test]
    fn nothing_to_draw_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let err = write_speed_plot(&dir.path().join("speed"), "t", &SpeedSuite::default())
            .expect_err("empty");
        assert!(err.to_string().contains("speed.png"), "{err}");
    }
}
