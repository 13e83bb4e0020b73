//! PNG plots: precision-recall curves as the paper's Fig. 6 (one panel per K, one curve per
//! method) and line charts for training curves. Drawn with plotters; text uses the DejaVu Sans
//! shipped with the binary (`AIRLOC_FONT` names another `.ttf`).

use std::path::{Path, PathBuf};

use airloc_data::atomic::TempPath;
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::eval::Report;
use crate::{InferError, Result};

/// DejaVu Sans, shipped with the binary so that plots render on a machine without fonts
/// (licence: `fonts/LICENSE-DejaVu`, the Bitstream Vera licence; DejaVu's changes are public
/// domain).
const EMBEDDED_FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Register plotters' `sans-serif` once per process: the `.ttf` that `AIRLOC_FONT` names, else
/// the embedded DejaVu Sans.
fn font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        if let Some(p) = std::env::var_os("AIRLOC_FONT").map(PathBuf::from) {
            let bytes =
                std::fs::read(&p).map_err(|e| format!("AIRLOC_FONT: {}: {e}", p.display()))?;
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| format!("AIRLOC_FONT: {}: not a TrueType font", p.display()));
        }
        plotters::style::register_font("sans-serif", FontStyle::Normal, EMBEDDED_FONT)
            .map_err(|_| "the embedded font does not load".to_string())
    })
    .clone()
    .map_err(InferError::Input)
}

fn err(path: &Path, e: impl std::fmt::Display) -> InferError {
    InferError::Input(format!("{}: cannot draw the plot: {e}", path.display()))
}

/// A temporary sibling (plotters writes by path, picking PNG by the suffix) that [`finish`]
/// renames over `path`, so a failed plot leaves the old file ([`airloc_data::atomic`]).
fn tmp_of(path: &Path) -> Result<TempPath> {
    airloc_data::atomic::temp_beside(path, "", ".tmp.png")
        .map(|t| t.into_temp_path())
        .map_err(|(p, e)| InferError::Input(format!("{}: {e}", p.display())))
}

fn finish(tmp: TempPath, path: &Path) -> Result<()> {
    airloc_data::atomic::persist(tmp, path)
        .map_err(|(p, e)| InferError::Input(format!("{}: {e}", p.display())))
}

/// Precision over recall, one panel per K and one curve per method (for `airloc`, the
/// setting closest to T_diff 0.1, w 10).
pub fn pr_curves(report: &Report, path: &Path) -> Result<()> {
    font()?;
    let mut ks: Vec<usize> = report.results.iter().map(|r| r.k).collect();
    ks.sort();
    ks.dedup();
    if ks.is_empty() {
        return Err(InferError::Input(
            "nothing to plot: the report is empty".into(),
        ));
    }
    let tmp = tmp_of(path)?;
    {
        let width = 480 * ks.len() as u32;
        let root = BitMapBackend::new(&tmp, (width, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(path, e))?;
        let panels = root.split_evenly((1, ks.len()));
        for (panel, &k) in panels.iter().zip(&ks) {
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("K = {k}"), ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
                .map_err(|e| err(path, e))?;
            chart
                .configure_mesh()
                .x_desc("recall")
                .y_desc("precision")
                .draw()
                .map_err(|e| err(path, e))?;
            let mut methods: Vec<&str> = Vec::new();
            for r in report.results.iter().filter(|r| r.k == k) {
                if !methods.contains(&r.method.as_str()) {
                    methods.push(&r.method);
                }
            }
            for (i, m) in methods.iter().enumerate() {
                let row = report
                    .results
                    .iter()
                    .filter(|r| r.k == k && r.method == *m)
                    .min_by(|a, b| {
                        // The paper's ensemble, or the setting nearest it.
                        let paper = crate::Ensemble::default();
                        let d = |r: &crate::eval::ResultRow| {
                            let e = r.ensemble.unwrap_or(paper);
                            (e.t_diff - paper.t_diff).abs() + (e.w - paper.w).abs() / 100.0
                        };
                        d(a).total_cmp(&d(b))
                    });
                let Some(row) = row else { continue };
                let color = Palette99::pick(i).to_rgba();
                chart
                    .draw_series(LineSeries::new(
                        row.curve.points.iter().map(|p| (p[1], p[0])),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| err(path, e))?
                    .label(format!("{m} (AUC {:.3})", row.pr_auc))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerLeft)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))?;
    }
    finish(tmp, path)
}

/// One panel of line series sharing an x axis.
pub struct Panel<'a> {
    pub title: &'a str,
    pub y_label: &'a str,
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels side by side over a common x axis (e.g. loss and accuracy per epoch).
pub fn line_panels(panels: &[Panel<'_>], x_label: &str, path: &Path) -> Result<()> {
    font()?;
    if panels.is_empty() {
        return Err(InferError::Input("nothing to plot".into()));
    }
    let tmp = tmp_of(path)?;
    {
        let root = BitMapBackend::new(&tmp, (520 * panels.len() as u32, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(path, e))?;
        for (area, panel) in root.split_evenly((1, panels.len())).iter().zip(panels) {
            let pts = panel.series.iter().flat_map(|s| s.1.iter());
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for &(x, y) in pts {
                if x.is_finite() && y.is_finite() {
                    (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
                }
            }
            if x0 > x1 {
                (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
            }
            let pad = ((y1 - y0) * 0.08).max(1e-3);
            let mut chart = ChartBuilder::on(area)
                .caption(panel.title, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(56)
                .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
                .map_err(|e| err(path, e))?;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(panel.y_label)
                .draw()
                .map_err(|e| err(path, e))?;
            for (i, (name, points)) in panel.series.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                chart
                    .draw_series(LineSeries::new(
                        points.iter().copied(),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| err(path, e))?
                    .label(name.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                    });
                chart
                    .draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(|e| err(path, e))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))?;
    }
    finish(tmp, path)
}
