//! Plots, each written as PNG and beside it as SVG: precision-recall curves as the paper's
//! Fig. 6 (one panel per K, one curve per method), accuracy against K, the T_diff and w sweeps
//! (Tables V and VI), a confusion matrix per building, and line charts for training curves.
//! Drawn with plotters; text in the PNGs uses the DejaVu Sans shipped with the binary
//! (`AIRLOC_FONT` names another `.ttf`). Every line has its own colour, dash and marker, so a
//! line hidden under another still shows.

use std::path::{Path, PathBuf};

use airloc_data::atomic::TempPath;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::eval::{Report, ResultRow};
use crate::{Ensemble, InferError, Result};

/// DejaVu Sans, shipped with the binary so that plots render on a machine without fonts
/// (licence: `fonts/LICENSE-DejaVu`, the Bitstream Vera licence; DejaVu's changes are public
/// domain).
const EMBEDDED_FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Register plotters' `sans-serif` once per process: the `.ttf` that `AIRLOC_FONT` names, else
/// the embedded DejaVu Sans.
pub(crate) fn font() -> Result<()> {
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

/// A drawing's error, as text (each backend has its own error type).
type Drawn = std::result::Result<(), String>;

fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// The SVG written beside a PNG: the same name, `.svg`.
pub fn svg_of(png: &Path) -> PathBuf {
    png.with_extension("svg")
}

/// Draw once into a PNG at `path` and once into an SVG beside it, each through a temporary
/// sibling renamed into place, so a failed plot leaves the old files ([`airloc_data::atomic`]).
fn render(
    path: &Path,
    size: (u32, u32),
    png: impl FnOnce(DrawingArea<BitMapBackend<'_>, Shift>) -> Drawn,
    svg: impl FnOnce(DrawingArea<SVGBackend<'_>, Shift>) -> Drawn,
) -> Result<()> {
    font()?;
    let fail =
        |e: String| InferError::Input(format!("{}: cannot draw the plot: {e}", path.display()));
    let tmp = tmp_of(path, ".tmp.png")?;
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        png(root).map_err(fail)?;
    }
    finish(tmp, path)?;
    let svg_path = svg_of(path);
    let tmp = tmp_of(&svg_path, ".tmp.svg")?;
    {
        let root = SVGBackend::new(&tmp, size).into_drawing_area();
        svg(root).map_err(fail)?;
    }
    finish(tmp, &svg_path)
}

pub(crate) fn tmp_of(path: &Path, suffix: &str) -> Result<TempPath> {
    airloc_data::atomic::temp_beside(path, "", suffix)
        .map(|t| t.into_temp_path())
        .map_err(|(p, e)| InferError::Input(format!("{}: {e}", p.display())))
}

pub(crate) fn finish(tmp: TempPath, path: &Path) -> Result<()> {
    airloc_data::atomic::persist(tmp, path)
        .map_err(|(p, e)| InferError::Input(format!("{}: {e}", p.display())))
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Line `i`'s colour: Okabe and Ito's colour-blind-safe palette, its yellow left out (too
/// pale on white).
fn colour(i: usize) -> RGBAColor {
    const OKABE_ITO: [(u8, u8, u8); 7] = [
        (0, 114, 178),
        (213, 94, 0),
        (0, 158, 115),
        (204, 121, 167),
        (230, 159, 0),
        (86, 180, 233),
        (0, 0, 0),
    ];
    let (r, g, b) = OKABE_ITO[i % OKABE_ITO.len()];
    RGBColor(r, g, b).to_rgba()
}

/// Line `i`'s marker, one of four shapes (circle, triangle, cross, diamond), as a path of
/// pixel offsets around its point.
fn glyph(i: usize) -> Vec<(i32, i32)> {
    match i % 4 {
        0 => vec![
            (4, 0),
            (3, 3),
            (0, 4),
            (-3, 3),
            (-4, 0),
            (-3, -3),
            (0, -4),
            (3, -3),
            (4, 0),
        ],
        1 => vec![(0, -5), (5, 4), (-5, 4), (0, -5)],
        2 => vec![(-4, -4), (4, 4), (0, 0), (-4, 4), (4, -4)],
        _ => vec![(0, -5), (5, 0), (0, 5), (-5, 0), (0, -5)],
    }
}

/// One labelled line in style `i`: solid, dashed or dotted by `i % 3`, a marker on every
/// `every`-th point.
fn line<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    points: &[(f64, f64)],
    i: usize,
    label: String,
    every: usize,
) -> Drawn {
    let color = colour(i);
    let stroke = color.stroke_width(2);
    let pts = points.iter().copied();
    let series = match i % 3 {
        0 => chart.draw_series(LineSeries::new(pts, stroke)),
        1 => chart.draw_series(DashedLineSeries::new(pts, 10, 6, stroke)),
        _ => chart.draw_series(DashedLineSeries::new(pts, 3, 4, stroke)),
    }
    .map_err(text)?;
    series.label(label).legend(move |(x, y)| {
        let mark: Vec<(i32, i32)> = glyph(i).into_iter().map(|(a, b)| (a + 9, b)).collect();
        EmptyElement::at((x, y))
            + PathElement::new(vec![(-2, 0), (20, 0)], color.stroke_width(2))
            + PathElement::new(mark, color.stroke_width(2))
    });
    let every = every.max(1);
    chart
        .draw_series(
            points
                .iter()
                .enumerate()
                .filter(|(n, _)| n % every == i % every)
                .map(|(_, &p)| {
                    EmptyElement::at(p) + PathElement::new(glyph(i), color.stroke_width(2))
                }),
        )
        .map_err(text)?;
    Ok(())
}

/// Where a legend covers the fewest of `lines`' points (vertices and segment midpoints): the
/// six places at the plot's edges, in a box of `share` of its width and height.
fn emptiest(
    lines: &[Vec<(f64, f64)>],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    share: (f64, f64),
) -> SeriesLabelPosition {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for l in lines {
        pts.extend(l);
        pts.extend(
            l.windows(2)
                .map(|w| ((w[0].0 + w[1].0) / 2.0, (w[0].1 + w[1].1) / 2.0)),
        );
    }
    let (w, h) = ((x1 - x0) * share.0, (y1 - y0) * share.1);
    let ym = (y0 + y1 - h) / 2.0;
    let places = [
        (SeriesLabelPosition::LowerRight, x1 - w, y0),
        (SeriesLabelPosition::UpperRight, x1 - w, y1 - h),
        (SeriesLabelPosition::LowerLeft, x0, y0),
        (SeriesLabelPosition::UpperLeft, x0, y1 - h),
        (SeriesLabelPosition::MiddleRight, x1 - w, ym),
        (SeriesLabelPosition::MiddleLeft, x0, ym),
    ];
    let covered = |bx: f64, by: f64| {
        pts.iter()
            .filter(|&&(x, y)| x >= bx && x <= bx + w && y >= by && y <= by + h)
            .count()
    };
    let mut best = (SeriesLabelPosition::LowerRight, usize::MAX);
    for (at, bx, by) in places {
        let n = covered(bx, by);
        if n < best.1 {
            best = (at, n);
        }
    }
    best.0
}

fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    at: SeriesLabelPosition,
) -> Drawn {
    chart
        .configure_series_labels()
        .position(at)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(text)
}

/// "on test00, test01 (scope all, 1120 queries)": what a plot of `report` shows.
fn scope_of(report: &Report) -> String {
    let queries = report.results.first().map(|r| r.queries).unwrap_or(0);
    let mut scenes = report.scenes.join(", ");
    if scenes.len() > 60 {
        scenes = format!("{} buildings", report.scenes.len());
    }
    format!(
        "{scenes} (scope {}, {queries} queries)",
        report.scope.name()
    )
}

/// The `airloc` row nearest the paper's ensemble, or a method's one row.
fn row_of<'a>(report: &'a Report, k: usize, method: &str) -> Option<&'a ResultRow> {
    let main = report.main_ensemble();
    report
        .results
        .iter()
        .filter(|r| r.k == k && r.method == method)
        .min_by(|a, b| {
            let d = |r: &ResultRow| {
                let e = r.ensemble.unwrap_or(main);
                (e.t_diff - main.t_diff).abs() + (e.w - main.w).abs() / 100.0
            };
            d(a).total_cmp(&d(b))
        })
}

fn ks_of(report: &Report) -> Vec<usize> {
    let mut ks: Vec<usize> = report.results.iter().map(|r| r.k).collect();
    ks.sort();
    ks.dedup();
    ks
}

fn methods_of(report: &Report) -> Vec<&str> {
    let mut methods: Vec<&str> = Vec::new();
    for r in &report.results {
        if !methods.contains(&r.method.as_str()) {
            methods.push(&r.method);
        }
    }
    methods
}

/// Every plot the report holds data for, `path` naming the PR plot (`results/x_pr.png`):
/// beside it `x_accuracy_k.png` (more than one K), `x_t_diff.png` and `x_w.png` (sweeps),
/// `x_confusion.png` (when the report kept its predictions), the name's `pr` replaced; each
/// with its SVG. Returns the PNG paths written.
pub fn all(report: &Report, path: &Path) -> Result<Vec<PathBuf>> {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let base = stem.strip_suffix("pr").unwrap_or(&stem).to_string();
    let beside = |what: &str| {
        let sep = if base.is_empty() || base.ends_with(['_', '-']) {
            ""
        } else {
            "_"
        };
        path.with_file_name(format!("{base}{sep}{what}.png"))
    };
    pr_curves(report, path)?;
    let mut written = vec![path.to_path_buf()];
    if ks_of(report).len() > 1 {
        let p = beside("accuracy_k");
        accuracy_over_k(report, &p)?;
        written.push(p);
    }
    for (over_t_diff, what) in [(true, "t_diff"), (false, "w")] {
        if report.sweep(over_t_diff).len() > 1 {
            let p = beside(what);
            sweep(report, over_t_diff, &p)?;
            written.push(p);
        }
    }
    if report.results.iter().any(|r| r.verdicts.is_some()) {
        for (what, draw) in [
            (
                "reliability",
                reliability as fn(&Report, &Path) -> Result<()>,
            ),
            ("risk_coverage", risk_coverage),
        ] {
            let p = beside(what);
            draw(report, &p)?;
            written.push(p);
        }
    }
    if !report.predictions.is_empty() {
        let p = beside("confusion");
        confusion(report, &p)?;
        written.push(p);
    }
    Ok(written)
}

/// Each method's verdict figures at each K (airloc at the main ensemble), in table order.
fn verdict_rows(report: &Report) -> Vec<(usize, Vec<(String, &crate::Verdicts)>)> {
    ks_of(report)
        .into_iter()
        .map(|k| {
            let rows = methods_of(report)
                .into_iter()
                .filter_map(|m| Some((m.to_string(), row_of(report, k, m)?.verdicts.as_ref()?)))
                .collect();
            (k, rows)
        })
        .filter(|(_, rows): &(usize, Vec<_>)| !rows.is_empty())
        .collect()
}

/// One panel per K of the verdicts' figures: `first` (a reference line) and then each method's
/// series from `series`, drawn against `x_label` and `y_label`.
fn verdict_panels(
    report: &Report,
    path: &Path,
    (what, x_label, y_label): (&str, &str, &str),
    first: Option<(&str, Vec<(f64, f64)>)>,
    series: &dyn Fn(&str, &crate::Verdicts) -> (String, Vec<(f64, f64)>),
) -> Result<()> {
    let rows = verdict_rows(report);
    let titles: Vec<String> = rows
        .iter()
        .map(|(k, _)| format!("{what}, K = {k}"))
        .collect();
    let panels: Vec<Panel<'_>> = rows
        .iter()
        .zip(&titles)
        .map(|((_, methods), title)| {
            let lines = first
                .iter()
                .map(|(name, pts)| (name.to_string(), pts.clone()));
            let lines = lines
                .chain(methods.iter().map(|(m, v)| series(m, v)))
                .collect();
            Panel {
                title,
                y_label,
                series: lines,
            }
        })
        .collect();
    line_panels(&panels, x_label, None, path)
}

/// The reliability diagram: per K, each method's accuracy (%) against its confidence (%) over
/// the bins that hold answers, beside the diagonal a calibrated confidence follows.
pub fn reliability(report: &Report, path: &Path) -> Result<()> {
    let labels = ("Reliability", "confidence (%)", "right answers (%)");
    let diagonal = ("calibrated", vec![(0.0, 0.0), (100.0, 100.0)]);
    verdict_panels(report, path, labels, Some(diagonal), &|m, v| {
        let pts = v
            .reliability
            .iter()
            .filter(|b| b.answers > 0.0)
            .map(|b| (100.0 * b.mean_confidence, 100.0 * b.accuracy))
            .collect();
        (format!("{m} (ECE {:.3})", v.ece), pts)
    })
}

/// Risk against coverage: per K, the share of wrong answers (%) among those accepted, most
/// confident first, against the share accepted (%).
pub fn risk_coverage(report: &Report, path: &Path) -> Result<()> {
    let labels = (
        "Risk-coverage",
        "answers accepted (%)",
        "wrong answers accepted (%)",
    );
    verdict_panels(report, path, labels, None, &|m, v| {
        let pts = v
            .risk_coverage
            .iter()
            .map(|p| (100.0 * p[0], 100.0 * p[1]))
            .collect();
        (m.to_string(), pts)
    })
}

/// Precision over recall, one panel per K and one curve per method (for `airloc`, the
/// setting closest to the main ensemble).
pub(crate) fn pr_curves(report: &Report, path: &Path) -> Result<()> {
    let ks = ks_of(report);
    if ks.is_empty() {
        return Err(InferError::Input(
            "nothing to plot: the report is empty".into(),
        ));
    }
    let title = format!("Precision-recall on {}", scope_of(report));
    let size = (480 * ks.len() as u32, 560);
    fn draw<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        report: &Report,
        ks: &[usize],
        title: &str,
    ) -> Drawn {
        root.fill(&WHITE).map_err(text)?;
        let root = root.titled(title, ("sans-serif", 20)).map_err(text)?;
        for (panel, &k) in root.split_evenly((1, ks.len())).iter().zip(ks) {
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("K = {k}"), ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
                .map_err(text)?;
            chart
                .configure_mesh()
                .x_desc("recall")
                .y_desc("precision")
                .draw()
                .map_err(text)?;
            let mut drawn = Vec::new();
            for (i, m) in methods_of(report).iter().enumerate() {
                let Some(row) = row_of(report, k, m) else {
                    continue;
                };
                let pts: Vec<(f64, f64)> = row.curve.points.iter().map(|p| (p[1], p[0])).collect();
                line(
                    &mut chart,
                    &pts,
                    i,
                    format!("{m} (AUC {:.3})", row.pr_auc),
                    20,
                )?;
                drawn.push(pts);
            }
            // Where the fewest curves run: the weak ones hug the lower edge, the strong the top.
            let share = (0.6, (0.06 * drawn.len() as f64 + 0.03).min(0.7));
            let at = emptiest(&drawn, (0.0, 1.0), (0.0, 1.02), share);
            legend(&mut chart, at)?;
        }
        root.present().map_err(text)
    }
    render(
        path,
        size,
        |r| draw(r, report, &ks, &title),
        |r| draw(r, report, &ks, &title),
    )
}

/// Accuracy (%) against K, one line per method (airloc at the main ensemble): Table I drawn.
pub(crate) fn accuracy_over_k(report: &Report, path: &Path) -> Result<()> {
    let ks = ks_of(report);
    let title = format!("Accuracy against K on {}", scope_of(report));
    fn draw<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        report: &Report,
        ks: &[usize],
        title: &str,
    ) -> Drawn {
        root.fill(&WHITE).map_err(text)?;
        let x1 = *ks.last().unwrap_or(&1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.5f64..x1 + 0.5, 0f64..100f64)
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc("K (database images per room)")
            .y_desc("accuracy (%)")
            .x_labels(ks.len().max(2) * 2)
            .x_label_formatter(&|x| {
                if (x - x.round()).abs() < 1e-9 {
                    format!("{x:.0}")
                } else {
                    String::new()
                }
            })
            .draw()
            .map_err(text)?;
        let methods = methods_of(report);
        let mut drawn = Vec::new();
        for (i, m) in methods.iter().enumerate() {
            let pts: Vec<(f64, f64)> = ks
                .iter()
                .filter_map(|&k| row_of(report, k, m).map(|r| (k as f64, 100.0 * r.accuracy)))
                .collect();
            line(&mut chart, &pts, i, m.to_string(), 1)?;
            drawn.push(pts);
        }
        // About 20 px a method, in a 420 px high, 640 px wide plot.
        let share = (0.3, (20.0 * methods.len() as f64 + 16.0) / 420.0);
        let at = emptiest(&drawn, (0.5, x1 + 0.5), (0.0, 100.0), share);
        legend(&mut chart, at)?;
        root.present().map_err(text)
    }
    render(
        path,
        (720, 520),
        |r| draw(r, report, &ks, &title),
        |r| draw(r, report, &ks, &title),
    )
}

/// airloc's accuracy (%) over the T_diff sweep (Table V, at the main w) or the w sweep
/// (Table VI, at the main T_diff), one line per K.
pub fn sweep(report: &Report, over_t_diff: bool, path: &Path) -> Result<()> {
    let mut settings = report.sweep(over_t_diff);
    settings.sort_by(|a, b| {
        if over_t_diff {
            a.t_diff.total_cmp(&b.t_diff)
        } else {
            a.w.total_cmp(&b.w)
        }
    });
    let (name, other) = if over_t_diff {
        ("T_diff", "w")
    } else {
        ("w", "T_diff")
    };
    let main = report.main_ensemble();
    let fixed = if over_t_diff { main.w } else { main.t_diff };
    let title = format!(
        "airloc against {name} ({other} {fixed}) on {}",
        scope_of(report)
    );
    let ks = ks_of(report);
    fn draw<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        report: &Report,
        settings: &[Ensemble],
        over_t_diff: bool,
        ks: &[usize],
        title: &str,
        name: &str,
    ) -> Drawn {
        root.fill(&WHITE).map_err(text)?;
        let x = |e: &Ensemble| {
            if over_t_diff {
                e.t_diff as f64
            } else {
                e.w as f64
            }
        };
        let (x0, x1) = settings
            .iter()
            .map(x)
            .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        let pad = ((x1 - x0) * 0.05).max(1e-3);
        let lines: Vec<(usize, Vec<(f64, f64)>)> = ks
            .iter()
            .map(|&k| {
                let pts = settings
                    .iter()
                    .filter_map(|e| {
                        report
                            .row(crate::Method::Airloc, k, Some(*e))
                            .map(|r| (x(e), 100.0 * r.accuracy))
                    })
                    .collect();
                (k, pts)
            })
            .collect();
        let ys = lines.iter().flat_map(|(_, p)| p.iter().map(|q| q.1));
        let (y0, y1) = ys.fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        let (y0, y1) = if y0 > y1 {
            (0.0, 100.0)
        } else {
            ((y0 - 2.0).max(0.0), (y1 + 2.0).min(100.0))
        };
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), y0..y1)
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc(name)
            .y_desc("airloc accuracy (%)")
            .draw()
            .map_err(text)?;
        for (i, (k, pts)) in lines.iter().enumerate() {
            line(&mut chart, pts, i, format!("K = {k}"), 1)?;
        }
        let drawn: Vec<Vec<(f64, f64)>> = lines.iter().map(|(_, p)| p.clone()).collect();
        let share = (0.25, (20.0 * lines.len() as f64 + 16.0) / 420.0);
        let at = emptiest(&drawn, (x0 - pad, x1 + pad), (y0, y1), share);
        legend(&mut chart, at)?;
        root.present().map_err(text)
    }
    render(
        path,
        (720, 520),
        |r| draw(r, report, &settings, over_t_diff, &ks, &title, name),
        |r| draw(r, report, &settings, over_t_diff, &ks, &title, name),
    )
}

/// One building's confusion: its rooms (truth, rows) against the rooms answered (columns: its
/// own rooms, then one column for every room of another building).
struct Confusion {
    building: String,
    rooms: Vec<String>,
    /// `rooms.len()` rows of `rooms.len() + 1` counts.
    counts: Vec<Vec<usize>>,
}

/// The building of a room key `<dataset>_<scene>_<room>` (scene names hold no `_`).
fn building_of(key: &str) -> &str {
    key.split('_').nth(1).unwrap_or(key)
}

fn confusions(report: &Report, method: &str, k: usize) -> Vec<Confusion> {
    let rows: Vec<_> = report
        .predictions
        .iter()
        .filter(|p| p.method == method && p.k == k)
        .collect();
    let mut out: Vec<Confusion> = Vec::new();
    for p in &rows {
        let b = building_of(&p.truth);
        if !out.iter().any(|c| c.building == b) {
            let mut rooms: Vec<String> = rows
                .iter()
                .filter(|q| building_of(&q.truth) == b)
                .map(|q| q.truth.clone())
                .collect();
            rooms.sort();
            rooms.dedup();
            let n = rooms.len();
            out.push(Confusion {
                building: b.to_string(),
                rooms,
                counts: vec![vec![0; n + 1]; n],
            });
        }
        let c = out
            .iter_mut()
            .find(|c| c.building == b)
            .expect("added above");
        let (Some(t), Some(answer)) =
            (c.rooms.iter().position(|r| *r == p.truth), p.ranked.first())
        else {
            continue;
        };
        let a = c
            .rooms
            .iter()
            .position(|r| *r == answer.room)
            .unwrap_or(c.rooms.len());
        c.counts[t][a] += 1;
    }
    out
}

/// The confusion matrix of each building for airloc (else the first method) at the smallest
/// K: rows the query's room, columns the room answered, the last column another building's
/// room; each cell shaded by its share of its row and labelled with its count.
pub(crate) fn confusion(report: &Report, path: &Path) -> Result<()> {
    let method = if report.predictions.iter().any(|p| p.method == "airloc") {
        "airloc".to_string()
    } else {
        report
            .predictions
            .first()
            .map(|p| p.method.clone())
            .unwrap_or_default()
    };
    let k = report.predictions.iter().map(|p| p.k).min().unwrap_or(1);
    let mats = confusions(report, &method, k);
    if mats.is_empty() {
        return Err(InferError::Input("nothing to plot: no predictions".into()));
    }
    let title = format!("Confusion of {method} at K = {k} on {}", scope_of(report));
    let cols = mats.len().min(4);
    let rows = mats.len().div_ceil(cols);
    // Wide enough for the title at 20 px (about 10 px a character).
    let size = (
        (460 * cols as u32).max(10 * title.len() as u32 + 40),
        460 * rows as u32 + 40,
    );
    fn draw<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        mats: &[Confusion],
        grid: (usize, usize),
        title: &str,
    ) -> Drawn {
        root.fill(&WHITE).map_err(text)?;
        let root = root.titled(title, ("sans-serif", 20)).map_err(text)?;
        for (panel, m) in root.split_evenly(grid).iter().zip(mats) {
            let n = m.rooms.len();
            let short: Vec<String> = m
                .rooms
                .iter()
                .map(|r| r.rsplit('_').next().unwrap_or(r).to_string())
                .collect();
            let mut chart = ChartBuilder::on(panel)
                .caption(&m.building, ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(125)
                .y_label_area_size(90)
                .build_cartesian_2d(0f64..(n + 1) as f64, 0f64..n as f64)
                .map_err(text)?;
            let col_name = |x: &f64| -> String {
                let x = *x;
                let i = x.floor() as usize;
                if (x - x.floor() - 0.5).abs() > 1e-6 {
                    String::new()
                } else {
                    let name = short.get(i).map_or("other building", String::as_str);
                    // plotters centres a turned label on its tick: as many spaces before it
                    // (about half a letter each) put all of it below the axis.
                    format!("{}{name}", " ".repeat(2 * name.len() + 1))
                }
            };
            let row_name = |y: &f64| -> String {
                let y = *y;
                let i = y.floor() as usize;
                if (y - y.floor() - 0.5).abs() > 1e-6 || i >= n {
                    String::new()
                } else {
                    short[n - 1 - i].clone()
                }
            };
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc("answered (other building: any room of another building)")
                .y_desc("query's room")
                .x_labels(2 * (n + 1) + 1)
                .y_labels(2 * n + 1)
                .x_label_formatter(&col_name)
                // Upright, the names of neighbouring columns run into each other.
                .x_label_style(
                    TextStyle::from(("sans-serif", 13).into_font())
                        .transform(FontTransform::Rotate90),
                )
                .axis_desc_style(("sans-serif", 13))
                .y_label_formatter(&row_name)
                .draw()
                .map_err(text)?;
            for (t, counts) in m.counts.iter().enumerate() {
                let total = counts.iter().sum::<usize>().max(1) as f64;
                let y = (n - 1 - t) as f64;
                for (a, &c) in counts.iter().enumerate() {
                    let share = c as f64 / total;
                    let shade = RGBColor(
                        (255.0 * (1.0 - 0.8 * share)) as u8,
                        (255.0 * (1.0 - 0.55 * share)) as u8,
                        255,
                    );
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(a as f64, y), (a as f64 + 1.0, y + 1.0)],
                            shade.filled(),
                        )))
                        .map_err(text)?;
                    if c > 0 {
                        let centred = TextStyle::from(("sans-serif", 14).into_font())
                            .pos(Pos::new(HPos::Center, VPos::Center));
                        chart
                            .draw_series(std::iter::once(Text::new(
                                c.to_string(),
                                (a as f64 + 0.5, y + 0.5),
                                centred,
                            )))
                            .map_err(text)?;
                    }
                }
            }
        }
        root.present().map_err(text)
    }
    render(
        path,
        size,
        |r| draw(r, &mats, (rows, cols), &title),
        |r| draw(r, &mats, (rows, cols), &title),
    )
}

/// One panel of line series sharing an x axis.
pub struct Panel<'a> {
    /// Its title.
    pub title: &'a str,
    /// The y axis' label.
    pub y_label: &'a str,
    /// Named series of `(x, y)` points.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels side by side over a common x axis (e.g. loss and accuracy per epoch). `mark` draws a
/// labelled vertical line at an x (the best epoch); an axis whose points all lie on integers
/// (epochs) gets integer ticks only.
pub fn line_panels(
    panels: &[Panel<'_>],
    x_label: &str,
    mark: Option<(f64, &str)>,
    path: &Path,
) -> Result<()> {
    if panels.is_empty() {
        return Err(InferError::Input("nothing to plot".into()));
    }
    fn draw<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        panels: &[Panel<'_>],
        x_label: &str,
        mark: Option<(f64, &str)>,
    ) -> Drawn {
        root.fill(&WHITE).map_err(text)?;
        for (area, panel) in root.split_evenly((1, panels.len())).iter().zip(panels) {
            let pts = || panel.series.iter().flat_map(|s| s.1.iter());
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for &(x, y) in pts() {
                if x.is_finite() && y.is_finite() {
                    (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
                }
            }
            if x0 > x1 {
                (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
            }
            let integers = pts().all(|&(x, _)| (x - x.round()).abs() < 1e-9);
            let pad = ((y1 - y0) * 0.08).max(1e-3);
            let x_hi = x1.max(x0 + 1.0);
            // Epochs: a little room either side, so a mark on the first or last one shows.
            let x_pad = if integers { 0.25 } else { 0.0 };
            let mut chart = ChartBuilder::on(area)
                .caption(panel.title, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(56)
                .build_cartesian_2d((x0 - x_pad)..(x_hi + x_pad), (y0 - pad)..(y1 + pad))
                .map_err(text)?;
            let span = (x_hi - x0).round() as usize;
            let mut mesh = chart.configure_mesh();
            mesh.x_desc(x_label).y_desc(panel.y_label);
            let ticks = |x: &f64| {
                let on = (x - x.round()).abs() < 1e-9 && *x >= x0 - 1e-9 && *x <= x1 + 1e-9;
                if on { format!("{x:.0}") } else { String::new() }
            };
            if integers {
                mesh.x_labels(span.clamp(1, 10) + 1)
                    .x_label_formatter(&ticks);
            }
            mesh.draw().map_err(text)?;
            if let Some((x, label)) = mark {
                let (lo, hi) = (y0 - pad, y1 + pad);
                chart
                    .draw_series(DashedLineSeries::new(
                        [(x, lo), (x, hi)],
                        6,
                        4,
                        BLACK.mix(0.7).stroke_width(2),
                    ))
                    .map_err(text)?
                    .label(label.to_string())
                    .legend(|(x, y)| {
                        PathElement::new(
                            vec![(x - 2, y), (x + 20, y)],
                            BLACK.mix(0.7).stroke_width(2),
                        )
                    });
            }
            for (i, (name, points)) in panel.series.iter().enumerate() {
                line(&mut chart, points, i, name.clone(), 1)?;
            }
            // The legend where it covers the fewest points: a box per line, 7 % of the height.
            let lines: Vec<Vec<(f64, f64)>> = panel.series.iter().map(|s| s.1.clone()).collect();
            let rows = panel.series.len() + mark.is_some() as usize;
            let share = (0.45, (0.07 * rows as f64).min(0.7));
            let at = emptiest(
                &lines,
                (x0 - x_pad, x_hi + x_pad),
                (y0 - pad, y1 + pad),
                share,
            );
            legend(&mut chart, at)?;
        }
        root.present().map_err(text)
    }
    render(
        path,
        (520 * panels.len() as u32, 420),
        |r| draw(r, panels, x_label, mark),
        |r| draw(r, panels, x_label, mark),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_legend_goes_where_the_fewest_points_are() {
        let range = ((0.0, 10.0), (0.0, 100.0));
        let at = |lines: &[Vec<(f64, f64)>]| emptiest(lines, range.0, range.1, (0.3, 0.3));
        let flat = |y: f64| (0..=10).map(|x| (x as f64, y)).collect::<Vec<_>>();
        // Lines high and low leave the middle; lines low leave the top.
        assert!(matches!(
            at(&[flat(95.0), flat(5.0)]),
            SeriesLabelPosition::MiddleRight
        ));
        assert!(matches!(
            at(&[flat(5.0), flat(20.0)]),
            SeriesLabelPosition::UpperRight
        ));
        // A line rising to the upper right leaves the lower right.
        let rising: Vec<(f64, f64)> = (0..=10).map(|x| (x as f64, 10.0 * x as f64)).collect();
        assert!(matches!(at(&[rising]), SeriesLabelPosition::LowerRight));
    }
}
