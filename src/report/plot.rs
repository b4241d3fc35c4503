//! Chart primitives the figure families share: line, scatter, grouped-bar and heatmap charts,
//! drawn with plotters into an RGB buffer and encoded as PNG by the `png` crate.
//!
//! Byte-determinism: plotters rasterises with ab_glyph and the DejaVu Sans font embedded in
//! the binary (never a system font), and the PNG carries no time or text chunks, so the same
//! data gives the same file on every machine and every run.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontStyle;
use std::sync::OnceLock;

/// A chart that could not be drawn or encoded.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct PlotError(pub String);

pub(crate) type Result<T> = std::result::Result<T, PlotError>;

fn pe<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError(e.to_string())
}

/// The one font family every text uses.
pub(crate) const FONT: &str = "sans-serif";

/// Registers the embedded DejaVu Sans as [`FONT`] (once per process). plotters' ab_glyph
/// backend finds fonts only by registered name; without one, drawing text fails.
pub(crate) fn register_font() -> Result<()> {
    static LOADED: OnceLock<bool> = OnceLock::new();
    let loaded = *LOADED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    if loaded {
        Ok(())
    } else {
        Err(PlotError(
            "the embedded DejaVu Sans font did not load".into(),
        ))
    }
}

/// Grid lines: faint, so the data stands out (the minor lines fainter still).
const GRID: RGBColor = RGBColor(226, 226, 226);
const LIGHT_GRID: RGBColor = RGBColor(244, 244, 244);

/// Chart size, pixels.
pub(crate) const WIDTH: u32 = 760;
pub(crate) const HEIGHT: u32 = 440;

/// A colour-blind-safe palette (Okabe and Ito), cycled by series index.
pub(crate) fn colour(i: usize) -> RGBColor {
    const P: [(u8, u8, u8); 8] = [
        (0, 114, 178),
        (230, 159, 0),
        (0, 158, 115),
        (204, 121, 167),
        (86, 180, 233),
        (213, 94, 0),
        (240, 228, 66),
        (0, 0, 0),
    ];
    let (r, g, b) = P[i % P.len()];
    RGBColor(r, g, b)
}

/// Encodes an RGB8 buffer as PNG (no ancillary chunks).
pub(crate) fn encode(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(pe)?;
    writer.write_image_data(rgb).map_err(pe)?;
    writer.finish().map_err(pe)?;
    Ok(out)
}

/// Draws with `draw` on a white `width` x `height` canvas and returns the PNG.
pub(crate) fn canvas(
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<()>,
) -> Result<Vec<u8>> {
    register_font()?;
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root)?;
        root.present().map_err(pe)?;
    }
    encode(&buf, width, height)
}

/// Titles of a chart.
#[derive(Debug, Clone, Default)]
pub(crate) struct Axes {
    pub title: String,
    pub x: String,
    pub y: String,
    /// Fixed y range; None: fitted to the data.
    pub y_range: Option<(f64, f64)>,
    /// Names for the whole-number y values 0, 1, ... (e.g. action names); empty: numbers.
    pub y_names: Vec<String>,
}

/// One named series of points.
#[derive(Debug, Clone)]
pub(crate) struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// `[lo, hi]` of the values with 5% padding, widened when empty or flat.
pub(crate) fn fit_range(values: impl IntoIterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.into_iter().filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        let pad = if lo.abs() > 1e-12 {
            lo.abs() * 0.1
        } else {
            1.0
        };
        return (lo - pad, hi + pad);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

fn caption_style() -> TextStyle<'static> {
    (FONT, 18).into_font().color(&BLACK)
}

fn label_style() -> TextStyle<'static> {
    (FONT, 13).into_font().color(&BLACK)
}

fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    at: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 12))
        .position(at)
        .draw()
        .map_err(pe)
}

/// The legend corner over the fewest data points (of the four, upper right first on ties),
/// so the legend hides as little as possible.
fn emptiest_corner(points: &[(f64, f64)], xs: (f64, f64), ys: (f64, f64)) -> SeriesLabelPosition {
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let share = |v: f64, (lo, hi): (f64, f64)| if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
    let mut best = (usize::MAX, SeriesLabelPosition::UpperRight);
    for (pos, right, upper) in corners {
        let n = points
            .iter()
            .filter(|(x, y)| {
                let (fx, fy) = (share(*x, xs), share(*y, ys));
                (if right { fx > 0.55 } else { fx < 0.45 })
                    && (if upper { fy > 0.6 } else { fy < 0.4 })
            })
            .count();
        if n < best.0 {
            best = (n, pos);
        }
    }
    best.1
}

/// Lines through each series' points (in x order as given); `steps` draws a staircase.
pub(crate) fn line_chart(axes: &Axes, series: &[Series], steps: bool) -> Result<Vec<u8>> {
    let xs = fit_range(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let ys = axes
        .y_range
        .unwrap_or_else(|| fit_range(series.iter().flat_map(|s| s.points.iter().map(|p| p.1))));
    canvas(WIDTH, HEIGHT, |root| {
        root.fill(&WHITE).map_err(pe)?;
        let mut chart = ChartBuilder::on(root)
            .caption(&axes.title, caption_style())
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(if axes.y_names.is_empty() { 60 } else { 100 })
            .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
            .map_err(pe)?;
        let names = &axes.y_names;
        let y_fmt = |y: &f64| y_tick(names, *y);
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(LIGHT_GRID)
            .bold_line_style(GRID)
            .x_desc(&axes.x)
            .y_desc(&axes.y)
            .label_style(label_style())
            .axis_desc_style(label_style());
        if !names.is_empty() {
            mesh.y_labels(names.len() * 2 + 1).y_label_formatter(&y_fmt);
        }
        mesh.draw().map_err(pe)?;
        for (i, s) in series.iter().enumerate() {
            let c = colour(i);
            let pts: Vec<(f64, f64)> = if steps {
                staircase(&s.points)
            } else {
                s.points.clone()
            };
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(pe)?
                .label(s.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
            // Few points (an evaluation every few episodes, or just one): mark each, so that
            // a single point still shows.
            if !steps && s.points.len() <= 40 {
                chart
                    .draw_series(s.points.iter().map(move |&p| Circle::new(p, 3, c.filled())))
                    .map_err(pe)?;
            }
        }
        if series.len() > 1 || series.iter().any(|s| !s.name.is_empty()) {
            let all: Vec<(f64, f64)> = series
                .iter()
                .flat_map(|s| s.points.iter().copied())
                .collect();
            legend(&mut chart, emptiest_corner(&all, xs, ys))?;
        }
        Ok(())
    })
}

/// A y tick's text: the name of the whole-number value `y`, blank between them.
fn y_tick(names: &[String], y: f64) -> String {
    let i = y.round();
    if (y - i).abs() < 1e-6 && i >= 0.0 {
        names.get(i as usize).cloned().unwrap_or_default()
    } else {
        String::new()
    }
}

/// The outline of a histogram of `bins` bins of `width` from `lo`, bin `b` of height
/// `height(b)`: up from 0 at the first edge, across each bin, down to 0 at the last edge.
pub(crate) fn histogram_outline(
    lo: f64,
    width: f64,
    bins: usize,
    height: impl Fn(usize) -> f64,
) -> Vec<(f64, f64)> {
    let mut out = vec![(lo, 0.0)];
    for b in 0..bins {
        let h = height(b);
        out.push((lo + b as f64 * width, h));
        out.push((lo + (b + 1) as f64 * width, h));
    }
    out.push((lo + bins as f64 * width, 0.0));
    out
}

fn staircase(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(points.len() * 2);
    for (i, &(x, y)) in points.iter().enumerate() {
        if i > 0 {
            out.push((x, points[i - 1].1));
        }
        out.push((x, y));
    }
    out
}

/// Points of each group as dots of the group's colour.
pub(crate) fn scatter(axes: &Axes, groups: &[Series]) -> Result<Vec<u8>> {
    let xs = fit_range(groups.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let ys = fit_range(groups.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    canvas(WIDTH, HEIGHT, |root| {
        root.fill(&WHITE).map_err(pe)?;
        let mut chart = ChartBuilder::on(root)
            .caption(&axes.title, caption_style())
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
            .map_err(pe)?;
        chart
            .configure_mesh()
            .light_line_style(LIGHT_GRID)
            .bold_line_style(GRID)
            .x_desc(&axes.x)
            .y_desc(&axes.y)
            .label_style(label_style())
            .axis_desc_style(label_style())
            .draw()
            .map_err(pe)?;
        for (i, g) in groups.iter().enumerate() {
            let c = colour(i);
            chart
                .draw_series(
                    g.points
                        .iter()
                        .map(move |&p| Circle::new(p, 3, c.mix(0.7).filled())),
                )
                .map_err(pe)?
                .label(g.name.clone())
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
        let all: Vec<(f64, f64)> = groups
            .iter()
            .flat_map(|g| g.points.iter().copied())
            .collect();
        legend(&mut chart, emptiest_corner(&all, xs, ys))
    })
}

/// Grouped bars: one group per category, one bar per series within it; a missing value
/// (None) leaves a gap. Values are printed above their bars.
pub(crate) fn bars(
    axes: &Axes,
    categories: &[String],
    series: &[(String, Vec<Option<f64>>)],
) -> Result<Vec<u8>> {
    let ys = axes.y_range.unwrap_or_else(|| {
        let hi = series
            .iter()
            .flat_map(|s| s.1.iter().flatten().copied())
            .fold(0.0f64, f64::max);
        (0.0, if hi > 0.0 { hi * 1.15 } else { 1.0 })
    });
    let n = categories.len().max(1) as f64;
    let k = series.len().max(1) as f64;
    canvas(WIDTH, HEIGHT, |root| {
        root.fill(&WHITE).map_err(pe)?;
        let names = categories.to_vec();
        let fmt = move |x: &f64| {
            let i = x.floor();
            if (x - i - 0.5).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        let mut chart = ChartBuilder::on(root)
            .caption(&axes.title, caption_style())
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n, ys.0..ys.1)
            .map_err(pe)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(LIGHT_GRID)
            .bold_line_style(GRID)
            .x_labels(categories.len() * 2 + 1)
            .x_label_formatter(&|x| fmt(x))
            .x_desc(&axes.x)
            .y_desc(&axes.y)
            .label_style(label_style())
            .axis_desc_style(label_style())
            .draw()
            .map_err(pe)?;
        let width = 0.8 / k;
        for (j, (name, values)) in series.iter().enumerate() {
            let c = colour(j);
            let rects = values.iter().enumerate().filter_map(move |(i, v)| {
                v.map(|v| {
                    let x0 = i as f64 + 0.1 + j as f64 * width;
                    Rectangle::new([(x0, 0.0), (x0 + width * 0.92, v)], c.filled())
                })
            });
            chart
                .draw_series(rects)
                .map_err(pe)?
                .label(name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
            let texts = values.iter().enumerate().filter_map(move |(i, v)| {
                v.map(|v| {
                    let x = i as f64 + 0.1 + (j as f64 + 0.46) * width;
                    Text::new(
                        if v.fract() == 0.0 {
                            format!("{v:.0}")
                        } else {
                            format!("{v:.2}")
                        },
                        (x, v),
                        (FONT, 10)
                            .into_font()
                            .color(&BLACK)
                            .pos(Pos::new(HPos::Center, VPos::Bottom)),
                    )
                })
            });
            chart.draw_series(texts).map_err(pe)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)
    })
}

/// One panel of a heatmap figure: `values[row][column]`, rows drawn top to bottom.
#[derive(Debug, Clone)]
pub(crate) struct HeatPanel {
    pub title: String,
    pub x: String,
    pub y: String,
    pub columns: Vec<String>,
    pub rows: Vec<String>,
    pub values: Vec<Vec<Option<f64>>>,
    /// Print each cell's value in it.
    pub annotate: bool,
}

/// White to blue through the value's position in `[lo, hi]`; grey for a missing cell.
fn shade(v: Option<f64>, lo: f64, hi: f64) -> RGBColor {
    let Some(v) = v.filter(|v| v.is_finite()) else {
        return RGBColor(220, 220, 220);
    };
    let t = if hi > lo {
        ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let mix = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * t).round() as u8;
    RGBColor(mix(247, 8), mix(251, 48), mix(255, 107))
}

/// Blue (negative) through white (0) to red (positive), by the value's position in
/// `[-reach, reach]`; grey for a missing cell.
fn diverge(v: Option<f64>, reach: f64) -> RGBColor {
    let Some(v) = v.filter(|v| v.is_finite()) else {
        return RGBColor(220, 220, 220);
    };
    let t = if reach > 0.0 {
        (v / reach).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let mix = |a: u8, b: u8, t: f64| (a as f64 + (b as f64 - a as f64) * t).round() as u8;
    let white = (247, 247, 247);
    let end = if t < 0.0 {
        (33, 102, 172)
    } else {
        (178, 24, 43)
    };
    let t = t.abs();
    RGBColor(
        mix(white.0, end.0, t),
        mix(white.1, end.1, t),
        mix(white.2, end.2, t),
    )
}

/// How a heatmap maps values to colours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ColourScale {
    /// White to blue from the smallest value to the largest (counts, means).
    Sequential,
    /// Blue-white-red, symmetric about 0 (signed values such as advantages).
    Diverging,
}

/// Heatmap panels side by side under one title, sharing one colour scale (so panels compare).
pub(crate) fn heatmaps(
    title: &str,
    panels: &[HeatPanel],
    width: u32,
    height: u32,
) -> Result<Vec<u8>> {
    heatmaps_scaled(title, panels, width, height, ColourScale::Sequential)
}

/// [`heatmaps`] with a chosen colour scale.
pub(crate) fn heatmaps_scaled(
    title: &str,
    panels: &[HeatPanel],
    width: u32,
    height: u32,
    scale: ColourScale,
) -> Result<Vec<u8>> {
    let all = panels
        .iter()
        .flat_map(|p| p.values.iter().flatten().flatten().copied())
        .filter(|v| v.is_finite());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let (lo, hi) = match scale {
        ColourScale::Sequential => (lo, hi),
        // Symmetric about 0, so white is 0 on every panel.
        ColourScale::Diverging => {
            let reach = lo.abs().max(hi.abs());
            (-reach, reach)
        }
    };
    canvas(width, height, |root| {
        root.fill(&WHITE).map_err(pe)?;
        let body = root.titled(title, caption_style()).map_err(pe)?;
        let areas = body.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            heat_panel(area, panel, lo, hi, scale)?;
        }
        Ok(())
    })
}

fn heat_panel(
    area: &DrawingArea<BitMapBackend, Shift>,
    p: &HeatPanel,
    lo: f64,
    hi: f64,
    scale: ColourScale,
) -> Result<()> {
    let colour_of = |v: Option<f64>| match scale {
        ColourScale::Sequential => shade(v, lo, hi),
        ColourScale::Diverging => diverge(v, hi),
    };
    let (nc, nr) = (p.columns.len().max(1) as f64, p.rows.len().max(1) as f64);
    let cols = p.columns.clone();
    let rows = p.rows.clone();
    let xfmt = move |x: &f64| tick_name(&cols, *x);
    // Row 0 at the top: y runs from nr (bottom) down to 0 (top).
    let yfmt = move |y: &f64| tick_name(&rows, nr - *y);
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (FONT, 14).into_font())
        .margin(8)
        .x_label_area_size(40)
        .y_label_area_size(if p.rows.iter().any(|r| r.len() > 6) {
            90
        } else {
            50
        })
        .build_cartesian_2d(0.0..nc, 0.0..nr)
        .map_err(pe)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(p.columns.len() * 2 + 1)
        .y_labels(p.rows.len() * 2 + 1)
        .x_label_formatter(&xfmt)
        .y_label_formatter(&yfmt)
        .x_desc(&p.x)
        .y_desc(&p.y)
        .label_style((FONT, 11).into_font())
        .axis_desc_style((FONT, 12).into_font())
        .draw()
        .map_err(pe)?;
    for (r, row) in p.values.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let (x0, y1) = (c as f64, nr - r as f64);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, y1 - 1.0), (x0 + 1.0, y1)],
                    colour_of(*v).filled(),
                )))
                .map_err(pe)?;
            if p.annotate {
                if let Some(v) = v {
                    let dark = match scale {
                        ColourScale::Sequential => hi > lo && (v - lo) / (hi - lo) > 0.55,
                        ColourScale::Diverging => hi > 0.0 && v.abs() / hi > 0.55,
                    };
                    let ink = if dark { WHITE } else { BLACK };
                    let text = if v.fract() == 0.0 && v.abs() < 1e9 {
                        format!("{v:.0}")
                    } else {
                        format!("{v:.2}")
                    };
                    chart
                        .draw_series(std::iter::once(Text::new(
                            text,
                            (x0 + 0.5, y1 - 0.5),
                            (FONT, 12)
                                .into_font()
                                .color(&ink)
                                .pos(Pos::new(HPos::Center, VPos::Center)),
                        )))
                        .map_err(pe)?;
                }
            }
        }
    }
    Ok(())
}

/// The name of the cell whose centre is at `x` (cells are unit wide from 0), else "".
fn tick_name(names: &[String], x: f64) -> String {
    let i = x.floor();
    if (x - i - 0.5).abs() < 1e-6 && i >= 0.0 {
        names.get(i as usize).cloned().unwrap_or_default()
    } else {
        String::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    #[test]
    fn charts_are_deterministic_pngs_with_ink() {
        let axes = Axes {
            title: "Reward per episode".into(),
            x: "episode".into(),
            y: "reward, mm".into(),
            y_range: None,
            y_names: Vec::new(),
        };
        let s = vec![Series {
            name: "dqn".into(),
            points: (0..20).map(|i| (i as f64, (i as f64).sin())).collect(),
        }];
        let a = line_chart(&axes, &s, false).unwrap();
        let b = line_chart(&axes, &s, false).unwrap();
        assert_eq!(a, b);
        let (w, h, px) = decode(&a);
        assert_eq!((w, h), (WIDTH, HEIGHT));
        // Something other than the white background was drawn, in the series' colour too.
        let c = colour(0);
        assert!(px.chunks(3).any(|p| p == [c.0, c.1, c.2]));
        assert!(
            px.chunks(3)
                .filter(|p| p[0] < 80 && p[1] < 80 && p[2] < 80)
                .count()
                > 100
        );
        // A different series gives a different picture.
        let other = vec![Series {
            name: "dqn".into(),
            points: (0..20).map(|i| (i as f64, (i as f64).cos())).collect(),
        }];
        assert_ne!(line_chart(&axes, &other, false).unwrap(), a);
    }

    #[test]
    fn bars_and_heatmaps_draw() {
        let axes = Axes {
            title: "Metrics".into(),
            y_range: Some((0.0, 1.1)),
            ..Axes::default()
        };
        let cats = vec!["accuracy".to_string(), "F1".to_string()];
        let series = vec![
            ("ours".to_string(), vec![Some(0.9), None]),
            ("paper".to_string(), vec![Some(0.95), Some(0.96)]),
        ];
        let png = bars(&axes, &cats, &series).unwrap();
        assert_eq!(decode(&png).0, WIDTH);
        let panel = HeatPanel {
            title: "confusion".into(),
            x: "chosen".into(),
            y: "label".into(),
            columns: vec!["a".into(), "b".into()],
            rows: vec!["a".into(), "b".into()],
            values: vec![vec![Some(5.0), Some(1.0)], vec![None, Some(7.0)]],
            annotate: true,
        };
        let png = heatmaps("Confusion", &[panel], 400, 400).unwrap();
        assert_eq!(decode(&png).1, 400);
    }

    #[test]
    fn legend_goes_where_the_data_is_not() {
        let rising: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64)).collect();
        assert_eq!(
            emptiest_corner(&rising, (0.0, 9.0), (0.0, 9.0)),
            SeriesLabelPosition::UpperLeft
        );
        let falling: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 9.0 - i as f64)).collect();
        assert_eq!(
            emptiest_corner(&falling, (0.0, 9.0), (0.0, 9.0)),
            SeriesLabelPosition::UpperRight
        );
    }

    #[test]
    fn ranges_and_shades() {
        assert_eq!(fit_range([]), (0.0, 1.0));
        let (lo, hi) = fit_range([2.0, 2.0]);
        assert!(lo < 2.0 && hi > 2.0);
        let (lo, hi) = fit_range([0.0, 10.0, f64::NAN]);
        assert!((lo + 0.5).abs() < 1e-12 && (hi - 10.5).abs() < 1e-12);
        assert_eq!(shade(None, 0.0, 1.0), RGBColor(220, 220, 220));
        assert_eq!(shade(Some(0.0), 0.0, 1.0), RGBColor(247, 251, 255));
        assert_eq!(shade(Some(1.0), 0.0, 1.0), RGBColor(8, 48, 107));
        assert_eq!(
            staircase(&[(0.0, 1.0), (1.0, 2.0)]),
            vec![(0.0, 1.0), (1.0, 1.0), (1.0, 2.0)]
        );
    }
}
