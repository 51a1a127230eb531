//! Plots (PNG and SVG) with plotters. Text is drawn with the DejaVu Sans font compiled into the
//! binary, so PNG labels render on a machine without any system fonts.
use std::path::Path;
use std::sync::Once;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn fonts() {
    REGISTER.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
            .map_err(|_| ())
            .expect("embedded DejaVu Sans is a valid font");
    });
}

pub type PlotResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;

const SIZE: (u32, u32) = (900, 560);

fn palette(i: usize) -> RGBColor {
    let c = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    c[i % c.len()]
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
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    ((x0, x1), (y0 - pad, y1 + pad))
}

type Area<DB> = DrawingArea<DB, plotters::coord::Shift>;

/// A figure that can draw itself on any plotters backend, so PNG and SVG come from one code path.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static;
}

/// Writes `fig` as `stem.png` and `stem.svg`.
fn png_and_svg(stem: &Path, fig: &impl Figure) -> PlotResult {
    fonts();
    on(
        BitMapBackend::new(&stem.with_extension("png"), SIZE).into_drawing_area(),
        fig,
    )?;
    on(
        SVGBackend::new(&stem.with_extension("svg"), SIZE).into_drawing_area(),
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
    png_and_svg(
        stem,
        &Lines {
            title,
            x_label,
            y_label,
            series,
            categories: None,
        },
    )
}

/// Lines over categories (x = 0, 1, … labelled with `categories`), written as `stem.png` and
/// `stem.svg`.
pub fn category_lines(
    stem: &Path,
    title: &str,
    categories: &[String],
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> PlotResult {
    png_and_svg(
        stem,
        &Lines {
            title,
            x_label: "evaluation set",
            y_label,
            series,
            categories: Some(categories),
        },
    )
}

struct Lines<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    series: &'a [(String, Vec<(f64, f64)>)],
    categories: Option<&'a [String]>,
}

impl Figure for Lines<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let Lines {
            title,
            x_label,
            y_label,
            series,
            categories,
        } = *self;
        let ((x0, x1), (y0, y1)) = bounds(series);
        let (x0, x1) = if categories.is_some() {
            (-0.3, x1 + 0.3)
        } else {
            (x0, x1)
        };
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(if categories.is_some() { 70 } else { 45 })
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| e.to_string())?;
        let cats: Vec<String> = categories.map(|c| c.to_vec()).unwrap_or_default();
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16));
        let fmt = |v: &f64| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < cats.len() {
                cats[i as usize].clone()
            } else {
                String::new()
            }
        };
        if categories.is_some() {
            mesh.x_labels(cats.len().max(2) * 4).x_label_formatter(&fmt);
        }
        mesh.draw().map_err(|e| e.to_string())?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let color = palette(i);
            let pts: Vec<(f64, f64)> = pts
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
            if categories.is_some() || pts.len() < 30 {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(|e| e.to_string())?;
            }
        }
        if series.len() > 1 || series.first().is_some_and(|s| !s.0.is_empty()) {
            draw_legend(&mut chart)?;
        }
        Ok(())
    }
}

/// The series legend, as every plot here draws it.
fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())
}

/// Scatter of points with a fitted line y = a·x + b over [0, 1], written as `stem.png` and
/// `stem.svg`.
pub fn scatter_fit(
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
        let ScatterFit {
            title,
            x_label,
            y_label,
            pts,
            fit: (a, b),
        } = *self;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.02f64..1.02, -0.02f64..1.02)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .draw()
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(
                pts.iter()
                    .map(|&p| Circle::new(p, 2, palette(0).mix(0.4).filled())),
            )
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(LineSeries::new(
                vec![(0.0, b), (1.0, a + b)],
                palette(3).stroke_width(2),
            ))
            .map_err(|e| e.to_string())?
            .label(format!("fit: y = {a:.3}·x + {b:.3}"))
            .legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], palette(3).stroke_width(2))
            });
        draw_legend(&mut chart)?;
        Ok(())
    }
}

/// Heat map of `values[row][col]` with the numbers written in the cells, written as `stem.png`
/// and `stem.svg`.
pub fn heatmap(
    stem: &Path,
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<f64>],
) -> PlotResult {
    png_and_svg(
        stem,
        &Heatmap {
            title,
            rows,
            cols,
            values,
        },
    )
}

struct Heatmap<'a> {
    title: &'a str,
    rows: &'a [String],
    cols: &'a [String],
    values: &'a [Vec<f64>],
}

impl Figure for Heatmap<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let Heatmap {
            title,
            rows,
            cols,
            values,
        } = *self;
        let finite = values.iter().flatten().copied().filter(|v| v.is_finite());
        let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let span = if hi > lo { hi - lo } else { 1.0 };
        let (nr, nc) = (rows.len(), cols.len());
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(60)
            .y_label_area_size(250)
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
        for (r, row) in values.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let y = (nr - 1 - r) as f64;
                let t = if v.is_finite() { (v - lo) / span } else { 0.0 };
                let color = if v.is_finite() {
                    RGBColor(
                        (255.0 * t) as u8,
                        (90.0 + 100.0 * (1.0 - t)) as u8,
                        (255.0 * (1.0 - t)) as u8,
                    )
                } else {
                    RGBColor(200, 200, 200)
                };
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(c as f64, y), (c as f64 + 1.0, y + 1.0)],
                        color.filled(),
                    )))
                    .map_err(|e| e.to_string())?;
                let label = if v.is_finite() {
                    format!("{v:.0}")
                } else {
                    "—".into()
                };
                chart
                    .draw_series(std::iter::once(Text::new(
                        label,
                        (c as f64 + 0.35, y + 0.55),
                        ("sans-serif", 15).into_font().color(&WHITE),
                    )))
                    .map_err(|e| e.to_string())?;
            }
        }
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
        category_lines(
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
        )
        .unwrap();
        for f in [
            "l.png", "l.svg", "c.png", "c.svg", "s.png", "s.svg", "h.png", "h.svg",
        ] {
            assert!(
                std::fs::metadata(dir.path().join(f)).unwrap().len() > 1000,
                "{f}"
            );
        }
    }
}
