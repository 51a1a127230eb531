//! Plots (PNG, SVG and PDF) with plotters. Text is drawn with the DejaVu Sans font compiled into the
//! binary, so PNG labels render on a machine without any system fonts.
use std::path::Path;
use std::sync::Once;

use plotters::coord::cartesian::Cartesian2d;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use plotters::style::text_anchor::{HPos, Pos, VPos};

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn fonts() {
    REGISTER.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
            .map_err(|_| ())
            .expect("embedded DejaVu Sans is a valid font");
    });
}

pub(crate) type PlotResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;

const SIZE: (u32, u32) = (900, 560);

/// Okabe and Ito's colour-blind-safe palette (blue, orange, bluish green, vermillion, reddish
/// purple, sky blue, yellow, black), then Paul Tol's muted colours for series beyond eight.
fn palette(i: usize) -> RGBColor {
    let c = [
        RGBColor(0, 114, 178),
        RGBColor(230, 159, 0),
        RGBColor(0, 158, 115),
        RGBColor(213, 94, 0),
        RGBColor(204, 121, 167),
        RGBColor(86, 180, 233),
        RGBColor(240, 228, 66),
        RGBColor(0, 0, 0),
        RGBColor(51, 34, 136),
        RGBColor(136, 204, 238),
        RGBColor(68, 170, 153),
        RGBColor(17, 119, 51),
        RGBColor(153, 153, 51),
        RGBColor(221, 204, 119),
        RGBColor(204, 102, 119),
        RGBColor(136, 34, 85),
    ];
    c[i % c.len()]
}

/// The symmetric-log transform: linear in [−1, 1], sign(y)·(1 + log10 |y|) beyond, so that
/// values spanning orders of magnitude, of either sign, share one axis and every whole number
/// on it is 0, ±1 or a power of ten.
fn symlog(y: f64) -> f64 {
    if y.abs() <= 1.0 {
        y
    } else {
        y.signum() * (1.0 + y.abs().log10())
    }
}

fn symlog_inverse(t: f64) -> f64 {
    if t.abs() <= 1.0 {
        t
    } else {
        t.signum() * 10f64.powf(t.abs() - 1.0)
    }
}

fn bounds(series: &[(String, Vec<(f64, f64)>)]) -> ((f64, f64), (f64, f64)) {
    let pts = series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let (x0, x1) = if x1 - x0 < 1e-12 * x0.abs().max(1.0) {
        // One x value: a symmetric range around it.
        let d = widen(x0, x1);
        (x0 - d, x1 + d)
    } else {
        (x0, x1)
    };
    let (y0, y1) = if y1 - y0 < 1e-9 * y0.abs().max(1.0) {
        let d = widen(y0, y1);
        (y0 - d, y1 + d)
    } else {
        let pad = (y1 - y0) * 0.05;
        (y0 - pad, y1 + pad)
    };
    ((x0, x1), (y0, y1))
}

/// Half-width of the range drawn around a single value: 10 % of it (1 around 0), so that the
/// ticks read distinct values.
fn widen(lo: f64, hi: f64) -> f64 {
    let m = lo.abs().max(hi.abs());
    if m > 0.0 { m * 0.1 } else { 1.0 }
}

/// Whether every finite x is a whole number (steps, epochs): ticks are then written without
/// decimals and only at whole numbers.
fn integer_x(series: &[(String, Vec<(f64, f64)>)]) -> bool {
    series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|p| p.0.is_finite())
        .all(|p| p.0.fract() == 0.0)
}

/// Decimals that tell ticks over a range of width `span` apart (about ten ticks).
fn tick_decimals(span: f64) -> usize {
    if !(span.is_finite() && span > 0.0) {
        return 1;
    }
    (-(span / 8.0).log10()).ceil().clamp(0.0, 12.0) as usize
}

/// A tick value with `decimals` decimals, trailing zeros dropped ("1500", not "1500.0").
fn tick(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" { "0".into() } else { s }
}

/// Legend entries below the plot (never over the data): a swatch (a line, or a dot for
/// marker-only series) and the name, wrapped into rows. Returns the area left for the chart.
fn legend_below<DB: DrawingBackend>(
    root: &Area<DB>,
    entries: &[(String, RGBColor, Swatch)],
) -> Result<Area<DB>, String>
where
    DB::ErrorType: 'static,
{
    if entries.is_empty() {
        return Ok(root.clone());
    }
    let (w, h) = root.dim_in_pixel();
    let (w, h) = (w as i32, h as i32);
    let width = |name: &str| name.chars().count() as i32 * 8 + 44;
    // Lay the entries out in rows.
    let (mut rows, mut x) = (vec![Vec::new()], 0);
    for (i, e) in entries.iter().enumerate() {
        let ew = width(&e.0);
        if x > 0 && x + ew > w - 40 {
            rows.push(Vec::new());
            x = 0;
        }
        rows.last_mut().expect("a row").push((i, x));
        x += ew;
    }
    let row_h = 22;
    let strip = rows.len() as i32 * row_h + 12;
    let (top, bottom) = root.split_vertically(h - strip);
    let font = ("sans-serif", 14).into_font().color(&BLACK);
    for (r, row) in rows.iter().enumerate() {
        let used = row
            .last()
            .map(|&(i, x)| x + width(&entries[i].0))
            .unwrap_or(0);
        let x0 = ((w - used) / 2).max(4);
        let y = 6 + r as i32 * row_h + row_h / 2;
        for &(i, x) in row {
            let (name, color, swatch) = &entries[i];
            let x = x0 + x;
            match swatch {
                Swatch::Dot => bottom
                    .draw(&Circle::new((x + 10, y), 5, color.filled()))
                    .map_err(|e| e.to_string())?,
                Swatch::Line => bottom
                    .draw(&PathElement::new(
                        vec![(x, y), (x + 22, y)],
                        color.stroke_width(3),
                    ))
                    .map_err(|e| e.to_string())?,
                Swatch::Dashed => bottom
                    .draw(&plotters::element::DashedPathElement::new(
                        vec![(x, y), (x + 22, y)],
                        5,
                        3,
                        color.stroke_width(3),
                    ))
                    .map_err(|e| e.to_string())?,
            }
            bottom
                .draw(&Text::new(
                    name.clone(),
                    (x + 28, y),
                    font.clone().pos(Pos::new(HPos::Left, VPos::Center)),
                ))
                .map_err(|e| e.to_string())?;
        }
    }
    Ok(top)
}

/// How a legend entry is drawn: a marker, a line or a dashed line.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Swatch {
    Dot,
    Line,
    Dashed,
}

type Area<DB> = DrawingArea<DB, plotters::coord::Shift>;

/// A figure that can draw itself on any plotters backend, so PNG and SVG come from one code path.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static;
}

/// Writes `fig` as `stem.png`, `stem.svg` and `stem.pdf`.
fn png_and_svg(stem: &Path, fig: &impl Figure) -> PlotResult {
    figure_files(stem, SIZE, fig)
}

/// Writes `fig` at `size` pixels as `stem.png`, `stem.svg` and `stem.pdf` (vector, for a paper).
fn figure_files(stem: &Path, size: (u32, u32), fig: &impl Figure) -> PlotResult {
    fonts();
    on(
        BitMapBackend::new(&stem.with_extension("png"), size).into_drawing_area(),
        fig,
    )?;
    on(
        SVGBackend::new(&stem.with_extension("svg"), size).into_drawing_area(),
        fig,
    )?;
    on(
        super::pdf::PdfBackend::new(&stem.with_extension("pdf"), size, FONT)?.into_drawing_area(),
        fig,
    )
}

fn on<DB: DrawingBackend>(root: Area<DB>, fig: &impl Figure) -> PlotResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    fig.draw(&root)?;
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

/// Lines over a numeric x axis, one per series, written as `stem.png` and `stem.svg`.
pub fn lines(
    stem: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> PlotResult {
    png_and_svg(stem, &Lines::over(title, x_label, y_label, series))
}

/// One marker per series and category (x = 0, 1, … labelled with `categories`; the series
/// side by side within a category), no line across them (the categories are not ordered);
/// written as `stem.png` and `stem.svg`.
pub(crate) fn category_points(
    stem: &Path,
    title: &str,
    categories: &[String],
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> PlotResult {
    png_and_svg(
        stem,
        &Lines {
            categories: Some(categories),
            ..Lines::over(title, "evaluation set", y_label, series)
        },
    )
}

/// [`category_points`] on a symmetric-log y axis (ticks in the data's own values), for values
/// that span orders of magnitude: one far-off set no longer flattens every other onto a line.
pub(crate) fn category_points_symlog(
    stem: &Path,
    title: &str,
    categories: &[String],
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> PlotResult {
    let t: Vec<(String, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(n, pts)| {
            (
                n.clone(),
                pts.iter().map(|&(x, y)| (x, symlog(y))).collect(),
            )
        })
        .collect();
    png_and_svg(
        stem,
        &Lines {
            categories: Some(categories),
            y_symlog: true,
            ..Lines::over(title, "evaluation set", y_label, &t)
        },
    )
}

struct Lines<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    series: &'a [(String, Vec<(f64, f64)>)],
    categories: Option<&'a [String]>,
    /// The series' y values are [`symlog`]-transformed; ticks show the values themselves.
    y_symlog: bool,
}

impl<'a> Lines<'a> {
    /// Lines over a numeric x axis.
    fn over(
        title: &'a str,
        x_label: &'a str,
        y_label: &'a str,
        series: &'a [(String, Vec<(f64, f64)>)],
    ) -> Lines<'a> {
        Lines {
            title,
            x_label,
            y_label,
            series,
            categories: None,
            y_symlog: false,
        }
    }
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A chart with its caption over `x` × `y`, with room for the axis labels (`x_area`, `y_area`
/// pixels) and for the last x tick label, centred on the right edge.
fn captioned<'a, DB: DrawingBackend>(
    root: &'a Area<DB>,
    title: &str,
    (x_area, y_area): (u32, u32),
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, DB>, String>
where
    DB::ErrorType: 'static,
{
    ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .margin_right(36)
        .x_label_area_size(x_area)
        .y_label_area_size(y_area)
        .build_cartesian_2d(x, y)
        .map_err(|e| e.to_string())
}

impl Figure for Lines<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let named = self.series.len() > 1 || self.series.first().is_some_and(|s| !s.0.is_empty());
        let swatch = if self.categories.is_some() {
            Swatch::Dot
        } else {
            Swatch::Line
        };
        let entries: Vec<(String, RGBColor, Swatch)> = if named {
            self.series
                .iter()
                .enumerate()
                .map(|(i, s)| (s.0.clone(), palette(i), swatch))
                .collect()
        } else {
            Vec::new()
        };
        let root = &legend_below(root, &entries)?;
        let ((x0, x1), (y0, y1)) = bounds(self.series);
        let (x0, x1) = match self.categories {
            Some(c) => (-0.5, c.len().max(1) as f64 - 0.5),
            None => (x0, x1),
        };
        // Room for tick labels and, apart from them, the axis name.
        let areas = (if self.categories.is_some() { 70 } else { 50 }, 95);
        let mut chart = captioned(root, self.title, areas, x0..x1, y0..y1)?;
        self.mesh(&mut chart, x1 - x0, y1 - y0)?;
        self.curves(&mut chart)
    }
}

impl Lines<'_> {
    /// Axes and grid; x ticks at the categories, at whole numbers or at real values.
    fn mesh<DB: DrawingBackend>(
        &self,
        chart: &mut Chart<'_, DB>,
        x_span: f64,
        y_span: f64,
    ) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let categories = self.categories;
        let cats: Vec<String> = categories.map(|c| c.to_vec()).unwrap_or_default();
        let whole = integer_x(self.series);
        let (xd, yd) = (tick_decimals(x_span), tick_decimals(y_span));
        let y_fmt = |v: &f64| {
            if !self.y_symlog {
                return tick(*v, yd);
            }
            // Labels at the whole numbers of the axis only: 0, ±1, ±10, ±100, …
            if (v - v.round()).abs() > 1e-6 {
                return String::new();
            }
            let y = symlog_inverse(v.round());
            if y.abs() >= 1e4 {
                format!("{y:.0e}")
            } else {
                tick(y, 0)
            }
        };
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(self.x_label)
            .y_desc(self.y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .y_label_formatter(&y_fmt);
        let cat_fmt = |v: &f64| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < cats.len() {
                cats[i as usize].clone()
            } else {
                String::new()
            }
        };
        let int_fmt = |v: &f64| {
            if (v - v.round()).abs() < 1e-6 * v.abs().max(1.0) {
                format!("{:.0}", v.round())
            } else {
                String::new()
            }
        };
        let real_fmt = |v: &f64| tick(*v, xd);
        if categories.is_some() {
            // Ticks at the categories only; no vertical grid lines between them.
            mesh.x_labels(cats.len().max(1) * 2 + 1)
                .x_label_formatter(&cat_fmt)
                .disable_x_mesh();
        } else if whole {
            mesh.x_label_formatter(&int_fmt);
        } else {
            mesh.x_label_formatter(&real_fmt);
        }
        mesh.draw().map_err(|e| e.to_string())?;
        Ok(())
    }

    /// Each series: markers side by side per category, or a line (with markers when short).
    fn curves<DB: DrawingBackend>(&self, chart: &mut Chart<'_, DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let n = self.series.len();
        for (i, (name, pts)) in self.series.iter().enumerate() {
            let color = palette(i);
            let pts: Vec<(f64, f64)> = pts
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            if self.categories.is_some() {
                // Side by side within a category, so that equal values stay visible.
                let dx = if n > 1 {
                    (i as f64 - (n - 1) as f64 / 2.0) * (0.5 / n as f64)
                } else {
                    0.0
                };
                chart
                    .draw_series(
                        pts.iter()
                            .map(|&(x, y)| Circle::new((x + dx, y), 6, color.filled())),
                    )
                    .map_err(|e| e.to_string())?
                    .label(name.clone())
                    .legend(move |(x, y)| Circle::new((x + 9, y), 5, color.filled()));
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
            if pts.len() < 30 {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }
}

/// One curve of a [`panels`] figure: its mean at each x, with the spread (std over seeds)
/// drawn as a band; `n` (the seeds behind it) goes into its legend entry.
#[derive(Clone, Debug)]
pub(crate) struct Band {
    pub name: String,
    /// Palette index: one colour per value of the quantity that colours the figure.
    pub color: usize,
    pub dashed: bool,
    /// (x, mean, std)
    pub pts: Vec<(f64, f64, f64)>,
    pub n: usize,
}

/// One panel of a [`panels`] figure.
#[derive(Clone, Debug)]
pub(crate) struct Panel {
    pub title: String,
    pub bands: Vec<Band>,
}

/// Small multiples: a panel each (two columns), sharing their axis labels, each curve a mean
/// line with a ±std band, one legend below all; written as `stem.png` and `stem.svg`.
pub(crate) fn panels(
    stem: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    panels: &[Panel],
) -> PlotResult {
    let fig = Panels {
        title,
        x_label,
        y_label,
        panels,
    };
    let rows = panels.len().div_ceil(2).max(1) as u32;
    let size = (SIZE.0, 120 + 360 * rows);
    figure_files(stem, size, &fig)
}

struct Panels<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    panels: &'a [Panel],
}

impl Figure for Panels<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        // One legend entry per distinct (name, colour, style) across the panels.
        let mut entries: Vec<(String, RGBColor, Swatch)> = Vec::new();
        for b in self.panels.iter().flat_map(|p| &p.bands) {
            let e = (
                b.name.clone(),
                palette(b.color),
                if b.dashed {
                    Swatch::Dashed
                } else {
                    Swatch::Line
                },
            );
            if !entries.contains(&e) {
                entries.push(e);
            }
        }
        let root = legend_below(root, &entries)?;
        let root = root
            .titled(self.title, ("sans-serif", 22))
            .map_err(|e| e.to_string())?;
        let cols = self.panels.len().clamp(1, 2);
        let rows = self.panels.len().div_ceil(2).max(1);
        let areas = root.split_evenly((rows, cols));
        for (panel, area) in self.panels.iter().zip(areas.iter()) {
            let series: Vec<(String, Vec<(f64, f64)>)> = panel
                .bands
                .iter()
                .map(|b| {
                    let lo = b.pts.iter().map(|&(x, m, s)| (x, m - s));
                    let hi = b.pts.iter().map(|&(x, m, s)| (x, m + s));
                    (String::new(), lo.chain(hi).collect())
                })
                .collect();
            let ((x0, x1), (y0, y1)) = bounds(&series);
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 16))
                .margin(10)
                .margin_right(24)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| e.to_string())?;
            let (xd, yd) = (tick_decimals(x1 - x0), tick_decimals(y1 - y0));
            let (x_fmt, y_fmt) = (|v: &f64| tick(*v, xd), |v: &f64| tick(*v, yd));
            chart
                .configure_mesh()
                .x_desc(self.x_label)
                .y_desc(self.y_label)
                .label_style(("sans-serif", 12))
                .axis_desc_style(("sans-serif", 13))
                .x_labels(5)
                .x_label_formatter(&x_fmt)
                .y_label_formatter(&y_fmt)
                .draw()
                .map_err(|e| e.to_string())?;
            for b in &panel.bands {
                let color = palette(b.color);
                let pts: Vec<(f64, f64, f64)> = b
                    .pts
                    .iter()
                    .copied()
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .collect();
                if b.n > 1 {
                    let mut poly: Vec<(f64, f64)> =
                        pts.iter().map(|&(x, m, s)| (x, m + s.max(0.0))).collect();
                    poly.extend(pts.iter().rev().map(|&(x, m, s)| (x, m - s.max(0.0))));
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            poly,
                            color.mix(0.18).filled(),
                        )))
                        .map_err(|e| e.to_string())?;
                }
                let line: Vec<(f64, f64)> = pts.iter().map(|&(x, m, _)| (x, m)).collect();
                if b.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(line, 6, 4, color.stroke_width(2)))
                        .map_err(|e| e.to_string())?;
                } else {
                    chart
                        .draw_series(LineSeries::new(line, color.stroke_width(2)))
                        .map_err(|e| e.to_string())?;
                }
            }
        }
        Ok(())
    }
}

/// Scatter of points with a fitted line y = a·x + b over [0, 1], written as `stem.png` and
/// `stem.svg`.
pub(crate) fn scatter_fit(
    stem: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    pts: &[(f64, f64)],
    fit: (f64, f64),
) -> PlotResult {
    png_and_svg(
        stem,
        &ScatterFit {
            title,
            x_label,
            y_label,
            pts,
            fit,
        },
    )
}

struct ScatterFit<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    pts: &'a [(f64, f64)],
    fit: (f64, f64),
}

impl Figure for ScatterFit<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let (a, b) = self.fit;
        let root = &legend_below(
            root,
            &[(
                format!("fit: y = {a:.3}·x + {b:.3}"),
                palette(3),
                Swatch::Line,
            )],
        )?;
        let mut chart = captioned(root, self.title, (50, 80), -0.02f64..1.02, -0.02f64..1.02)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .draw()
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(
                self.pts
                    .iter()
                    .map(|&p| Circle::new(p, 2, palette(0).mix(0.4).filled())),
            )
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(LineSeries::new(
                vec![(0.0, b), (1.0, a + b)],
                palette(3).stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        Ok(())
    }
}

/// Viridis (matplotlib's perceptually uniform, colour-blind-safe sequential map) at t ∈ [0, 1],
/// interpolated between nine of its colours.
pub(crate) fn viridis(t: f64) -> RGBColor {
    const V: [(f64, f64, f64); 9] = [
        (68.0, 1.0, 84.0),
        (72.0, 40.0, 120.0),
        (62.0, 74.0, 137.0),
        (49.0, 104.0, 142.0),
        (38.0, 130.0, 142.0),
        (31.0, 158.0, 137.0),
        (53.0, 183.0, 121.0),
        (109.0, 205.0, 89.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (V.len() - 1) as f64;
    let i = (x.floor() as usize).min(V.len() - 2);
    let f = x - i as f64;
    let mix = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
    let (a, b) = (V[i], V[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Black or white, whichever reads better on `bg` (by its relative luminance).
fn text_on(bg: RGBColor) -> RGBColor {
    let lin = |c: u8| {
        let c = c as f64 / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    let l = 0.2126 * lin(bg.0) + 0.7152 * lin(bg.1) + 0.0722 * lin(bg.2);
    // Contrast with black (l + 0.05) / 0.05 against white 1.05 / (l + 0.05).
    if (l + 0.05) / 0.05 > 1.05 / (l + 0.05) {
        BLACK
    } else {
        WHITE
    }
}

/// A cell value as written in the heat map.
fn cell_label(v: f64) -> String {
    if !v.is_finite() {
        "—".into()
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

/// Heat map of `values[row][col]` (viridis, with a colour bar naming `value_label`) with the
/// numbers written in the cells, written as `stem.png` and `stem.svg`.
pub(crate) fn heatmap(
    stem: &Path,
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<f64>],
    value_label: &str,
) -> PlotResult {
    png_and_svg(
        stem,
        &Heatmap {
            title,
            rows,
            cols,
            values,
            value_label,
        },
    )
}

struct Heatmap<'a> {
    title: &'a str,
    rows: &'a [String],
    cols: &'a [String],
    values: &'a [Vec<f64>],
    value_label: &'a str,
}

/// The colour scale's range: the finite values' (widened around a single value), or [0, 1].
fn value_range(values: &[Vec<f64>]) -> (f64, f64) {
    let finite = values.iter().flatten().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 * lo.abs().max(1.0) {
        let d = widen(lo, hi);
        (lo - d, hi + d)
    } else {
        (lo, hi)
    }
}

impl Figure for Heatmap<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let (lo, hi) = value_range(self.values);
        let root = root
            .margin(10, 0, 0, 0)
            .titled(self.title, ("sans-serif", 22))
            .map_err(|e| e.to_string())?;
        let (w, _) = root.dim_in_pixel();
        let (main, bar) = root.split_horizontally(w as i32 - 150);
        self.cells(&main, lo, hi)?;
        self.colour_bar(&bar, lo, hi)
    }
}

impl Heatmap<'_> {
    /// The grid: one coloured cell per (policy, model) with its value written in it.
    fn cells<DB: DrawingBackend>(&self, main: &Area<DB>, lo: f64, hi: f64) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let (rows, cols) = (self.rows, self.cols);
        let span = hi - lo;
        let (nr, nc) = (rows.len(), cols.len());
        let longest = rows.iter().map(|r| r.chars().count()).max().unwrap_or(0);
        let mut chart = ChartBuilder::on(main)
            .margin(14)
            .x_label_area_size(60)
            .y_label_area_size((longest as u32 * 8 + 40).clamp(80, 320))
            .build_cartesian_2d(0f64..nc as f64, 0f64..nr as f64)
            .map_err(|e| e.to_string())?;
        let (rl, cl) = (rows.to_vec(), cols.to_vec());
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("model (dynamics used for the rollout)")
            .y_desc("policy")
            .x_labels(nc * 2 + 1)
            .y_labels(nr * 2 + 1)
            .x_label_formatter(&|v| {
                let i = (v - 0.5).round();
                if (v - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < cl.len() {
                    cl[i as usize].clone()
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|v| {
                let i = (v - 0.5).round();
                if (v - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < rl.len() {
                    rl[nr - 1 - i as usize].clone()
                } else {
                    String::new()
                }
            })
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 15))
            .draw()
            .map_err(|e| e.to_string())?;
        for (r, row) in self.values.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let y = (nr - 1 - r) as f64;
                let color = if v.is_finite() {
                    viridis((v - lo) / span)
                } else {
                    RGBColor(200, 200, 200)
                };
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(c as f64, y), (c as f64 + 1.0, y + 1.0)],
                        color.filled(),
                    )))
                    .map_err(|e| e.to_string())?;
                let fg = text_on(color);
                let style = TextStyle::from(("sans-serif", 16).into_font())
                    .color(&fg)
                    .pos(Pos::new(HPos::Center, VPos::Center));
                chart
                    .draw_series(std::iter::once(Text::new(
                        cell_label(v),
                        (c as f64 + 0.5, y + 0.5),
                        style,
                    )))
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }

    /// The colour bar: the map from low (bottom) to high (top), its values on the right.
    fn colour_bar<DB: DrawingBackend>(&self, bar: &Area<DB>, lo: f64, hi: f64) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let span = hi - lo;
        let mut cb = ChartBuilder::on(bar)
            .margin_top(14)
            .margin_bottom(74)
            .margin_right(8)
            .margin_left(10)
            .y_label_area_size(0)
            .right_y_label_area_size(95)
            .build_cartesian_2d(0f64..1f64, lo..hi)
            .map_err(|e| e.to_string())?;
        cb.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_desc(self.value_label)
            .y_label_formatter(&|v| tick(*v, tick_decimals(span)))
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 15))
            .draw()
            .map_err(|e| e.to_string())?;
        let steps = 100;
        cb.draw_series((0..steps).map(|i| {
            let a = lo + span * i as f64 / steps as f64;
            let b = lo + span * (i + 1) as f64 / steps as f64;
            Rectangle::new(
                [(0.0, a), (1.0, b)],
                viridis((i as f64 + 0.5) / steps as f64).filled(),
            )
        }))
        .map_err(|e| e.to_string())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_render_with_the_embedded_font() {
        let dir = tempfile::tempdir().unwrap();
        let s = vec![
            ("a".to_string(), vec![(0.0, 1.0), (1.0, 3.0), (2.0, 2.0)]),
            ("b".to_string(), vec![(0.0, 2.0), (2.0, 0.5)]),
        ];
        lines(&dir.path().join("l"), "title", "x", "y", &s).unwrap();
        category_points(
            &dir.path().join("c"),
            "t",
            &["s1".into(), "s2".into(), "s3".into()],
            "ll",
            &s,
        )
        .unwrap();
        scatter_fit(
            &dir.path().join("s"),
            "t",
            "x",
            "y",
            &[(0.1, 0.2), (0.5, 0.4)],
            (0.5, 0.1),
        )
        .unwrap();
        heatmap(
            &dir.path().join("h"),
            "t",
            &["p1".into()],
            &["m1".into(), "m2".into()],
            &[vec![1.0, f64::NAN]],
            "return",
        )
        .unwrap();
        // One point: a range around it.
        lines(
            &dir.path().join("one"),
            "t",
            "x",
            "y",
            &[("a".into(), vec![(400.0, 3.37)])],
        )
        .unwrap();
        for f in [
            "l.png", "l.svg", "l.pdf", "c.png", "c.svg", "c.pdf", "s.png", "s.svg", "s.pdf",
            "h.png", "h.svg", "h.pdf",
        ] {
            assert!(
                std::fs::metadata(dir.path().join(f)).unwrap().len() > 1000,
                "{f}"
            );
        }
    }

    #[test]
    fn ranges_ticks_and_colours() {
        // A single point gets a symmetric range with distinct ticks.
        let one = vec![("a".to_string(), vec![(400.0, 3.37)])];
        let ((x0, x1), (y0, y1)) = bounds(&one);
        assert!((x0 - 360.0).abs() < 1e-9 && (x1 - 440.0).abs() < 1e-9);
        assert!((y0 - 3.033).abs() < 1e-9 && (y1 - 3.707).abs() < 1e-9);
        let zero = vec![("a".to_string(), vec![(0.0, 0.0)])];
        assert_eq!(bounds(&zero), ((-1.0, 1.0), (-1.0, 1.0)));
        assert!(integer_x(&one));
        assert!(!integer_x(&[("a".into(), vec![(0.5, 1.0)])]));
        assert_eq!(tick(1500.0, 0), "1500");
        assert_eq!(tick(1500.0, 2), "1500");
        assert_eq!(tick(3.3695, 4), "3.3695");
        assert_eq!(tick(-0.25, 3), "-0.25");
        assert_eq!(tick(-0.0001, 2), "0");
        // Ticks over a tiny range still differ.
        assert_eq!(tick_decimals(0.00003), 6);
        assert_eq!(tick_decimals(160.0), 0);
        assert_eq!(tick_decimals(0.0045), 4);
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(253, 231, 37));
        // Dark end: white text; bright end: black text.
        assert_eq!(text_on(viridis(0.0)), WHITE);
        assert_eq!(text_on(viridis(1.0)), BLACK);
        assert_eq!(cell_label(43.27), "43.3");
        assert_eq!(cell_label(-660.2), "-660");
    }
}
