//! Small self-contained SVG charts: lines against time, formations with weighted edges,
//! and target-against-achieved markers. Plain SVG text, so no font or system library is
//! needed and the files open in any browser.

use std::fmt::Write;

const WIDTH: f64 = 720.0;
const HEIGHT: f64 = 440.0;
const MARGIN_L: f64 = 70.0;
const MARGIN_R: f64 = 150.0;
const MARGIN_T: f64 = 40.0;
const MARGIN_B: f64 = 55.0;

/// Colours for successive series.
pub(crate) const PALETTE: [&str; 9] = [
    "#1f77b4", "#2ca02c", "#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
    "#333333",
];

/// The palette's colours for robots: all but the last, which is the markers' dark grey.
pub const ROBOT_COLOURS: usize = PALETTE.len() - 1;

/// SVG pictures side by side in one SVG (three projections of a 3-D formation).
pub fn side_by_side(panels: &[String]) -> String {
    if panels.len() == 1 {
        return panels[0].clone();
    }
    let size = |svg: &str, key: &str| -> f64 {
        svg.split(&format!(" {key}=\""))
            .nth(1)
            .and_then(|r| r.split('"').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0)
    };
    let height = panels.iter().map(|p| size(p, "height")).fold(0.0, f64::max);
    let mut x = 0.0;
    let mut body = String::new();
    for p in panels {
        // A nested <svg> at its offset: the panel's own coordinates are kept.
        let inner = p
            .trim_end()
            .replacen("<svg ", &format!("<svg x=\"{x}\" y=\"0\" "), 1);
        body.push_str(&inner);
        x += size(p, "width");
    }
    format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{x}" height="{height}" viewBox="0 0 {x} {height}">{body}</svg>
"#
    )
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Round-number ticks covering `[lo, hi]`.
fn ticks(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-300);
    let raw = span / count as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= count as f64)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + 1e-9 * step {
        out.push(if t.abs() < 1e-12 * step { 0.0 } else { t });
        t += step;
    }
    out
}

fn label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e4 || v.abs() < 1e-3 {
        format!("{v:.0e}")
    } else {
        let s = format!("{v:.4}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// A marker shape. Shapes tell marker series apart without colour, so the colours can be
/// left to the lines (one per robot in the trajectory charts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Marker {
    /// A filled disc.
    Disc,
    /// A hollow ring.
    Ring,
    /// A filled square.
    Square,
    /// A diagonal cross.
    Cross,
}

impl Marker {
    /// The marker centred at `(x, y)`, `r` its radius in pixels.
    fn svg(self, x: f64, y: f64, r: f64, colour: &str) -> String {
        match self {
            Marker::Disc => format!(
                r#"<circle cx="{x:.1}" cy="{y:.1}" r="{r}" fill="{colour}" fill-opacity="0.85"/>"#
            ),
            Marker::Ring => format!(
                r#"<circle cx="{x:.1}" cy="{y:.1}" r="{r}" fill="none" stroke="{colour}" stroke-width="1.8"/>"#
            ),
            Marker::Square => format!(
                r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}"/>"#,
                x - 0.85 * r,
                y - 0.85 * r,
                1.7 * r,
                1.7 * r
            ),
            Marker::Cross => format!(
                r#"<path d="M{:.1},{:.1}L{:.1},{:.1}M{:.1},{:.1}L{:.1},{:.1}" stroke="{colour}" stroke-width="2"/>"#,
                x - r,
                y - r,
                x + r,
                y + r,
                x - r,
                y + r,
                x + r,
                y - r
            ),
        }
    }
}

/// The radius of a marker, in pixels; the plot range is padded by it.
const MARKER_R: f64 = 4.5;

/// One series of a [`Chart`].
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points `(x, y)`.
    pub points: Vec<(f64, f64)>,
    /// Draw markers of this shape instead of a line.
    pub marker: Option<Marker>,
    /// Dashed line (used for targets).
    pub dashed: bool,
    /// Colour index into the palette (nine colours, repeating).
    pub colour: usize,
}

/// A 2-D chart of line or marker series, optionally with a logarithmic y axis.
///
/// ```
/// use spectral_design::output::plot::{Chart, Series};
/// let svg = Chart::new("m_2", "t", "moment")
///     .series(Series { name: "m_2".into(), points: vec![(0.0, 1.0), (1.0, 0.5)],
///                      marker: None, dashed: false, colour: 0 })
///     .to_svg();
/// assert!(svg.starts_with("<svg") && svg.contains("m_2"));
/// ```
#[derive(Debug, Clone)]
pub struct Chart {
    title: String,
    x_label: String,
    y_label: String,
    series: Vec<Series>,
    log_x: bool,
    log_y: bool,
    equal: bool,
}

impl Chart {
    /// An empty chart.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Chart {
        Chart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log_x: false,
            log_y: false,
            equal: false,
        }
    }

    /// Add a series.
    pub fn series(mut self, s: Series) -> Chart {
        self.series.push(s);
        self
    }

    /// Use a logarithmic x axis (non-positive values are dropped): a flow's fast transient
    /// and slow tail then both show.
    pub fn log_x(mut self) -> Chart {
        self.log_x = true;
        self
    }

    /// Use a logarithmic y axis (non-positive values are dropped).
    pub fn log_y(mut self) -> Chart {
        self.log_y = true;
        self
    }

    /// Equal scales on both axes (a spatial plot: a formation must not look stretched).
    /// The range of the shorter side grows about its centre.
    pub fn equal_aspect(mut self) -> Chart {
        self.equal = true;
        self
    }

    /// Render.
    pub fn to_svg(&self) -> String {
        let frame = self.frame();
        let mut s = String::new();
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">"#
        );
        let _ = write!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
        self.draw_axes(&mut s, &frame);
        self.draw_series(&mut s, &frame);
        s.push_str("</svg>\n");
        s
    }

    /// The axis transform (log or linear) of an x value.
    fn tx(&self, x: f64) -> f64 {
        if self.log_x { x.log10() } else { x }
    }

    /// The axis transform (log or linear) of a y value.
    fn ty(&self, y: f64) -> f64 {
        if self.log_y { y.log10() } else { y }
    }

    /// Whether a point can be drawn: finite, and positive on a log axis.
    fn keep(&self, x: f64, y: f64) -> bool {
        x.is_finite() && y.is_finite() && (!self.log_y || y > 0.0) && (!self.log_x || x > 0.0)
    }

    /// The data range in axis coordinates, padded, with degenerate ranges widened.
    fn frame(&self) -> Frame {
        let pts: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| self.keep(*x, *y))
            .map(|(x, y)| (self.tx(x), self.ty(y)))
            .collect();
        let (mut x0, mut x1, mut y0, mut y1) = pts.iter().fold(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |(a, b, c, d), (x, y)| (a.min(*x), b.max(*x), c.min(*y), d.max(*y)),
        );
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        // Degenerate ranges widened; then 5% on each side, and a marker's radius more, so
        // that no marker is cut by the plot box.
        let widen = |a: &mut f64, b: &mut f64| {
            if *b - *a < 1e-12 * a.abs().max(b.abs()).max(1.0) {
                let half = if self.equal {
                    0.0
                } else {
                    0.5 * a.abs().max(1.0)
                };
                *a -= half;
                *b += half;
            }
        };
        widen(&mut x0, &mut x1);
        widen(&mut y0, &mut y1);
        if self.equal {
            // Units per pixel equal on both axes.
            let per = ((x1 - x0) / Frame::PW)
                .max((y1 - y0) / Frame::PH)
                .max(1e-300);
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            (x0, x1) = (cx - per * Frame::PW / 2.0, cx + per * Frame::PW / 2.0);
            (y0, y1) = (cy - per * Frame::PH / 2.0, cy + per * Frame::PH / 2.0);
        }
        let markers = self.series.iter().any(|s| s.marker.is_some());
        let extra = if markers { MARKER_R + 2.0 } else { 0.0 };
        let (px, py) = (
            0.05 * (x1 - x0) + extra * (x1 - x0) / Frame::PW,
            0.05 * (y1 - y0) + extra * (y1 - y0) / Frame::PH,
        );
        // A log axis starting at its data looks cut less than a linear one: only y is
        // padded there.
        if !self.log_x {
            x0 -= px;
            x1 += px;
        }
        y0 -= py;
        y1 += py;
        Frame { x0, x1, y0, y1 }
    }

    /// Title, plot box, grid lines with tick labels, axis labels.
    fn draw_axes(&self, s: &mut String, f: &Frame) {
        let (pw, ph) = (Frame::PW, Frame::PH);
        let _ = write!(
            s,
            r#"<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
            MARGIN_L + pw / 2.0,
            escape(&self.title)
        );
        let _ = write!(
            s,
            r##"<rect x="{MARGIN_L}" y="{MARGIN_T}" width="{pw}" height="{ph}" fill="none" stroke="#444"/>"##
        );
        let decade = |t: f64| format!("1e{t}");
        let (xt, x_text): (Vec<f64>, &dyn Fn(f64) -> String) = if self.log_x {
            let decades = (f.x0.ceil() as i32..=f.x1.floor() as i32).map(f64::from);
            (decades.collect(), &decade)
        } else {
            (ticks(f.x0, f.x1, 6), &label)
        };
        for t in xt {
            let x = f.sx(t);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{}" x2="{x:.1}" y2="{}" stroke="#ddd"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
                MARGIN_T,
                MARGIN_T + ph,
                MARGIN_T + ph + 16.0,
                x_text(t)
            );
        }
        let (yt, y_text): (Vec<f64>, &dyn Fn(f64) -> String) = if self.log_y {
            let decades = (f.y0.ceil() as i32..=f.y1.floor() as i32).map(f64::from);
            (decades.collect(), &decade)
        } else {
            (ticks(f.y0, f.y1, 6), &label)
        };
        for t in yt {
            let y = f.sy(t);
            let text = y_text(t);
            let _ = write!(
                s,
                r##"<line x1="{MARGIN_L}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#ddd"/><text x="{}" y="{:.1}" text-anchor="end">{text}</text>"##,
                MARGIN_L + pw,
                MARGIN_L - 6.0,
                y + 4.0
            );
        }
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            MARGIN_L + pw / 2.0,
            HEIGHT - 14.0,
            escape(&self.x_label)
        );
        let _ = write!(
            s,
            r#"<text transform="translate(18 {}) rotate(-90)" text-anchor="middle">{}</text>"#,
            MARGIN_T + ph / 2.0,
            escape(&self.y_label)
        );
    }

    /// Every series (markers or a polyline) and the legend. Series without a name get no
    /// legend entry.
    fn draw_series(&self, s: &mut String, f: &Frame) {
        let mut legend_row = 0;
        for series in &self.series {
            let colour = PALETTE[series.colour % PALETTE.len()];
            let visible: Vec<(f64, f64)> = series
                .points
                .iter()
                .filter(|(x, y)| self.keep(*x, *y))
                .map(|(x, y)| (f.sx(self.tx(*x)), f.sy(self.ty(*y))))
                .collect();
            if let Some(marker) = series.marker {
                for (x, y) in &visible {
                    s.push_str(&marker.svg(*x, *y, MARKER_R, colour));
                }
            } else if !visible.is_empty() {
                let path: Vec<String> = visible
                    .iter()
                    .map(|(x, y)| format!("{x:.2},{y:.2}"))
                    .collect();
                let dash = if series.dashed {
                    r#" stroke-dasharray="6 4""#
                } else {
                    ""
                };
                let _ = write!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.8"{dash}/>"#,
                    path.join(" ")
                );
            }
            if series.name.is_empty() {
                continue;
            }
            let ly = MARGIN_T + 14.0 + 18.0 * legend_row as f64;
            legend_row += 1;
            let lx = MARGIN_L + Frame::PW + 12.0;
            let dash = if series.dashed {
                r#" stroke-dasharray="4 3""#
            } else {
                ""
            };
            // The legend shows what the plot shows: the marker, or the line.
            match series.marker {
                Some(marker) => s.push_str(&marker.svg(lx + 9.0, ly, MARKER_R, colour)),
                None => {
                    let _ = write!(
                        s,
                        r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{colour}" stroke-width="3"{dash}/>"#,
                        lx + 18.0
                    );
                }
            }
            let _ = write!(
                s,
                r#"<text x="{}" y="{}">{}</text>"#,
                lx + 24.0,
                ly + 4.0,
                escape(&series.name)
            );
        }
    }
}

/// The plotted range, in axis coordinates (decades on a log axis), and its map to pixels.
struct Frame {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Frame {
    /// Width of the plot box.
    const PW: f64 = WIDTH - MARGIN_L - MARGIN_R;
    /// Height of the plot box.
    const PH: f64 = HEIGHT - MARGIN_T - MARGIN_B;

    fn sx(&self, x: f64) -> f64 {
        MARGIN_L + (x - self.x0) / (self.x1 - self.x0) * Self::PW
    }

    fn sy(&self, y: f64) -> f64 {
        MARGIN_T + (1.0 - (y - self.y0) / (self.y1 - self.y0)) * Self::PH
    }
}

/// A formation drawn with every edge's width proportional to its weight, as the paper's
/// Fig. 4: in the plane (on a line for `d = 1`; three projections, x–y, x–z and y–z, for
/// `d = 3`), with equal scales, axes with ticks and a scale bar.
///
/// ```
/// let svg = spectral_design::output::plot::formation_svg("pair", 2, &[0.0, 0.0, 1.0, 0.0],
///     &nalgebra::DMatrix::from_row_slice(2, 2, &[0.0, 0.4, 0.4, 0.0]), None);
/// assert!(svg.contains("<line") && svg.contains("<circle"));
/// ```
pub fn formation_svg(
    title: &str,
    dim: usize,
    x: &[f64],
    weights: &nalgebra::DMatrix<f64>,
    workspace: Option<(&[f64], &[f64])>,
) -> String {
    match dim {
        3 => {
            let panels: Vec<String> = [(0, 1), (0, 2), (1, 2)]
                .iter()
                .map(|&plane| formation_panel(title, dim, plane, x, weights, workspace))
                .collect();
            side_by_side(&panels)
        }
        _ => formation_panel(title, dim, (0, 1), x, weights, workspace),
    }
}

/// One projection of [`formation_svg`], on the coordinates `plane`.
fn formation_panel(
    title: &str,
    dim: usize,
    plane: (usize, usize),
    x: &[f64],
    weights: &nalgebra::DMatrix<f64>,
    workspace: Option<(&[f64], &[f64])>,
) -> String {
    const AXES: [&str; 3] = ["x", "y", "z"];
    let n = x.len() / dim;
    let flat = dim == 1;
    let at = |p: &[f64]| -> (f64, f64) { (p[plane.0], if flat { 0.0 } else { p[plane.1] }) };
    let xy = |i: usize| at(&x[i * dim..(i + 1) * dim]);
    let mut pts: Vec<(f64, f64)> = (0..n).map(xy).collect();
    if let Some((lo, hi)) = workspace {
        pts.push(at(lo));
        pts.push(at(hi));
    }
    let (x0, x1, y0, y1) = pts.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), (px, py)| (a.min(*px), b.max(*px), c.min(*py), d.max(*py)),
    );
    let span = (x1 - x0).max(y1 - y0).max(1e-9);
    // The plot box: room on the left and below for the tick labels, and a robot's radius
    // plus a margin inside it so that no robot is cut off.
    let (size, left, top, bottom, right): (f64, f64, f64, f64, f64) =
        (520.0, 52.0, 30.0, 40.0, 14.0);
    let (bw, bh) = (size - left - right, size - top - bottom);
    let inner = 14.0;
    let scale = (bw.min(bh) - 2.0 * inner) / span;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let sx = |v: f64| left + bw / 2.0 + (v - cx) * scale;
    let sy = |v: f64| top + bh / 2.0 - (v - cy) * scale;
    // The data range the box shows, for the ticks.
    let (vx0, vx1) = (cx - bw / 2.0 / scale, cx + bw / 2.0 / scale);
    let (vy0, vy1) = (cy - bh / 2.0 / scale, cy + bh / 2.0 / scale);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" viewBox="0 0 {size} {size}" font-family="sans-serif" font-size="11"><rect width="100%" height="100%" fill="white"/>"#
    );
    let note = if dim == 3 {
        format!(" ({}–{})", AXES[plane.0], AXES[plane.1])
    } else {
        String::new()
    };
    let _ = write!(
        s,
        r#"<text x="{}" y="18" text-anchor="middle" font-size="14">{}{note}</text>"#,
        size / 2.0,
        escape(title)
    );
    let _ = write!(
        s,
        r##"<rect x="{left}" y="{top}" width="{bw}" height="{bh}" fill="none" stroke="#444"/>"##
    );
    for t in ticks(vx0, vx1, 6) {
        let px = sx(t);
        let _ = write!(
            s,
            r##"<line x1="{px:.1}" y1="{}" x2="{px:.1}" y2="{}" stroke="#444"/><text x="{px:.1}" y="{}" text-anchor="middle">{}</text>"##,
            top + bh,
            top + bh + 4.0,
            top + bh + 16.0,
            label(t)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        left + bw / 2.0,
        size - 6.0,
        AXES[plane.0]
    );
    if !flat {
        for t in ticks(vy0, vy1, 6) {
            let py = sy(t);
            let _ = write!(
                s,
                r##"<line x1="{}" y1="{py:.1}" x2="{left}" y2="{py:.1}" stroke="#444"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                left - 4.0,
                left - 6.0,
                py + 4.0,
                label(t)
            );
        }
        let _ = write!(
            s,
            r#"<text transform="translate(12 {}) rotate(-90)" text-anchor="middle">{}</text>"#,
            top + bh / 2.0,
            AXES[plane.1]
        );
    }
    // A scale bar of a round length, about a fifth of the box, in its top right corner.
    let most = 0.2 * bw / scale;
    let mag = 10f64.powf(most.log10().floor());
    let bar = [5.0, 2.0, 1.0]
        .iter()
        .map(|m| m * mag)
        .find(|&v| v <= most)
        .unwrap_or(mag);
    let (bx1, by) = (left + bw - 10.0, top + 16.0);
    let bx0 = bx1 - bar * scale;
    let _ = write!(
        s,
        r##"<line x1="{bx0:.1}" y1="{by}" x2="{bx1:.1}" y2="{by}" stroke="#111" stroke-width="2.5"/><text x="{:.1}" y="{}" text-anchor="middle">{}</text>"##,
        (bx0 + bx1) / 2.0,
        by - 5.0,
        label(bar)
    );
    if let Some((lo, hi)) = workspace {
        let (a, b) = (at(lo), at(hi));
        let (ax, ay) = (sx(a.0), sy(b.1));
        let (bx, by) = (sx(b.0), sy(a.1));
        let _ = write!(
            s,
            r##"<rect x="{ax:.1}" y="{ay:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#999" stroke-dasharray="4 3"/>"##,
            bx - ax,
            (by - ay).max(1.0)
        );
    }
    let wmax = weights.iter().fold(0.0f64, |a, b| a.max(*b)).max(1e-300);
    for i in 0..n {
        for j in (i + 1)..n {
            let w = weights[(i, j)] / wmax;
            let (a, b) = (xy(i), xy(j));
            let _ = write!(
                s,
                r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#1f77b4" stroke-opacity="{:.2}" stroke-width="{:.2}"/>"##,
                sx(a.0),
                sy(a.1),
                sx(b.0),
                sy(b.1),
                0.25 + 0.6 * w,
                0.3 + 6.0 * w
            );
        }
    }
    for i in 0..n {
        let (px, py) = xy(i);
        let _ = write!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="7" fill="#d62728"/><text x="{:.1}" y="{:.1}" text-anchor="middle" fill="white" font-size="9">{i}</text>"##,
            sx(px),
            sy(py),
            sx(px),
            sy(py) + 3.0
        );
    }
    s.push_str("</svg>\n");
    s
}
