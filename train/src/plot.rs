//! PNG charts for people who would rather look than read numbers: line charts (training
//! curves, reward over time) and success/failure histogram panels (reward distributions per
//! task). Drawing uses the `image` crate and the `font8x8` bitmap font only: pure Rust, no
//! system libraries and no font files on disk. Files are written atomically (a `.png.part`
//! sibling is written first and renamed into place).

use std::path::Path;

use font8x8::{UnicodeFonts, BASIC_FONTS};
use image::{Rgb, RgbImage};

use adapt2reward::error::{Error, Result};

/// One named line of a [`line_chart`]; points are connected in the given order, and a
/// non-finite point (NaN or infinite coordinate) is skipped and breaks the line.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Default size of a [`line_chart`].
pub const LINE_CHART_WIDTH: u32 = 900;
pub const LINE_CHART_HEIGHT: u32 = 540;

type Color = [u8; 3];

const WHITE: Color = [255, 255, 255];
const TEXT: Color = [25, 25, 25];
const AXIS: Color = [70, 70, 70];
const GRID: Color = [228, 228, 228];
const MUTED: Color = [120, 120, 120];
const SUCCESS: Color = [44, 160, 44];
const FAILURE: Color = [214, 39, 40];
/// Series colours (the "tab10" palette).
const PALETTE: [Color; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];
const HIST_BINS: usize = 20;
/// Glyph cell size of the bitmap font at scale 1.
const GLYPH: i64 = 8;

/// Line chart: title, axis labels, one line per series in distinct colours, ~5 rounded tick
/// labels per axis, light grey grid and a legend; 900 x 540 pixels.
///
/// Non-finite points are skipped; a single point or a flat series still renders (the range is
/// padded). Fails with [`Error::InvalidInput`] when `series` is empty.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    line_chart_sized(
        path,
        title,
        x_label,
        y_label,
        series,
        LINE_CHART_WIDTH,
        LINE_CHART_HEIGHT,
    )
}

/// [`line_chart`] with an explicit size (at least 400 x 240 pixels, at most 8192 x 8192).
pub fn line_chart_sized(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    width: u32,
    height: u32,
) -> Result<()> {
    let canvas = render_line_chart(title, x_label, y_label, series, width, height)?;
    write_png(path, &canvas.img)
}

/// Histogram panels, one per group `(name, success values, failure values)`, in a grid of up
/// to 3 columns. Each panel bins both sets over the panel's own value range with the same 20
/// bins; success bars (green) and failure bars (red) stand side by side in every bin, counts
/// on the y axis, the group name (truncated to fit) as panel title and a success/failure
/// legend under the chart title. Non-finite values are skipped.
///
/// Fails with [`Error::InvalidInput`] when `groups` is empty.
pub fn histogram_panels(
    path: &Path,
    title: &str,
    groups: &[(String, Vec<f32>, Vec<f32>)],
) -> Result<()> {
    let canvas = render_histogram_panels(title, groups)?;
    write_png(path, &canvas.img)
}

// ---------------------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------------------

/// Inclusive pixel rectangle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Rect {
    left: i64,
    top: i64,
    right: i64,
    bottom: i64,
}

impl Rect {
    fn width(&self) -> i64 {
        self.right - self.left
    }
    fn height(&self) -> i64 {
        self.bottom - self.top
    }
    fn center_x(&self) -> i64 {
        (self.left + self.right) / 2
    }
    fn center_y(&self) -> i64 {
        (self.top + self.bottom) / 2
    }
}

/// Plot area of a line chart of the given size (legend to its right).
fn line_plot_area(width: u32, height: u32) -> Rect {
    Rect {
        left: 96,
        top: 44,
        right: width as i64 - 220,
        bottom: height as i64 - 56,
    }
}

fn render_line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    width: u32,
    height: u32,
) -> Result<Canvas> {
    if series.is_empty() {
        return Err(Error::InvalidInput(
            "line chart needs at least one series".into(),
        ));
    }
    if !(400..=8192).contains(&width) || !(240..=8192).contains(&height) {
        return Err(Error::InvalidInput(format!(
            "line chart size {width}x{height} outside 400x240 ..= 8192x8192"
        )));
    }
    let finite = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite();
    let mut bounds: Option<(f64, f64, f64, f64)> = None;
    for &(x, y) in series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|p| finite(p))
    {
        bounds = Some(match bounds {
            None => (x, x, y, y),
            Some((x0, x1, y0, y1)) => (x0.min(x), x1.max(x), y0.min(y), y1.max(y)),
        });
    }
    let (x_lo, x_hi, y_lo, y_hi) = bounds.unwrap_or((0.0, 1.0, 0.0, 1.0));
    let x_axis = data_axis(x_lo, x_hi, 5)?;
    let y_axis = data_axis(y_lo, y_hi, 5)?;

    let mut c = Canvas::new(width, height);
    let area = line_plot_area(width, height);

    // Title and axis labels.
    let title_chars = ((width as i64 - 16) / (2 * GLYPH)).max(1) as usize;
    c.text_centered(width as i64 / 2, 10, &truncate(title, title_chars), 2, TEXT);
    let x_chars = (area.width() / GLYPH).max(1) as usize;
    c.text_centered(
        area.center_x(),
        height as i64 - 20,
        &truncate(x_label, x_chars),
        1,
        TEXT,
    );
    let y_chars = (area.height() / GLYPH).max(1) as usize;
    let y_label = truncate(y_label, y_chars);
    let y_label_len = text_width(&y_label, 1);
    c.text_vertical(10, area.center_y() + y_label_len / 2, &y_label, TEXT);

    // Grid, ticks and tick labels.
    let map_x = |x: f64| area.left + lerp_px(x, x_axis.lo, x_axis.hi, area.width());
    let map_y = |y: f64| area.bottom - lerp_px(y, y_axis.lo, y_axis.hi, area.height());
    let mut last_label_right = i64::MIN;
    for &t in &x_axis.ticks {
        let px = map_x(t);
        c.vline(px, area.top, area.bottom, GRID);
        c.vline(px, area.bottom, area.bottom + 4, AXIS);
        let label = format_tick(t, x_axis.step);
        let w = text_width(&label, 1);
        let lx = px - w / 2;
        if lx > last_label_right + 6 {
            c.text(lx, area.bottom + 9, &label, 1, TEXT);
            last_label_right = lx + w;
        }
    }
    for &t in &y_axis.ticks {
        let py = map_y(t);
        c.hline(area.left, area.right, py, GRID);
        c.hline(area.left - 4, area.left, py, AXIS);
        let label = format_tick(t, y_axis.step);
        let w = text_width(&label, 1);
        c.text(area.left - 8 - w, py - GLYPH / 2, &label, 1, TEXT);
    }
    c.rect_outline(area, AXIS);

    // Series.
    for (i, s) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let n_finite = s.points.iter().filter(|p| finite(p)).count();
        let mut prev: Option<(i64, i64)> = None;
        for (j, p) in s.points.iter().enumerate() {
            if !finite(p) {
                prev = None;
                continue;
            }
            let cur = (map_x(p.0), map_y(p.1));
            if let Some(q) = prev {
                c.line(q.0, q.1, cur.0, cur.1, color);
            }
            let next_finite = s.points.get(j + 1).is_some_and(finite);
            let isolated = prev.is_none() && !next_finite;
            if isolated {
                c.dot(cur.0, cur.1, 3, color);
            } else if n_finite <= 40 {
                c.dot(cur.0, cur.1, 2, color);
            }
            prev = Some(cur);
        }
    }
    if bounds.is_none() {
        c.text_centered(
            area.center_x(),
            area.center_y() - GLYPH / 2,
            "(no finite points)",
            1,
            MUTED,
        );
    }

    // Legend.
    let legend_left = area.right + 16;
    let legend_right = width as i64 - 8;
    let row_h = 16;
    let max_rows = ((area.height() - 8) / row_h).max(1) as usize;
    let shown = if series.len() > max_rows {
        max_rows.saturating_sub(1)
    } else {
        series.len()
    };
    let name_chars = ((legend_right - legend_left - 40) / GLYPH).max(1) as usize;
    let rows = shown + usize::from(shown < series.len());
    c.fill_rect(
        legend_left,
        area.top,
        legend_right,
        area.top + rows as i64 * row_h + 8,
        WHITE,
    );
    c.rect_outline(
        Rect {
            left: legend_left,
            top: area.top,
            right: legend_right,
            bottom: area.top + rows as i64 * row_h + 8,
        },
        GRID,
    );
    for (i, s) in series.iter().take(shown).enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let y = area.top + 6 + i as i64 * row_h;
        c.line(legend_left + 8, y + 4, legend_left + 28, y + 4, color);
        let name = if s.name.trim().is_empty() {
            format!("series {}", i + 1)
        } else {
            s.name.clone()
        };
        c.text(legend_left + 34, y, &truncate(&name, name_chars), 1, TEXT);
    }
    if shown < series.len() {
        let y = area.top + 6 + shown as i64 * row_h;
        let more = format!("... +{} more", series.len() - shown);
        c.text(
            legend_left + 8,
            y,
            &truncate(&more, name_chars + 3),
            1,
            MUTED,
        );
    }
    Ok(c)
}

const HIST_HEADER: i64 = 52;
const HIST_PANEL_H: i64 = 250;

/// Layout of histogram panels: image size, columns and panel width.
fn hist_layout(n_groups: usize) -> (u32, u32, usize, i64) {
    let cols = n_groups.clamp(1, 3);
    let rows = n_groups.div_ceil(cols).max(1);
    let width: i64 = if cols == 1 { 600 } else { 900 };
    let height = HIST_HEADER + rows as i64 * HIST_PANEL_H + 8;
    (width as u32, height as u32, cols, width / cols as i64)
}

/// Plot area of the histogram panel at grid cell `(row, col)`.
fn hist_plot_area(row: usize, col: usize, panel_w: i64) -> Rect {
    let px0 = col as i64 * panel_w;
    let py0 = HIST_HEADER + row as i64 * HIST_PANEL_H;
    Rect {
        left: px0 + 56,
        top: py0 + 26,
        right: px0 + panel_w - 16,
        bottom: py0 + HIST_PANEL_H - 42,
    }
}

fn render_histogram_panels(title: &str, groups: &[(String, Vec<f32>, Vec<f32>)]) -> Result<Canvas> {
    if groups.is_empty() {
        return Err(Error::InvalidInput(
            "histogram panels need at least one group".into(),
        ));
    }
    if groups.len() > 300 {
        return Err(Error::InvalidInput(format!(
            "{} histogram groups are too many for one image (at most 300)",
            groups.len()
        )));
    }
    let (width, height, cols, panel_w) = hist_layout(groups.len());
    let mut c = Canvas::new(width, height);

    let title_chars = ((width as i64 - 16) / (2 * GLYPH)).max(1) as usize;
    c.text_centered(width as i64 / 2, 8, &truncate(title, title_chars), 2, TEXT);
    // Legend: [green] success   [red] failure, centred under the title.
    let legend_w = 12 + 6 + text_width("success", 1) + 24 + 12 + 6 + text_width("failure", 1);
    let lx = width as i64 / 2 - legend_w / 2;
    let ly = 32;
    c.fill_rect(lx, ly - 2, lx + 11, ly + 9, SUCCESS);
    c.text(lx + 18, ly, "success", 1, TEXT);
    let lx2 = lx + 18 + text_width("success", 1) + 24;
    c.fill_rect(lx2, ly - 2, lx2 + 11, ly + 9, FAILURE);
    c.text(lx2 + 18, ly, "failure", 1, TEXT);

    for (g, (name, succ, fail)) in groups.iter().enumerate() {
        let (row, col) = (g / cols, g % cols);
        let area = hist_plot_area(row, col, panel_w);
        draw_hist_panel(&mut c, area, panel_w, name, succ, fail)?;
    }
    Ok(c)
}

fn draw_hist_panel(
    c: &mut Canvas,
    area: Rect,
    panel_w: i64,
    name: &str,
    succ: &[f32],
    fail: &[f32],
) -> Result<()> {
    let panel_left = area.left - 56;
    let name_chars = ((panel_w - 16) / GLYPH).max(1) as usize;
    c.text_centered(
        panel_left + panel_w / 2,
        area.top - 18,
        &truncate(name, name_chars),
        1,
        TEXT,
    );

    let finite: Vec<f64> = succ
        .iter()
        .chain(fail.iter())
        .filter(|v| v.is_finite())
        .map(|&v| f64::from(v))
        .collect();
    let n_succ = succ.iter().filter(|v| v.is_finite()).count();
    let n_fail = fail.iter().filter(|v| v.is_finite()).count();
    let (lo, hi) = match finite.iter().copied().fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((a, b)) => Some((f64::min(a, v), f64::max(b, v))),
    }) {
        Some((a, b)) => pad_range(a, b),
        None => (0.0, 1.0),
    };
    let bin_of = |v: f64| -> usize {
        let t = (v - lo) / (hi - lo) * HIST_BINS as f64;
        (t.floor().max(0.0) as usize).min(HIST_BINS - 1)
    };
    let mut counts_s = [0usize; HIST_BINS];
    let mut counts_f = [0usize; HIST_BINS];
    for v in succ.iter().filter(|v| v.is_finite()) {
        counts_s[bin_of(f64::from(*v))] += 1;
    }
    for v in fail.iter().filter(|v| v.is_finite()) {
        counts_f[bin_of(f64::from(*v))] += 1;
    }
    let max_count = counts_s
        .iter()
        .chain(counts_f.iter())
        .copied()
        .max()
        .unwrap_or(0)
        .max(1);
    let y_step = nice_step(max_count as f64, 5).max(1.0).round();
    let y_hi = ((max_count as f64 / y_step).ceil() * y_step).max(y_step);
    let map_y = |n: f64| area.bottom - lerp_px(n, 0.0, y_hi, area.height());
    let map_x = |x: f64| area.left + lerp_px(x, lo, hi, area.width());

    // Grid and y ticks (counts).
    let n_yticks = (y_hi / y_step).round() as i64;
    for k in 0..=n_yticks {
        let v = k as f64 * y_step;
        let py = map_y(v);
        c.hline(area.left, area.right, py, GRID);
        c.hline(area.left - 4, area.left, py, AXIS);
        let label = format!("{}", v as u64);
        let w = text_width(&label, 1);
        c.text(area.left - 8 - w, py - GLYPH / 2, &label, 1, TEXT);
    }
    // X ticks inside the value range.
    let (x_ticks, x_step) = inner_ticks(lo, hi, 4);
    let mut last_label_right = i64::MIN;
    for t in x_ticks {
        let px = map_x(t);
        c.vline(px, area.bottom, area.bottom + 4, AXIS);
        let label = format_tick(t, x_step);
        let w = text_width(&label, 1);
        let lx = (px - w / 2).max(panel_left + 2);
        if lx > last_label_right + 6 && lx + w <= panel_left + panel_w - 2 {
            c.text(lx, area.bottom + 8, &label, 1, TEXT);
            last_label_right = lx + w;
        }
    }

    // Bars: success on the left half of each bin, failure on the right half.
    let bin_w = (hi - lo) / HIST_BINS as f64;
    for b in 0..HIST_BINS {
        let x0 = map_x(lo + b as f64 * bin_w);
        let x1 = map_x(lo + (b + 1) as f64 * bin_w);
        let mid = (x0 + x1) / 2;
        let bars = [(counts_s[b], x0 + 1, mid), (counts_f[b], mid, x1 - 1)];
        for (k, &(n, bx0, bx1)) in bars.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let color = if k == 0 { SUCCESS } else { FAILURE };
            let top = map_y(n as f64).min(area.bottom - 1);
            c.fill_rect(bx0, top, bx1.max(bx0), area.bottom, color);
        }
    }
    c.rect_outline(area, AXIS);
    if finite.is_empty() {
        c.text_centered(area.center_x(), area.center_y() - 4, "(no data)", 1, MUTED);
    }
    let counts = format!("n: {n_succ} success, {n_fail} failure");
    c.text_centered(
        panel_left + panel_w / 2,
        area.bottom + 22,
        &truncate(&counts, name_chars),
        1,
        MUTED,
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Axes and ticks
// ---------------------------------------------------------------------------------------------

/// An axis range with its tick values (multiples of `step`).
#[derive(Debug, Clone, PartialEq)]
struct Axis {
    lo: f64,
    hi: f64,
    step: f64,
    ticks: Vec<f64>,
}

/// Widens a degenerate (flat) range so it can be drawn.
fn pad_range(lo: f64, hi: f64) -> (f64, f64) {
    let scale = lo.abs().max(hi.abs());
    if hi - lo <= scale * 1e-12 {
        let pad = if scale > 0.0 { scale * 0.1 } else { 1.0 };
        (lo - pad, hi + pad)
    } else {
        (lo, hi)
    }
}

/// A 1, 2 or 5 times a power of ten step giving about `target` ticks over `span`.
fn nice_step(span: f64, target: usize) -> f64 {
    let raw = span / (target.max(2) - 1) as f64;
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.0 {
        2.0
    } else if norm < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// Axis over the data range `[lo, hi]` (padded when flat) with a 4% margin on both sides,
/// so no data lies on the frame, and nice ticks inside it.
fn data_axis(lo: f64, hi: f64, target: usize) -> Result<Axis> {
    let (lo, hi) = pad_range(lo, hi);
    let margin = (hi - lo) * 0.04;
    let (lo, hi) = (lo - margin, hi + margin);
    if !(hi - lo).is_finite() || hi - lo <= 0.0 {
        return Err(Error::InvalidInput(format!(
            "value range [{lo}, {hi}] cannot be plotted"
        )));
    }
    let (ticks, step) = inner_ticks(lo, hi, target);
    Ok(Axis {
        lo,
        hi,
        step,
        ticks,
    })
}

/// Nice ticks that lie inside `[lo, hi]` and their step.
fn inner_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let step = nice_step(hi - lo, target);
    let first = (lo / step - 1e-9).ceil();
    let mut ticks = Vec::new();
    for i in 0..=50 {
        let t = (first + i as f64) * step;
        if t > hi + step * 1e-9 {
            break;
        }
        ticks.push(t);
    }
    (ticks, step)
}

/// Tick label with as many decimals as the step needs (scientific for huge or tiny values).
fn format_tick(v: f64, step: f64) -> String {
    if v.abs() < step.abs() * 1e-6 {
        return "0".into();
    }
    let mag = v.abs().max(step.abs());
    if mag >= 1e6 || step.abs() < 1e-4 {
        return format!("{v:.2e}");
    }
    let decimals = (-(step.abs().log10() + 1e-9).floor()).max(0.0) as usize;
    format!("{v:.decimals$}")
}

/// Pixel offset of `v` within `[lo, hi]` mapped onto `[0, len]`.
fn lerp_px(v: f64, lo: f64, hi: f64, len: i64) -> i64 {
    let t = ((v - lo) / (hi - lo)).clamp(0.0, 1.0);
    (t * len as f64).round() as i64
}

/// At most `max_chars` characters, ending in "..." when cut.
fn truncate(s: &str, max_chars: usize) -> String {
    let n = s.chars().count();
    if n <= max_chars {
        return s.to_string();
    }
    if max_chars <= 3 {
        return s.chars().take(max_chars).collect();
    }
    let mut out: String = s.chars().take(max_chars - 3).collect();
    out.push_str("...");
    out
}

fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * GLYPH * scale
}

/// Glyph of `ch` (unknown characters as '?', control characters as blanks).
fn glyph(ch: char) -> [u8; 8] {
    if ch.is_control() {
        return [0; 8];
    }
    BASIC_FONTS
        .get(ch)
        .or_else(|| BASIC_FONTS.get('?'))
        .unwrap_or([0; 8])
}

// ---------------------------------------------------------------------------------------------
// Raster canvas
// ---------------------------------------------------------------------------------------------

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Self {
        Canvas {
            img: RgbImage::from_pixel(width, height, Rgb(WHITE)),
        }
    }

    fn put(&mut self, x: i64, y: i64, color: Color) {
        if x >= 0 && y >= 0 && x < i64::from(self.img.width()) && y < i64::from(self.img.height()) {
            self.img.put_pixel(x as u32, y as u32, Rgb(color));
        }
    }

    /// Fills the inclusive rectangle spanned by the two corners (clipped to the image).
    fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Color) {
        let (w, h) = (i64::from(self.img.width()), i64::from(self.img.height()));
        let (xa, xb) = (x0.min(x1).max(0), x0.max(x1).min(w - 1));
        let (ya, yb) = (y0.min(y1).max(0), y0.max(y1).min(h - 1));
        for y in ya..=yb {
            for x in xa..=xb {
                self.img.put_pixel(x as u32, y as u32, Rgb(color));
            }
        }
    }

    fn hline(&mut self, x0: i64, x1: i64, y: i64, color: Color) {
        self.fill_rect(x0, y, x1, y, color);
    }

    fn vline(&mut self, x: i64, y0: i64, y1: i64, color: Color) {
        self.fill_rect(x, y0, x, y1, color);
    }

    fn rect_outline(&mut self, r: Rect, color: Color) {
        self.hline(r.left, r.right, r.top, color);
        self.hline(r.left, r.right, r.bottom, color);
        self.vline(r.left, r.top, r.bottom, color);
        self.vline(r.right, r.top, r.bottom, color);
    }

    /// Bresenham line drawn with a 2 x 2 pixel brush.
    fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Color) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.fill_rect(x, y, x + 1, y + 1, color);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Filled disc of radius `r`.
    fn dot(&mut self, cx: i64, cy: i64, r: i64, color: Color) {
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r + r {
                    self.put(cx + dx, cy + dy, color);
                }
            }
        }
    }

    /// Text with its top-left corner at `(x, y)`, each font pixel drawn `scale` x `scale`.
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, color: Color) {
        let scale = scale.max(1);
        for (i, ch) in s.chars().enumerate() {
            let gx0 = x + i as i64 * GLYPH * scale;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        let px = gx0 + col as i64 * scale;
                        let py = y + row as i64 * scale;
                        self.fill_rect(px, py, px + scale - 1, py + scale - 1, color);
                    }
                }
            }
        }
    }

    /// Text horizontally centred on `cx`, top at `y`.
    fn text_centered(&mut self, cx: i64, y: i64, s: &str, scale: i64, color: Color) {
        let w = text_width(s, scale);
        self.text(cx - w / 2, y, s, scale, color);
    }

    /// Text rotated 90 degrees counter-clockwise (reading bottom to top); `(x, y_bottom)` is
    /// the bottom-left corner of the first character.
    fn text_vertical(&mut self, x: i64, y_bottom: i64, s: &str, color: Color) {
        for (i, ch) in s.chars().enumerate() {
            let base = y_bottom - i as i64 * GLYPH;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.put(x + row as i64, base - col as i64, color);
                    }
                }
            }
        }
    }
}

/// Encodes `img` as PNG and writes it atomically (`.png.part` sibling, then rename).
fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))?;
    let part = path.with_extension("png.part");
    std::fs::write(&part, &buf).map_err(|e| Error::io(&part, e))?;
    std::fs::rename(&part, path).map_err(|e| {
        let _ = std::fs::remove_file(&part);
        Error::io(path, e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_dark(p: &Rgb<u8>) -> bool {
        p.0.iter().all(|&v| v < 80)
    }

    fn count_in(img: &RgbImage, r: Rect, pred: impl Fn(&Rgb<u8>) -> bool) -> usize {
        let mut n = 0;
        for y in r.top.max(0)..=r.bottom.min(img.height() as i64 - 1) {
            for x in r.left.max(0)..=r.right.min(img.width() as i64 - 1) {
                if pred(img.get_pixel(x as u32, y as u32)) {
                    n += 1;
                }
            }
        }
        n
    }

    fn load(path: &Path) -> RgbImage {
        image::open(path).expect("decodable png").to_rgb8()
    }

    fn is_green(p: &Rgb<u8>) -> bool {
        let [r, g, b] = p.0;
        g as i32 > r as i32 + 60 && g as i32 > b as i32 + 60
    }

    fn is_red(p: &Rgb<u8>) -> bool {
        let [r, g, b] = p.0;
        r as i32 > g as i32 + 80 && r as i32 > b as i32 + 80
    }

    #[test]
    fn line_chart_draws_every_series_in_its_colour() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        let series: Vec<Series> = (0..4)
            .map(|k| Series {
                name: format!("run {k}"),
                points: (0..200)
                    .map(|i| {
                        (
                            i as f64,
                            (i as f64 * 0.05 + k as f64).sin() * (k + 1) as f64,
                        )
                    })
                    .collect(),
            })
            .collect();
        line_chart(&path, "Training loss", "step", "loss", &series).unwrap();
        assert!(!path.with_extension("png.part").exists());
        let img = load(&path);
        assert_eq!((img.width(), img.height()), (900, 540));
        let area = line_plot_area(900, 540);
        let inner = Rect {
            left: area.left + 1,
            top: area.top + 1,
            right: area.right - 1,
            bottom: area.bottom - 1,
        };
        for (k, &col) in PALETTE.iter().enumerate().take(series.len()) {
            let n = count_in(&img, inner, |p| p.0 == col);
            assert!(n > 50, "series {k} colour {col:?}: {n} pixels in plot area");
        }
        // Title band has dark text pixels.
        let band = Rect {
            left: 0,
            top: 0,
            right: 899,
            bottom: 36,
        };
        assert!(count_in(&img, band, is_dark) > 100);
    }

    #[test]
    fn line_chart_handles_flat_series_single_point_and_nan() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.png");
        let series = vec![
            Series {
                name: "flat".into(),
                points: (0..10).map(|i| (i as f64, 3.0)).collect(),
            },
            Series {
                name: "holes".into(),
                points: vec![
                    (0.0, 1.0),
                    (1.0, f64::NAN),
                    (2.0, 2.0),
                    (f64::INFINITY, 5.0),
                    (3.0, 2.5),
                    (4.0, f64::NEG_INFINITY),
                ],
            },
            Series {
                name: "single".into(),
                points: vec![(1.5, 2.8)],
            },
        ];
        line_chart(&path, "flat", "x", "y", &series).unwrap();
        let img = load(&path);
        assert_eq!((img.width(), img.height()), (900, 540));
        let area = line_plot_area(900, 540);
        for (k, &col) in PALETTE.iter().enumerate().take(series.len()) {
            assert!(count_in(&img, area, |p| p.0 == col) > 5, "series {k}");
        }

        // Only one flat point, and a series of nothing but NaN.
        let only = vec![
            Series {
                name: "one".into(),
                points: vec![(0.0, 0.0)],
            },
            Series {
                name: "nan".into(),
                points: vec![(f64::NAN, f64::NAN)],
            },
        ];
        line_chart(&path, "one", "x", "y", &only).unwrap();
        assert!(count_in(&load(&path), area, |p| p.0 == PALETTE[0]) > 5);
        let none = vec![Series {
            name: "nan".into(),
            points: vec![(f64::NAN, 1.0)],
        }];
        line_chart(&path, "nothing", "x", "y", &none).unwrap();
        assert_eq!(load(&path).width(), 900);
    }

    #[test]
    fn empty_input_is_invalid() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("empty.png");
        assert!(matches!(
            line_chart(&path, "t", "x", "y", &[]),
            Err(Error::InvalidInput(_))
        ));
        assert!(matches!(
            histogram_panels(&path, "t", &[]),
            Err(Error::InvalidInput(_))
        ));
        assert!(!path.exists());
    }

    #[test]
    fn histogram_panels_draw_green_and_red_bars() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hist.png");
        let succ: Vec<f32> = (0..100).map(|i| 0.5 + (i as f32 / 100.0) * 0.5).collect();
        let fail: Vec<f32> = (0..60).map(|i| (i as f32 / 60.0) * 0.6).collect();
        let groups = vec![
            (
                "pick up the red block".to_string(),
                succ.clone(),
                fail.clone(),
            ),
            (
                "a very long task name that will certainly not fit into the panel title"
                    .to_string(),
                vec![1.0, 1.0, f32::NAN],
                vec![1.0],
            ),
        ];
        histogram_panels(&path, "Reward by outcome", &groups).unwrap();
        assert!(!path.with_extension("png.part").exists());
        let img = load(&path);
        let (w, h, cols, panel_w) = hist_layout(2);
        assert_eq!((img.width(), img.height()), (w, h));
        for g in 0..2 {
            let area = hist_plot_area(g / cols, g % cols, panel_w);
            assert!(count_in(&img, area, is_green) > 20, "green in panel {g}");
            assert!(count_in(&img, area, is_red) > 20, "red in panel {g}");
        }

        // Empty groups and more than three groups still render.
        let many: Vec<_> = (0..5)
            .map(|i| {
                (
                    format!("g{i}"),
                    if i == 0 { vec![] } else { succ.clone() },
                    vec![],
                )
            })
            .collect();
        histogram_panels(&path, "many", &many).unwrap();
        let img = load(&path);
        let (w, h, _, _) = hist_layout(5);
        assert_eq!((img.width(), img.height()), (w, h));
    }

    #[test]
    fn text_puts_dark_pixels_where_drawn() {
        let mut c = Canvas::new(200, 60);
        c.text(10, 10, "Title ~é", 2, TEXT);
        let img = &c.img;
        let drawn = Rect {
            left: 10,
            top: 10,
            right: 10 + text_width("Title ~é", 2),
            bottom: 26,
        };
        assert!(count_in(img, drawn, is_dark) > 50);
        let total = count_in(
            img,
            Rect {
                left: 0,
                top: 0,
                right: 199,
                bottom: 59,
            },
            is_dark,
        );
        assert_eq!(
            total,
            count_in(img, drawn, is_dark),
            "no ink outside the text box"
        );
    }

    #[test]
    fn ticks_are_nice() {
        let a = data_axis(0.0, 1.0, 5).unwrap();
        assert!(a.lo < 0.0 && a.hi > 1.0);
        assert_eq!(a.step, 0.2);
        assert_eq!(a.ticks.len(), 6);
        assert_eq!(format_tick(a.ticks[0], a.step), "0");
        assert_eq!(format_tick(a.ticks[1], a.step), "0.2");
        assert_eq!(format_tick(a.ticks[5], a.step), "1.0");
        let b = data_axis(3.0, 3.0, 5).unwrap();
        assert!(b.lo < 3.0 && b.hi > 3.0 && !b.ticks.is_empty());
        assert!(data_axis(-f64::MAX, f64::MAX, 5).is_err());
        assert_eq!(format_tick(1500.0, 500.0), "1500");
        assert_eq!(format_tick(2.0e7, 1.0e7), "2.00e7");
        assert_eq!(truncate("abcdefgh", 6), "abc...");
    }
}
