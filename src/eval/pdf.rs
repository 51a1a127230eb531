//! A plotters drawing backend that writes a one-page vector PDF, so that a figure goes into a
//! paper without rasterising. Text is drawn as the glyph outlines of the font the PNGs use, laid
//! out exactly as plotters lays it out, so the PDF needs no embedded font and shows every
//! character the PNG shows (β, λ, ±, −). Page units are the figure's pixels (1 px = 1 pt).
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use ab_glyph::{Font, FontRef, OutlineCurve, ScaleFont};
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingBackend, DrawingErrorKind,
    FontTransform,
};

/// The error of a PDF figure: its file could not be written, or the font could not be read.
#[derive(Debug, thiserror::Error)]
pub enum PdfError {
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the embedded font cannot be read")]
    Font,
}

type DrawResult = Result<(), DrawingErrorKind<PdfError>>;

/// A figure of `size` pixels, written to `path` (atomically) when plotters presents it.
pub struct PdfBackend {
    path: PathBuf,
    size: (u32, u32),
    font: FontRef<'static>,
    /// The page's content stream, in pixel coordinates (y down; the page flips them).
    ops: String,
    /// The distinct opacities used, in per-mille; each is one graphics state `/Gk`.
    alphas: Vec<u16>,
    written: bool,
}

impl PdfBackend {
    pub fn new(path: &Path, size: (u32, u32), font: &'static [u8]) -> Result<Self, PdfError> {
        Ok(Self {
            path: path.to_path_buf(),
            size,
            font: FontRef::try_from_slice(font).map_err(|_| PdfError::Font)?,
            // Round joins and caps: the polylines of a learning curve have sharp turns.
            ops: format!("1 0 0 -1 0 {} cm 1 J 1 j\n", size.1),
            alphas: Vec::new(),
            written: false,
        })
    }

    fn alpha(&mut self, a: f64) -> Option<usize> {
        let m = (a.clamp(0.0, 1.0) * 1000.0).round() as u16;
        if m >= 1000 {
            return None;
        }
        Some(match self.alphas.iter().position(|&x| x == m) {
            Some(i) => i,
            None => {
                self.alphas.push(m);
                self.alphas.len() - 1
            }
        })
    }

    /// Sets the fill (and, with `stroke`, the stroke) colour and opacity.
    fn paint(&mut self, c: BackendColor, stroke: Option<u32>) {
        let (r, g, b) = c.rgb;
        let rgb = format!(
            "{} {} {}",
            num(r as f64 / 255.0),
            num(g as f64 / 255.0),
            num(b as f64 / 255.0)
        );
        let gs = self.alpha(c.alpha);
        let ops = &mut self.ops;
        // Each shape sets its state inside q … Q, so no opacity leaks into the next one.
        ops.push_str("q ");
        match gs {
            Some(i) => {
                let _ = write!(ops, "/G{i} gs ");
            }
            None => ops.push_str("/G1000 gs "),
        }
        match stroke {
            Some(w) => {
                let _ = write!(ops, "{rgb} RG {} w ", w.max(1));
            }
            None => {
                let _ = write!(ops, "{rgb} rg ");
            }
        }
    }

    /// Moves to the first point and draws lines through the rest (the caller paints it).
    fn polyline(&mut self, pts: &[BackendCoord]) {
        for (i, p) in pts.iter().enumerate() {
            let op = if i == 0 { "m" } else { "l" };
            let _ = write!(self.ops, "{} {} {op} ", p.0, p.1);
        }
    }

    fn finish(&mut self) -> Result<(), PdfError> {
        let content = deflate(self.ops.as_bytes());
        let (w, h) = self.size;
        let mut states = String::from("/G1000 << /ca 1 /CA 1 >> ");
        for (i, m) in self.alphas.iter().enumerate() {
            let a = num(*m as f64 / 1000.0);
            let _ = write!(states, "/G{i} << /ca {a} /CA {a} >> ");
        }
        let objects: Vec<Vec<u8>> = vec![
            b"<< /Type /Catalog /Pages 2 0 R >>".to_vec(),
            b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>".to_vec(),
            format!(
                "<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {w} {h}] /Resources << /ExtGState << {states}>> >> /Contents 4 0 R >>"
            )
            .into_bytes(),
            {
                let mut s = format!(
                    "<< /Length {} /Filter /FlateDecode >>\nstream\n",
                    content.len()
                )
                .into_bytes();
                s.extend_from_slice(&content);
                s.extend_from_slice(b"\nendstream");
                s
            },
            b"<< /Producer (mopo-rex) >>".to_vec(),
        ];
        let mut out = b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n".to_vec();
        let mut offsets = Vec::new();
        for (i, o) in objects.iter().enumerate() {
            offsets.push(out.len());
            let _ = writeln!(out, "{} 0 obj", i + 1);
            out.extend_from_slice(o);
            out.extend_from_slice(b"\nendobj\n");
        }
        let xref = out.len();
        let _ = write!(out, "xref\n0 {}\n0000000000 65535 f \n", objects.len() + 1);
        for o in offsets {
            let _ = writeln!(out, "{o:010} 00000 n ");
        }
        let _ = write!(
            out,
            "trailer\n<< /Size {} /Root 1 0 R /Info 5 0 R >>\nstartxref\n{xref}\n%%EOF\n",
            objects.len() + 1
        );
        crate::io::atomic::write_bytes(&self.path, &out).map_err(|source| PdfError::Write {
            path: self.path.clone(),
            source,
        })
    }
}

fn deflate(b: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    // Writing into a Vec cannot fail.
    let _ = e.write_all(b);
    e.finish().unwrap_or_default()
}

/// A coordinate or colour component, short: at most three decimals, no trailing zeros.
fn num(x: f64) -> String {
    let s = format!("{x:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" || s.is_empty() {
        "0".into()
    } else {
        s.into()
    }
}

fn rotate(t: &FontTransform, x: f64, y: f64) -> (f64, f64) {
    match t {
        FontTransform::None => (x, y),
        FontTransform::Rotate90 => (-y, x),
        FontTransform::Rotate180 => (-x, -y),
        FontTransform::Rotate270 => (y, -x),
    }
}

impl DrawingBackend for PdfBackend {
    type ErrorType = PdfError;

    fn get_size(&self) -> (u32, u32) {
        self.size
    }

    fn ensure_prepared(&mut self) -> DrawResult {
        Ok(())
    }

    fn present(&mut self) -> DrawResult {
        if !self.written {
            self.finish().map_err(DrawingErrorKind::DrawingError)?;
            self.written = true;
        }
        Ok(())
    }

    fn draw_pixel(&mut self, p: BackendCoord, c: BackendColor) -> DrawResult {
        if c.alpha > 0.0 {
            self.paint(c, None);
            let _ = writeln!(self.ops, "{} {} 1 1 re f Q", p.0, p.1);
        }
        Ok(())
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> DrawResult {
        self.draw_path([from, to], style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        ul: BackendCoord,
        br: BackendCoord,
        style: &S,
        fill: bool,
    ) -> DrawResult {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        let (w, h) = (br.0 - ul.0, br.1 - ul.1);
        if fill {
            self.paint(style.color(), None);
            let _ = writeln!(self.ops, "{} {} {w} {h} re f Q", ul.0, ul.1);
        } else {
            self.paint(style.color(), Some(style.stroke_width()));
            let _ = writeln!(self.ops, "{} {} {w} {h} re S Q", ul.0, ul.1);
        }
        Ok(())
    }

    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> DrawResult {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        let pts: Vec<BackendCoord> = path.into_iter().collect();
        if pts.len() < 2 {
            return Ok(());
        }
        self.paint(style.color(), Some(style.stroke_width()));
        self.polyline(&pts);
        self.ops.push_str("S Q\n");
        Ok(())
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        c: BackendCoord,
        r: u32,
        style: &S,
        fill: bool,
    ) -> DrawResult {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        self.paint(style.color(), (!fill).then(|| style.stroke_width()));
        // Four cubic arcs; k places the control points of a quarter circle.
        let (x, y, r) = (c.0 as f64, c.1 as f64, r as f64);
        let k = 0.552_284_75 * r;
        let ops = &mut self.ops;
        let _ = write!(ops, "{} {} m ", num(x + r), num(y));
        for (a, b, cx, cy) in [
            ((x + r, y + k), (x + k, y + r), x, y + r),
            ((x - k, y + r), (x - r, y + k), x - r, y),
            ((x - r, y - k), (x - k, y - r), x, y - r),
            ((x + k, y - r), (x + r, y - k), x + r, y),
        ] {
            let _ = write!(
                ops,
                "{} {} {} {} {} {} c ",
                num(a.0),
                num(a.1),
                num(b.0),
                num(b.1),
                num(cx),
                num(cy)
            );
        }
        ops.push_str(if fill { "f Q\n" } else { "S Q\n" });
        Ok(())
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> DrawResult {
        if style.color().alpha == 0.0 {
            return Ok(());
        }
        let pts: Vec<BackendCoord> = vert.into_iter().collect();
        if pts.len() < 3 {
            return Ok(());
        }
        self.paint(style.color(), None);
        self.polyline(&pts);
        self.ops.push_str("h f Q\n");
        Ok(())
    }

    fn draw_text<T: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> DrawResult {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        // The anchor and baseline as plotters' own rasterising `draw_text` places them: the
        // layout box from the same font, the baseline half the font size below the box's top.
        let ((x0, y0), (x1, y1)) = style
            .layout_box(text)
            .map_err(|e| DrawingErrorKind::FontError(Box::new(e)))?;
        let (w, h) = (x1 - x0, y1 - y0);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Right => -w,
            HPos::Center => -w / 2,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -h / 2,
            VPos::Bottom => -h,
        };
        let size = style.size();
        let t = style.transform();
        let font = self.font.as_scaled(size as f32);
        let (hs, vs) = (font.h_scale_factor() as f64, font.v_scale_factor() as f64);
        let base_y = (size / 2.0).trunc() + (dy - y0) as f64;
        let mut pen = (dx - x0) as f64;
        let mut path = String::new();
        let mut prev = None;
        for ch in text.chars() {
            let id = font.glyph_id(ch);
            if let Some(p) = prev {
                pen += font.kern(p, id) as f64;
            }
            prev = Some(id);
            if let Some(outline) = self.font.outline(id) {
                let at = |q: ab_glyph::Point| {
                    let (x, y) = rotate(&t, pen + q.x as f64 * hs, base_y - q.y as f64 * vs);
                    format!("{} {}", num(pos.0 as f64 + x), num(pos.1 as f64 + y))
                };
                let mut end: Option<ab_glyph::Point> = None;
                for c in &outline.curves {
                    let start = match c {
                        OutlineCurve::Line(a, _)
                        | OutlineCurve::Quad(a, _, _)
                        | OutlineCurve::Cubic(a, _, _, _) => *a,
                    };
                    if end != Some(start) {
                        let _ = write!(path, "{} m ", at(start));
                    }
                    match c {
                        OutlineCurve::Line(_, b) => {
                            let _ = write!(path, "{} l ", at(*b));
                            end = Some(*b);
                        }
                        OutlineCurve::Quad(a, q, b) => {
                            // The cubic that traces the quadratic: controls 2/3 of the way to q.
                            let c1 = ab_glyph::point(
                                a.x + 2.0 / 3.0 * (q.x - a.x),
                                a.y + 2.0 / 3.0 * (q.y - a.y),
                            );
                            let c2 = ab_glyph::point(
                                b.x + 2.0 / 3.0 * (q.x - b.x),
                                b.y + 2.0 / 3.0 * (q.y - b.y),
                            );
                            let _ = write!(path, "{} {} {} c ", at(c1), at(c2), at(*b));
                            end = Some(*b);
                        }
                        OutlineCurve::Cubic(_, c1, c2, b) => {
                            let _ = write!(path, "{} {} {} c ", at(*c1), at(*c2), at(*b));
                            end = Some(*b);
                        }
                    }
                }
            }
            pen += font.h_advance(id) as f64;
        }
        if !path.is_empty() {
            self.paint(color, None);
            self.ops.push_str(&path);
            // Non-zero winding, as TrueType outlines are drawn.
            self.ops.push_str("f Q\n");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use plotters::prelude::*;

    static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

    #[test]
    fn a_figure_is_a_valid_pdf_with_its_shapes_and_text_as_paths() {
        plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, FONT)
            .map_err(|_| ())
            .unwrap();
        let dir = std::env::temp_dir().join(format!("mopo-rex-pdf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.pdf");
        {
            let root = PdfBackend::new(&path, (300, 200), FONT)
                .unwrap()
                .into_drawing_area();
            root.fill(&WHITE).unwrap();
            let mut chart = ChartBuilder::on(&root)
                .caption("β = 10, λ ± 1", ("sans-serif", 16))
                .x_label_area_size(30)
                .y_label_area_size(40)
                .build_cartesian_2d(0.0..1.0, 0.0..1.0)
                .unwrap();
            chart.configure_mesh().y_desc("return").draw().unwrap();
            chart
                .draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], BLUE))
                .unwrap();
            chart
                .draw_series([Circle::new((0.5, 0.5), 3, BLUE.mix(0.3).filled())])
                .unwrap();
            root.present().unwrap();
        }
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"%PDF-1.4"));
        assert!(bytes.ends_with(b"%%EOF\n"));
        let find = |pat: &[u8], from: usize| {
            from + bytes[from..]
                .windows(pat.len())
                .position(|w| w == pat)
                .unwrap()
        };
        // The xref offset points at the xref table, and each object's offset at that object.
        let sx = find(b"startxref\n", 0) + 10;
        let at: usize = std::str::from_utf8(&bytes[sx..bytes.len() - 7])
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(bytes[at..].starts_with(b"xref"));
        let table = std::str::from_utf8(&bytes[at..]).unwrap();
        for (i, line) in table.lines().skip(3).take(5).enumerate() {
            let off: usize = line[..10].parse().unwrap();
            assert!(bytes[off..].starts_with(format!("{} 0 obj", i + 1).as_bytes()));
        }
        let page = String::from_utf8_lossy(&bytes[..find(b"stream\n", 0)]).into_owned();
        assert!(page.contains("/ca 0.3 /CA 0.3 >>"), "{page}");
        // The content inflates to drawing operators: strokes, fills and glyph curves.
        let start = find(b"stream\n", 0) + 7;
        let end = find(b"\nendstream", start);
        let mut ops = String::new();
        use std::io::Read;
        flate2::read::ZlibDecoder::new(&bytes[start..end])
            .read_to_string(&mut ops)
            .unwrap();
        assert!(ops.contains(" S Q") && ops.contains(" c ") && ops.contains("f Q"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
