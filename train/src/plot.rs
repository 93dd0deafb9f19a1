//! PNG charts for people who would rather look than read numbers: line charts (training
//! curves) and success/failure histogram panels (reward distributions per task). Drawn with
//! `plotters` into an RGB buffer, text in DejaVu Sans embedded in the binary (the `dejavu`
//! crate: no font files on disk, no fontconfig), saved with the `image` crate. Files are
//! written atomically (a `.png.part` sibling is written first and renamed into place). This is
//! the Rust side's one plotting module; the Python side's is `adapt2reward_sim/plots.py`.

use std::ops::Range;
use std::path::Path;
use std::sync::Once;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use adapt2reward::error::{Error, Result};

/// One named line of a [`line_chart`]; points are connected in the given order, and a
/// non-finite point (NaN or infinite coordinate) is skipped and breaks the line.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Size of a [`line_chart`].
pub const LINE_CHART_SIZE: (u32, u32) = (900, 540);
/// Size of one panel of [`histogram_panels`] (the image adds a title band).
pub const PANEL_SIZE: (u32, u32) = (420, 300);
/// Series colours (matplotlib's "tab10").
pub const PALETTE: [RGBColor; 10] = [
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
/// Bars of successes and failures in [`histogram_panels`].
pub const SUCCESS: RGBColor = RGBColor(44, 160, 44);
pub const FAILURE: RGBColor = RGBColor(214, 39, 40);
const GRID: RGBColor = RGBColor(232, 232, 232);
const HIST_BINS: usize = 20;
const PANEL_COLUMNS: usize = 3;
const TITLE_BAND: u32 = 56;
const FONT: &str = "sans-serif";

/// Line chart: title, axis labels, one line per series in distinct colours, a light grid and
/// a legend; [`LINE_CHART_SIZE`] pixels.
///
/// Non-finite points are skipped; a single point or a flat series still renders (the range is
/// padded). Fails with [`Error::InvalidInput`] when `series` is empty or has no finite point.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    if series.is_empty() {
        return Err(Error::InvalidInput("line chart: no series".into()));
    }
    let finite = || {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|(x, y)| x.is_finite() && y.is_finite())
    };
    let xs = padded_range(finite().map(|p| p.0))
        .ok_or_else(|| Error::InvalidInput("line chart: no finite point".into()))?;
    let ys = padded_range(finite().map(|p| p.1))
        .ok_or_else(|| Error::InvalidInput("line chart: no finite point".into()))?;
    render(path, LINE_CHART_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 22))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(xs.clone(), ys.clone())
            .map_err(draw_error)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .light_line_style(GRID)
            .bold_line_style(GRID)
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_error)?;
        for (k, s) in series.iter().enumerate() {
            let colour = PALETTE[k % PALETTE.len()];
            let mut labelled = false;
            // Each segment its own 2-px path: plotters joins a wider polyline's segments with
            // mitres, which spike far past the data at the sharp turns of a noisy curve.
            for run in finite_runs(&s.points) {
                let segments: Vec<PathElement<(f64, f64)>> = if run.len() == 1 {
                    vec![PathElement::new(
                        vec![run[0], run[0]],
                        colour.stroke_width(2),
                    )]
                } else {
                    run.windows(2)
                        .map(|w| PathElement::new(vec![w[0], w[1]], colour.stroke_width(2)))
                        .collect()
                };
                let drawn = chart.draw_series(segments).map_err(draw_error)?;
                if !labelled {
                    drawn.label(s.name.as_str()).legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(3))
                    });
                    labelled = true;
                }
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FONT, 14))
            .draw()
            .map_err(draw_error)
    })
}

/// Histogram panels, one per group `(name, success values, failure values)`, in a grid of up
/// to 3 columns. Each panel bins both sets over the panel's own value range with the same 20
/// bins; success bars (green) and failure bars (red) stand side by side in every bin, counts
/// on the y axis, the group name as panel title, and the chart title with a success/failure
/// legend above the panels. Non-finite values are skipped.
///
/// Fails with [`Error::InvalidInput`] when `groups` is empty.
pub fn histogram_panels(
    path: &Path,
    title: &str,
    groups: &[(String, Vec<f32>, Vec<f32>)],
) -> Result<()> {
    if groups.is_empty() {
        return Err(Error::InvalidInput("histogram panels: no groups".into()));
    }
    let cols = groups.len().min(PANEL_COLUMNS);
    let rows = groups.len().div_ceil(PANEL_COLUMNS);
    let size = (
        PANEL_SIZE.0 * cols as u32,
        PANEL_SIZE.1 * rows as u32 + TITLE_BAND,
    );
    render(path, size, |root| {
        let (band, body) = root.split_vertically(TITLE_BAND);
        band.titled(title, (FONT, 22)).map_err(draw_error)?;
        let legend = [("success", SUCCESS), ("failure", FAILURE)];
        for (i, (name, colour)) in legend.into_iter().enumerate() {
            let x = 14 + 110 * i as i32;
            band.draw(&Rectangle::new([(x, 36), (x + 14, 48)], colour.filled()))
                .map_err(draw_error)?;
            band.draw(&Text::new(name, (x + 20, 34), (FONT, 14)))
                .map_err(draw_error)?;
        }
        let panels = body.split_evenly((rows, cols));
        for ((name, succ, fail), panel) in groups.iter().zip(panels.iter()) {
            histogram_panel(panel, name, succ, fail)?;
        }
        Ok(())
    })
}

/// One panel of [`histogram_panels`].
fn histogram_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    name: &str,
    succ: &[f32],
    fail: &[f32],
) -> Result<()> {
    let values = || succ.iter().chain(fail).map(|&v| v as f64);
    let xs = padded_range(values().filter(|v| v.is_finite())).unwrap_or(0.0..1.0);
    let width = (xs.end - xs.start) / HIST_BINS as f64;
    let counts = |vals: &[f32]| {
        let mut c = [0usize; HIST_BINS];
        for v in vals.iter().map(|&v| v as f64).filter(|v| v.is_finite()) {
            let b = ((v - xs.start) / width).floor() as isize;
            c[b.clamp(0, HIST_BINS as isize - 1) as usize] += 1;
        }
        c
    };
    let (cs, cf) = (counts(succ), counts(fail));
    let top = cs.iter().chain(&cf).copied().max().unwrap_or(0).max(1) as f64 * 1.1;
    let mut chart = ChartBuilder::on(area)
        .caption(name, (FONT, 15))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(xs.clone(), 0.0..top)
        .map_err(draw_error)?;
    chart
        .configure_mesh()
        .light_line_style(GRID)
        .bold_line_style(GRID)
        .x_labels(5)
        .y_labels(5)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style((FONT, 12))
        .draw()
        .map_err(draw_error)?;
    for (counts, colour, half) in [(cs, SUCCESS, 0.0), (cf, FAILURE, 0.5)] {
        chart
            .draw_series(
                counts
                    .iter()
                    .enumerate()
                    .filter(|(_, &n)| n > 0)
                    .map(|(b, &n)| {
                        let x0 = xs.start + (b as f64 + half) * width;
                        Rectangle::new([(x0, 0.0), (x0 + width / 2.0, n as f64)], colour.filled())
                    }),
            )
            .map_err(draw_error)?;
    }
    Ok(())
}

/// The min..max of `values`, padded by 5 % (a flat range by ±0.5); `None` when empty.
fn padded_range(values: impl Iterator<Item = f64>) -> Option<Range<f64>> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if lo > hi {
        return None;
    }
    let pad = if hi - lo > f64::EPSILON * hi.abs().max(1.0) {
        (hi - lo) * 0.05
    } else {
        0.5 * hi.abs().max(1.0)
    };
    Some(lo - pad..hi + pad)
}

/// The runs of consecutive finite points (a non-finite point ends a run).
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    points
        .split(|(x, y)| !(x.is_finite() && y.is_finite()))
        .filter(|r| !r.is_empty())
        .map(<[_]>::to_vec)
        .collect()
}

fn draw_error<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> Error {
    Error::InvalidInput(format!("drawing a chart: {e}"))
}

/// Draws `size` pixels with `draw` on a white canvas and writes them to `path` atomically.
fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<()> {
    static FONTS: Once = Once::new();
    FONTS.call_once(|| {
        // The embedded DejaVu Sans is a valid TrueType file; a failure would leave the text
        // out (plotters reports a missing font as a drawing error below).
        let _ = register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
    let mut buf = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        draw(&root)?;
        root.present().map_err(draw_error)?;
    }
    let img = RgbImage::from_raw(size.0, size.1, buf)
        .ok_or_else(|| Error::InvalidInput("chart buffer size".into()))?;
    write_png(path, &img)
}

fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let part = path.with_extension("png.part");
    img.save_with_format(&part, image::ImageFormat::Png)
        .map_err(|e| Error::io(&part, std::io::Error::other(e)))?;
    std::fs::rename(&part, path).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(path: &Path) -> RgbImage {
        image::open(path).expect("decodable png").to_rgb8()
    }

    fn count(img: &RgbImage, pred: impl Fn(&image::Rgb<u8>) -> bool) -> usize {
        img.pixels().filter(|p| pred(p)).count()
    }

    fn exactly(c: RGBColor) -> impl Fn(&image::Rgb<u8>) -> bool {
        move |p| p.0 == [c.0, c.1, c.2]
    }

    fn is_dark(p: &image::Rgb<u8>) -> bool {
        p.0.iter().all(|&v| v < 80)
    }

    fn sine_series(n: usize) -> Vec<Series> {
        (0..n)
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
            .collect()
    }

    #[test]
    fn line_chart_draws_every_series_in_its_colour_and_text() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        line_chart(&path, "Training loss", "step", "loss", &sine_series(4)).unwrap();
        assert!(!path.with_extension("png.part").exists());
        let img = load(&path);
        assert_eq!((img.width(), img.height()), LINE_CHART_SIZE);
        for (k, &c) in PALETTE.iter().take(4).enumerate() {
            // A line across the plot is hundreds of pixels; the legend swatch alone is 54.
            let n = count(&img, exactly(c));
            assert!(n > 400, "series {k}: {n} pixels of its colour");
        }
        assert_eq!(
            count(&img, exactly(PALETTE[4])),
            0,
            "a fifth colour was drawn"
        );
        // Title, tick labels, axis labels and legend text: dark glyph pixels.
        assert!(count(&img, is_dark) > 500, "no text drawn");
    }

    #[test]
    fn line_chart_handles_flat_series_single_point_and_nan() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd.png");
        let series = vec![
            Series {
                name: "flat".into(),
                points: (0..50).map(|i| (i as f64, 2.0)).collect(),
            },
            Series {
                name: "gappy".into(),
                points: (0..50)
                    .map(|i| (i as f64, if i % 10 == 5 { f64::NAN } else { i as f64 }))
                    .collect(),
            },
            Series {
                name: "one".into(),
                points: vec![(3.0, 1.0)],
            },
        ];
        line_chart(&path, "odd", "x", "y", &series).unwrap();
        let img = load(&path);
        assert!(count(&img, exactly(PALETTE[0])) > 400, "flat line");
        let gaps = count(&img, exactly(PALETTE[1]));
        assert!(gaps > 300, "line with gaps: {gaps}");
        assert_eq!(finite_runs(&series[1].points).len(), 6);
    }

    #[test]
    fn a_noisy_curve_stays_inside_its_plot_area() {
        // A training loss jumping up and down at every step: a mitred 2-px polyline spiked from
        // such turns into the title and the axis labels.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("noisy.png");
        let zigzag = Series {
            name: "loss".into(),
            points: (0..1200u64)
                .map(|i| {
                    // A fixed pseudo-random walk of spikes (an LCG), like a noisy loss.
                    let r = i
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (i as f64, ((r >> 33) % 1000) as f64 / 100.0)
                })
                .collect(),
        };
        line_chart(&path, "noisy", "step", "loss", &[zigzag]).unwrap();
        let img = load(&path);
        let (w, h) = (img.width(), img.height());
        let outside = |y0: u32, y1: u32| {
            let band = image::imageops::crop_imm(&img, 0, y0, w, y1 - y0).to_image();
            count(&band, exactly(PALETTE[0]))
        };
        assert!(
            count(&img, exactly(PALETTE[0])) > 1000,
            "the curve is drawn"
        );
        assert_eq!(outside(0, 40), 0, "curve pixels in the title band");
        assert_eq!(outside(h - 44, h), 0, "curve pixels in the x-axis labels");
    }

    #[test]
    fn empty_input_is_invalid_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("none.png");
        assert!(matches!(
            line_chart(&path, "t", "x", "y", &[]),
            Err(Error::InvalidInput(_))
        ));
        let nan = Series {
            name: "nan".into(),
            points: vec![(f64::NAN, 1.0)],
        };
        assert!(matches!(
            line_chart(&path, "t", "x", "y", &[nan]),
            Err(Error::InvalidInput(_))
        ));
        assert!(matches!(
            histogram_panels(&path, "t", &[]),
            Err(Error::InvalidInput(_))
        ));
        assert!(!path.exists());
    }

    #[test]
    fn histogram_panels_draw_green_and_red_bars_in_every_panel() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hist.png");
        let groups: Vec<(String, Vec<f32>, Vec<f32>)> = (0..4)
            .map(|g| {
                let succ = (0..40).map(|i| 0.6 + 0.01 * (i % 30) as f32).collect();
                let mut fail: Vec<f32> = (0..40).map(|i| 0.1 + 0.01 * (i % 25) as f32).collect();
                fail.push(f32::NAN);
                (format!("train: task {g}"), succ, fail)
            })
            .collect();
        histogram_panels(&path, "reward of successes vs failures", &groups).unwrap();
        assert!(!path.with_extension("png.part").exists());
        let img = load(&path);
        let (w, h) = (PANEL_SIZE.0 * 3, PANEL_SIZE.1 * 2 + TITLE_BAND);
        assert_eq!((img.width(), img.height()), (w, h));
        let panels = [(0, 0), (1, 0), (2, 0), (0, 1)];
        for (g, (c, r)) in panels.into_iter().enumerate() {
            let panel = image::imageops::crop_imm(
                &img,
                c * PANEL_SIZE.0,
                TITLE_BAND + r * PANEL_SIZE.1,
                PANEL_SIZE.0,
                PANEL_SIZE.1,
            )
            .to_image();
            assert!(count(&panel, exactly(SUCCESS)) > 200, "green in panel {g}");
            assert!(count(&panel, exactly(FAILURE)) > 200, "red in panel {g}");
        }
        // The empty sixth cell stays blank.
        let empty = image::imageops::crop_imm(
            &img,
            2 * PANEL_SIZE.0,
            TITLE_BAND + PANEL_SIZE.1,
            PANEL_SIZE.0,
            PANEL_SIZE.1,
        )
        .to_image();
        assert_eq!(count(&empty, |p| p.0 != [255, 255, 255]), 0);
    }

    #[test]
    fn ranges_are_padded() {
        let r = padded_range([0.0, 1.0].into_iter()).unwrap();
        assert!(r.start < 0.0 && r.end > 1.0);
        let flat = padded_range([3.0, 3.0].into_iter()).unwrap();
        assert!(flat.start < 3.0 && flat.end > 3.0);
        assert!(padded_range(std::iter::empty()).is_none());
    }
}
