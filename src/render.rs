//! SVG pictures of a result, drawn with `plotters`' SVG backend.
//!
//! - [`track_map_svg`]: the track edges, the reference (centre) line thin grey, the racing
//!   line coloured by speed `vx_mps` on a continuous blue (slow) → red (fast) scale (the
//!   paper's heat map), the spline's control points and a colour bar in m/s, in metres with
//!   equal scales on both axes.
//! - [`profile_svg`]: speed (m/s) and curvature (rad/m) against distance `s` (m) in two
//!   stacked panels, for one or two lines (reference vs optimized, ours vs another tool's).
//!
//! The backend writes `<text>` elements and leaves the fonts to the viewer, so no system font
//! library is needed (plotters' `ttf` feature is off; its built-in text-size estimate lays the
//! labels out). The map drops polyline vertices closer than one pixel to the previous one
//! kept, so its size follows the picture, not the track's resolution.
//!
//! Inputs are checked first ([`RenderError::Input`]: an [`Error::InvalidInput`] naming the
//! field); a failure inside the drawing library (not expected with an in-memory SVG) is a
//! [`RenderError::Drawing`] naming the picture: a picture that fails to draw is not a solver
//! failure.

use std::error::Error as StdError;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::TrackGeometry;
use crate::solution::Path;

/// Size and title of the track map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapOptions {
    /// Picture width, px (200 to 10000).
    pub width_px: u32,
    /// Picture height, px (200 to 10000).
    pub height_px: u32,
    /// Title above the map.
    pub title: String,
}

impl Default for MapOptions {
    fn default() -> MapOptions {
        MapOptions {
            width_px: 1100,
            height_px: 900,
            title: "racing line".into(),
        }
    }
}

/// Size and title of the speed and curvature profile.
#[derive(Debug, Clone, PartialEq)]
pub struct ProfileOptions {
    /// Picture width, px (200 to 10000).
    pub width_px: u32,
    /// Picture height, px (200 to 10000).
    pub height_px: u32,
    /// Title above the panels.
    pub title: String,
}

impl Default for ProfileOptions {
    fn default() -> ProfileOptions {
        ProfileOptions {
            width_px: 1100,
            height_px: 700,
            title: "speed and curvature".into(),
        }
    }
}

/// Allowed picture sides, px.
const SIDE_PX: std::ops::RangeInclusive<u32> = 200..=10_000;
/// Width of the colour-bar column right of the map, px.
const LEGEND_COLUMN_PX: u32 = 120;
/// Chart margins and axis label areas, px.
const MARGIN_PX: u32 = 15;
const X_LABEL_AREA_PX: u32 = 40;
const Y_LABEL_AREA_PX: u32 = 65;
/// Speed bins of the racing line: consecutive segments in one bin share a polyline.
/// 64 steps over the speed range are finer than the eye separates on a 3 px line.
const SPEED_BINS: usize = 64;
/// Slices of the colour bar.
const BAR_SLICES: usize = 128;
/// Fraction of the data extent added around the map.
const MAP_PAD: f64 = 0.03;

/// Stroke width of the racing line: wide enough to read its colour, narrow enough to leave
/// the edges visible on a whole-lap map.
const LINE_WIDTH_PX: u32 = 2;
const FONT: &str = "sans-serif";
const EDGE_COLOUR: RGBColor = RGBColor(40, 40, 40);
const REFERENCE_COLOUR: RGBColor = RGBColor(150, 150, 150);
const CONTROL_COLOUR: RGBColor = RGBColor(0, 0, 0);
/// Colours of line a and line b in the profile.
const PROFILE_COLOURS: [RGBColor; 2] = [RGBColor(120, 120, 120), RGBColor(214, 39, 40)];

/// The heat-map anchors, evenly spaced over [0, 1]: jet-like, blue → cyan → green → yellow →
/// red, interpolated linearly in RGB.
const HEAT_ANCHORS: [[f64; 3]; 5] = [
    [0.0, 0.0, 200.0],
    [0.0, 170.0, 255.0],
    [40.0, 200.0, 60.0],
    [255.0, 200.0, 0.0],
    [215.0, 0.0, 0.0],
];

/// The heat-map colour at `fraction` of the speed range (clamped to [0, 1]; NaN is 0).
fn heat_colour(fraction: f64) -> RGBColor {
    let t = if fraction.is_nan() {
        0.0
    } else {
        fraction.clamp(0.0, 1.0)
    };
    let x = t * (HEAT_ANCHORS.len() - 1) as f64;
    let k = (x.floor() as usize).min(HEAT_ANCHORS.len() - 2);
    let f = x - k as f64;
    let (a, b) = (HEAT_ANCHORS[k], HEAT_ANCHORS[k + 1]);
    let c = |i: usize| (a[i] + f * (b[i] - a[i])).round().clamp(0.0, 255.0) as u8;
    RGBColor(c(0), c(1), c(2))
}

fn check_size(what: &str, width_px: u32, height_px: u32) -> Result<()> {
    for (name, v) in [("width_px", width_px), ("height_px", height_px)] {
        if !SIDE_PX.contains(&v) {
            return Err(Error::invalid(
                format!("{what}.{name}"),
                format!(
                    "must be between {} and {} px, got {v}",
                    SIDE_PX.start(),
                    SIDE_PX.end()
                ),
            ));
        }
    }
    Ok(())
}

/// Check that `path` has at least two stations and equally long, finite `columns`.
fn check_path(what: &str, path: &Path, columns: &[(&str, &[f64])]) -> Result<()> {
    let n = path.s_m.len();
    if n < 2 {
        return Err(Error::invalid(
            format!("{what}.s_m"),
            format!("needs at least 2 stations to draw, got {n}"),
        ));
    }
    for (name, values) in std::iter::once(&("s_m", &path.s_m[..])).chain(columns) {
        if values.len() != n {
            return Err(Error::invalid(
                format!("{what}.{name}"),
                format!(
                    "has {} values but s_m has {n}; every column needs one value per station",
                    values.len()
                ),
            ));
        }
        if let Some(j) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                format!("{what}.{name}[{j}]"),
                format!("is not finite ({})", values[j]),
            ));
        }
    }
    Ok(())
}

/// Why a picture was not drawn.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// Its input is not drawable (a size out of range, a path with a non-finite value).
    #[error(transparent)]
    Input(#[from] Error),
    /// The drawing library failed.
    #[error("cannot draw the {picture} SVG: {message}")]
    Drawing {
        /// Which picture.
        picture: &'static str,
        /// The library's message.
        message: String,
    },
}

fn drawing_failed(picture: &'static str) -> impl FnOnce(Box<dyn StdError>) -> RenderError {
    move |e| RenderError::Drawing {
        picture,
        message: e.to_string(),
    }
}

/// Axis ranges with the data box `[x0, x1] × [y0, y1]` centred in a plot of `plot_px`
/// pixels, at the same metres per pixel on both axes, with [`MAP_PAD`] around it.
fn equal_aspect(bounds: [f64; 4], plot_px: (u32, u32)) -> ((f64, f64), (f64, f64), f64) {
    let [x0, x1, y0, y1] = bounds;
    let (pw, ph) = (f64::from(plot_px.0.max(1)), f64::from(plot_px.1.max(1)));
    let dx = (x1 - x0).max(1e-9) * (1.0 + 2.0 * MAP_PAD);
    let dy = (y1 - y0).max(1e-9) * (1.0 + 2.0 * MAP_PAD);
    let m_per_px = (dx / pw).max(dy / ph);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (hx, hy) = (0.5 * m_per_px * pw, 0.5 * m_per_px * ph);
    ((cx - hx, cx + hx), (cy - hy, cy + hy), m_per_px)
}

/// `pts` without the vertices closer than `min_step_m` to the last one kept; the first and
/// last vertices always stay.
fn decimate(pts: &[(f64, f64)], min_step_m: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(pts.len());
    for (j, &p) in pts.iter().enumerate() {
        let keep = match out.last() {
            None => true,
            Some(&(x, y)) => j + 1 == pts.len() || (p.0 - x).hypot(p.1 - y) >= min_step_m,
        };
        if keep {
            out.push(p);
        }
    }
    out
}

/// A closed polyline's vertices with the first repeated at the end.
fn closed(pts: impl IntoIterator<Item = (f64, f64)>) -> Vec<(f64, f64)> {
    let mut v: Vec<(f64, f64)> = pts.into_iter().collect();
    if let Some(&first) = v.first() {
        v.push(first);
    }
    v
}

/// Bounding box `[x0, x1, y0, y1]` of some points.
fn bounds<'a>(pts: impl IntoIterator<Item = &'a (f64, f64)>) -> [f64; 4] {
    pts.into_iter().fold(
        [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, &(x, y)| [b[0].min(x), b[1].max(x), b[2].min(y), b[3].max(y)],
    )
}

/// `(min, max)` of `values`, widened to at least 1 wide so a constant line still has a scale.
fn value_range(values: &[f64]) -> (f64, f64) {
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if hi - lo < 1.0 {
        let mid = 0.5 * (lo + hi);
        (mid - 0.5, mid + 0.5)
    } else {
        (lo, hi)
    }
}

/// The racing line split into runs of consecutive segments (the closing segment included)
/// whose mean speed falls in one of [`SPEED_BINS`] bins: `(bin, vertices)`.
fn speed_runs(line: &Path, v_range: (f64, f64)) -> Vec<(usize, Vec<(f64, f64)>)> {
    let n = line.s_m.len();
    let bin = |j: usize| {
        let v = 0.5 * (line.vx_mps[j] + line.vx_mps[(j + 1) % n]);
        let t = (v - v_range.0) / (v_range.1 - v_range.0);
        ((t * SPEED_BINS as f64).floor().max(0.0) as usize).min(SPEED_BINS - 1)
    };
    let pt = |j: usize| (line.x_m[j % n], line.y_m[j % n]);
    let mut runs: Vec<(usize, Vec<(f64, f64)>)> = Vec::new();
    for j in 0..n {
        let b = bin(j);
        match runs.last_mut() {
            Some((last, pts)) if *last == b => pts.push(pt(j + 1)),
            _ => runs.push((b, vec![pt(j), pt(j + 1)])),
        }
    }
    runs
}

/// A map height for `width_px` that fits the track's shape (the bounding box of its edges
/// `geo` at equal scales plus the title, axes and colour bar), between 400 and 1600 px: tall
/// tracks get tall pictures.
pub fn fitted_height_px(geo: &TrackGeometry, width_px: u32) -> u32 {
    let pts: Vec<(f64, f64)> = geo
        .left
        .pts
        .iter()
        .chain(&geo.right.pts)
        .map(|p| (p[0], p[1]))
        .collect();
    let [x0, x1, y0, y1] = bounds(&pts);
    let plot_w = f64::from(
        width_px
            .saturating_sub(LEGEND_COLUMN_PX + 2 * MARGIN_PX + Y_LABEL_AREA_PX)
            .max(1),
    );
    let aspect = (y1 - y0) / (x1 - x0).max(1e-9);
    let overhead = f64::from(2 * MARGIN_PX + X_LABEL_AREA_PX) + 40.0;
    (plot_w * aspect + overhead).round().clamp(400.0, 1600.0) as u32
}

/// The track map as an SVG document: the track's left and right edges (those of `geo`, which
/// the caller builds under its job's deadline: cutting an edge's loops is a picture's costly
/// part), the `reference` (centre) line thin grey, `line` coloured by its speed `vx_mps`
/// (blue slow → red fast) with its start marked, the `control_points` (when given) as small
/// circles, a colour bar with the speed in m/s, axes in metres at equal scales, and
/// `opts.title` above.
///
/// `reference` needs `x_m` and `y_m`, `line` also `vx_mps`, one value per `s_m` station.
pub fn track_map_svg(
    geo: &TrackGeometry,
    reference: &Path,
    line: &Path,
    control_points: Option<&[[f64; 2]]>,
    opts: &MapOptions,
) -> Result<String, RenderError> {
    check_size("map", opts.width_px, opts.height_px)?;
    check_path(
        "reference",
        reference,
        &[("x_m", &reference.x_m), ("y_m", &reference.y_m)],
    )?;
    check_path(
        "line",
        line,
        &[
            ("x_m", &line.x_m),
            ("y_m", &line.y_m),
            ("vx_mps", &line.vx_mps),
        ],
    )?;
    let control_points = control_points.unwrap_or(&[]);
    if let Some(i) = control_points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(Error::invalid(
            format!("control_points[{i}]"),
            format!("is not finite ({:?})", control_points[i]),
        )
        .into());
    }
    let as_tuples = |pts: &[[f64; 2]]| pts.iter().map(|p| (p[0], p[1])).collect::<Vec<_>>();
    let map = MapData {
        left: closed(as_tuples(&geo.left.pts)),
        right: closed(as_tuples(&geo.right.pts)),
        reference: closed(
            reference
                .x_m
                .iter()
                .copied()
                .zip(reference.y_m.iter().copied()),
        ),
        line,
        control_points,
    };
    let mut svg = String::new();
    draw_map(&mut svg, &map, opts).map_err(drawing_failed("track map"))?;
    Ok(svg)
}

struct MapData<'a> {
    left: Vec<(f64, f64)>,
    right: Vec<(f64, f64)>,
    reference: Vec<(f64, f64)>,
    line: &'a Path,
    control_points: &'a [[f64; 2]],
}

fn draw_map(
    svg: &mut String,
    map: &MapData,
    opts: &MapOptions,
) -> std::result::Result<(), Box<dyn StdError>> {
    let root = SVGBackend::with_string(svg, (opts.width_px, opts.height_px)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(&opts.title, (FONT, 24))?;
    let (map_area, bar_area) =
        root.split_horizontally(opts.width_px.saturating_sub(LEGEND_COLUMN_PX));

    // the plotting area's size, from a chart built only to measure it
    let plot_px = map_chart(&map_area, (0.0, 1.0), (0.0, 1.0))?
        .plotting_area()
        .dim_in_pixel();
    let data = bounds(map.left.iter().chain(&map.right).chain(&map.reference));
    let (xr, yr, m_per_px) = equal_aspect(data, plot_px);
    let mut chart = map_chart(&map_area, xr, yr)?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .light_line_style(TRANSPARENT)
        .bold_line_style(BLACK.mix(0.06))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .draw()?;

    let edge = EDGE_COLOUR.stroke_width(1);
    chart
        .draw_series(LineSeries::new(decimate(&map.left, m_per_px), edge))?
        .label("track edges")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], edge));
    chart.draw_series(LineSeries::new(decimate(&map.right, m_per_px), edge))?;
    let reference = REFERENCE_COLOUR.stroke_width(1);
    chart
        .draw_series(LineSeries::new(
            decimate(&map.reference, m_per_px),
            reference,
        ))?
        .label("reference (centre) line")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], reference));

    let v_range = value_range(&map.line.vx_mps);
    let bin_colour = |b: usize| heat_colour((b as f64 + 0.5) / SPEED_BINS as f64);
    for (k, (b, pts)) in speed_runs(map.line, v_range).into_iter().enumerate() {
        let anno = chart.draw_series(LineSeries::new(
            decimate(&pts, m_per_px),
            bin_colour(b).stroke_width(LINE_WIDTH_PX),
        ))?;
        if k == 0 {
            anno.label("racing line, coloured by speed")
                .legend(move |(x, y)| {
                    let seg = |i: i32| {
                        let c = heat_colour(f64::from(i) / 3.0);
                        PathElement::new(
                            vec![(x + 6 * i, y), (x + 6 * i + 6, y)],
                            c.stroke_width(LINE_WIDTH_PX),
                        )
                    };
                    EmptyElement::at((0, 0)) + seg(0) + seg(1) + seg(2) + seg(3)
                });
        }
    }
    let start = (map.line.x_m[0], map.line.y_m[0]);
    chart
        .draw_series(std::iter::once(Circle::new(start, 5, BLACK.filled())))?
        .label("start (s = 0)")
        .legend(|(x, y)| Circle::new((x + 12, y), 5, BLACK.filled()));
    if !map.control_points.is_empty() {
        let marker = CONTROL_COLOUR.stroke_width(1);
        chart
            .draw_series(
                map.control_points
                    .iter()
                    .map(|p| Circle::new((p[0], p[1]), 3, marker)),
            )?
            .label("spline control points")
            .legend(move |(x, y)| Circle::new((x + 12, y), 3, marker));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .label_font((FONT, 14))
        .draw()?;

    draw_colour_bar(&bar_area, v_range)?;
    root.present()?;
    Ok(())
}

type MapChart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn map_chart<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    xr: (f64, f64),
    yr: (f64, f64),
) -> std::result::Result<MapChart<'a, 'b>, Box<dyn StdError>> {
    Ok(ChartBuilder::on(area)
        .margin(MARGIN_PX)
        .x_label_area_size(X_LABEL_AREA_PX)
        .y_label_area_size(Y_LABEL_AREA_PX)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?)
}

/// The corner of the plot `xr × yr` (each corner a box of a quarter of the width and a fifth of
/// the height) that holds the fewest of `data`: where the legend hides the least. Ties go to
/// the first of upper right, upper left, lower right, lower left.
fn emptiest_corner(data: &[(f64, f64)], xr: (f64, f64), yr: (f64, f64)) -> SeriesLabelPosition {
    let fx = |x: f64| (x - xr.0) / (xr.1 - xr.0);
    let fy = |y: f64| (y - yr.0) / (yr.1 - yr.0);
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let count = |right: bool, upper: bool| {
        let in_x = |x: f64| if right { fx(x) > 0.75 } else { fx(x) < 0.25 };
        let in_y = |y: f64| if upper { fy(y) > 0.8 } else { fy(y) < 0.2 };
        data.iter().filter(|&&(x, y)| in_x(x) && in_y(y)).count()
    };
    let mut best = (usize::MAX, SeriesLabelPosition::UpperRight);
    for (pos, right, upper) in corners {
        let n = count(right, upper);
        if n < best.0 {
            best = (n, pos);
        }
    }
    best.1
}

/// `v` with `decimals` decimals, and no sign on a zero (plotters' ticks land on `-0.000`).
fn tick_label(v: f64, decimals: usize) -> String {
    let text = format!("{v:.decimals$}");
    match text.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => text,
    }
}

/// The colour bar: [`BAR_SLICES`] slices of the heat map from `v_range.0` (bottom) to
/// `v_range.1` (top), with speed ticks in m/s.
fn draw_colour_bar(
    area: &DrawingArea<SVGBackend<'_>, Shift>,
    v_range: (f64, f64),
) -> std::result::Result<(), Box<dyn StdError>> {
    let (lo, hi) = v_range;
    let mut bar = ChartBuilder::on(area)
        .margin_top(MARGIN_PX + 30)
        .margin_bottom(MARGIN_PX + X_LABEL_AREA_PX + 30)
        .margin_left(15)
        .margin_right(5)
        // ticks on the right of the bar, where a colour bar's scale is read
        .set_label_area_size(LabelAreaPosition::Right, 65)
        .build_cartesian_2d(0.0..1.0, lo..hi)?;
    bar.configure_mesh()
        .disable_x_axis()
        .disable_x_mesh()
        .disable_y_mesh()
        .y_labels(8)
        .y_desc("speed (m/s)")
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .draw()?;
    let dv = (hi - lo) / BAR_SLICES as f64;
    bar.draw_series((0..BAR_SLICES).map(|k| {
        let v0 = lo + k as f64 * dv;
        // each slice overlaps the next a little, so no white hairlines show between them
        let v1 = (v0 + 1.5 * dv).min(hi);
        Rectangle::new(
            [(0.0, v0), (1.0, v1)],
            heat_colour((k as f64 + 0.5) / BAR_SLICES as f64).filled(),
        )
    }))?;
    bar.draw_series(std::iter::once(Rectangle::new(
        [(0.0, lo), (1.0, hi)],
        BLACK.stroke_width(1),
    )))?;
    Ok(())
}

/// The speed and curvature profile as an SVG document: speed (m/s, top panel) and curvature
/// (rad/m, bottom panel) against distance `s` (m), for line `a` and, when given, line `b`,
/// each with the name it comes with in the legends, and `opts.title` above.
///
/// Each line needs `vx_mps` and `kappa_radpm`, one value per `s_m` station.
pub fn profile_svg(
    a: (&str, &Path),
    b: Option<(&str, &Path)>,
    opts: &ProfileOptions,
) -> Result<String, RenderError> {
    check_size("profile", opts.width_px, opts.height_px)?;
    let lines: Vec<(&str, &Path)> = std::iter::once(a).chain(b).collect();
    for (k, (_, p)) in lines.iter().enumerate() {
        let what = if k == 0 { "a" } else { "b" };
        check_path(
            what,
            p,
            &[("vx_mps", &p.vx_mps), ("kappa_radpm", &p.kappa_radpm)],
        )?;
    }
    let mut svg = String::new();
    draw_profile(&mut svg, &lines, opts).map_err(drawing_failed("profile"))?;
    Ok(svg)
}

fn draw_profile(
    svg: &mut String,
    lines: &[(&str, &Path)],
    opts: &ProfileOptions,
) -> std::result::Result<(), Box<dyn StdError>> {
    let root = SVGBackend::with_string(svg, (opts.width_px, opts.height_px)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(&opts.title, (FONT, 24))?;
    let panels = root.split_evenly((2, 1));
    let s_max = lines
        .iter()
        .filter_map(|(_, p)| p.s_m.last().copied())
        .fold(0.0, f64::max)
        .max(1.0);
    let all = |f: fn(&Path) -> &[f64]| {
        lines
            .iter()
            .flat_map(|(_, p)| f(p).iter().copied())
            .collect::<Vec<_>>()
    };
    let (v_lo, v_hi) = value_range(&all(|p| &p.vx_mps));
    let v_pad = 0.05 * (v_hi - v_lo);
    let k_max = all(|p| &p.kappa_radpm)
        .iter()
        .fold(0.0f64, |m, k| m.max(k.abs()))
        .max(1e-3)
        * 1.1;

    type Column = fn(&Path) -> &[f64];
    let specs: [(&str, (f64, f64), Column, usize); 2] = [
        (
            "speed (m/s)",
            (v_lo - v_pad, v_hi + v_pad),
            |p| &p.vx_mps,
            0,
        ),
        ("curvature (rad/m)", (-k_max, k_max), |p| &p.kappa_radpm, 3),
    ];
    for (area, (desc, yr, column, decimals)) in panels.iter().zip(specs) {
        let mut chart = ChartBuilder::on(area)
            .margin(MARGIN_PX)
            .x_label_area_size(X_LABEL_AREA_PX)
            .y_label_area_size(Y_LABEL_AREA_PX + 10)
            .build_cartesian_2d(0.0..s_max, yr.0..yr.1)?;
        chart
            .configure_mesh()
            .x_desc("s (m)")
            .y_desc(desc)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| tick_label(*v, decimals))
            .light_line_style(TRANSPARENT)
            .bold_line_style(BLACK.mix(0.08))
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .draw()?;
        for (k, (name, p)) in lines.iter().enumerate() {
            let style = PROFILE_COLOURS[k].stroke_width(if k == 0 { 1 } else { 2 });
            let pts = p.s_m.iter().copied().zip(column(p).iter().copied());
            chart
                .draw_series(LineSeries::new(pts, style))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
        }
        let data: Vec<(f64, f64)> = lines
            .iter()
            .flat_map(|(_, p)| p.s_m.iter().copied().zip(column(p).iter().copied()))
            .collect();
        chart
            .configure_series_labels()
            .position(emptiest_corner(&data, (0.0, s_max), yr))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FONT, 14))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::Clock;
    use crate::track::{Track, TrackPoint};

    /// An ellipse of semi-axes 300 m × 150 m, 8 m wide, 240 points, counter-clockwise.
    /// The edges of [`oval_track`].
    fn oval_geo() -> TrackGeometry {
        TrackGeometry::new(&oval_track(), &Clock::new(None)).unwrap()
    }

    fn oval_track() -> Track {
        let n = 240;
        let pts = (0..n)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / n as f64;
                TrackPoint {
                    x_m: 300.0 * t.cos(),
                    y_m: 150.0 * t.sin(),
                    w_tr_right_m: 4.0,
                    w_tr_left_m: 4.0,
                }
            })
            .collect();
        Track::new(pts).unwrap()
    }

    /// A line on the oval `offset_m` inside the centre, fast on the straights-ish ends of the
    /// minor axis and slow at the tight ends of the major axis.
    fn oval_path(n: usize, offset_m: f64) -> Path {
        let mut p = Path::default();
        for j in 0..n {
            let t = std::f64::consts::TAU * j as f64 / n as f64;
            let (a, b) = (300.0 - offset_m, 150.0 - offset_m);
            p.s_m.push(j as f64 * 5.0);
            p.x_m.push(a * t.cos());
            p.y_m.push(b * t.sin());
            p.vx_mps.push(40.0 + 30.0 * t.sin().powi(2));
            p.kappa_radpm
                .push(a * b / (a * a * t.sin().powi(2) + b * b * t.cos().powi(2)).powf(1.5));
        }
        p
    }

    fn control_points() -> Vec<[f64; 2]> {
        (0..24)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / 24.0;
                [297.0 * t.cos(), 147.0 * t.sin()]
            })
            .collect()
    }

    fn parse(svg: &str) -> roxmltree::Document<'_> {
        roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed XML: {e}"))
    }

    fn elements<'a>(doc: &'a roxmltree::Document, tag: &str) -> Vec<roxmltree::Node<'a, 'a>> {
        doc.descendants().filter(|n| n.has_tag_name(tag)).collect()
    }

    fn texts(doc: &roxmltree::Document) -> Vec<String> {
        elements(doc, "text")
            .iter()
            .map(|n| n.text().unwrap_or("").trim().to_string())
            .collect()
    }

    fn map(opts: &MapOptions) -> String {
        let cps = control_points();
        track_map_svg(
            &oval_geo(),
            &oval_path(360, 0.0),
            &oval_path(300, 2.0),
            Some(&cps),
            opts,
        )
        .unwrap()
    }

    #[test]
    fn map_is_well_formed_svg_with_edges_lines_markers_and_a_speed_scale() {
        let opts = MapOptions {
            width_px: 900,
            height_px: 700,
            title: "oval".into(),
        };
        let svg = map(&opts);
        let doc = parse(&svg);
        let root = doc.root_element();
        assert!(root.has_tag_name("svg"));
        assert_eq!(
            (root.attribute("width"), root.attribute("height")),
            (Some("900"), Some("700"))
        );

        let polylines = elements(&doc, "polyline");
        let stroke = |c: RGBColor| format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2);
        let with_stroke = |c: RGBColor, w: &str| {
            polylines
                .iter()
                .filter(|n| {
                    n.attribute("stroke") == Some(&stroke(c))
                        && n.attribute("stroke-width") == Some(w)
                })
                .count()
        };
        // two edges plus the legend's edge sample; the reference line plus its sample
        assert_eq!(with_stroke(EDGE_COLOUR, "1"), 3, "{svg}");
        assert_eq!(with_stroke(REFERENCE_COLOUR, "1"), 2);
        // the racing line: one polyline per speed run, in many heat-map colours
        let line: Vec<_> = polylines
            .iter()
            .filter(|n| n.attribute("stroke-width") == Some("2"))
            .collect();
        let colours: std::collections::BTreeSet<_> =
            line.iter().filter_map(|n| n.attribute("stroke")).collect();
        assert!(colours.len() >= 20, "{} line colours", colours.len());
        assert!(
            colours.contains(stroke(heat_colour(0.5 / SPEED_BINS as f64)).as_str()),
            "slowest bin drawn"
        );
        assert!(
            colours.contains(stroke(heat_colour(1.0 - 0.5 / SPEED_BINS as f64)).as_str()),
            "fastest bin drawn"
        );
        // 24 control points and their legend sample; the start marker and its sample
        let circles = elements(&doc, "circle");
        assert_eq!(
            circles
                .iter()
                .filter(|c| c.attribute("r") == Some("3"))
                .count(),
            25
        );
        assert_eq!(
            circles
                .iter()
                .filter(|c| c.attribute("r") == Some("5"))
                .count(),
            2
        );
        // the colour bar: its slices and ticks in m/s from the slowest to the fastest speed
        let slices = elements(&doc, "rect")
            .iter()
            .filter(|r| r.attribute("fill") != Some("#FFFFFF"))
            .count();
        assert!(slices >= BAR_SLICES, "{slices} rects");
        let texts = texts(&doc);
        for expected in [
            "oval",
            "speed (m/s)",
            "x (m)",
            "y (m)",
            "40",
            "70",
            "track edges",
            "spline control points",
        ] {
            assert!(
                texts.iter().any(|t| t == expected),
                "no text {expected:?} in {texts:?}"
            );
        }
    }

    #[test]
    fn map_without_control_points_has_no_markers_and_escapes_the_title() {
        let opts = MapOptions {
            title: "Monza & <friends>".into(),
            ..MapOptions::default()
        };
        let svg = track_map_svg(
            &oval_geo(),
            &oval_path(100, 0.0),
            &oval_path(100, 1.0),
            None,
            &opts,
        )
        .unwrap();
        let doc = parse(&svg);
        assert!(elements(&doc, "circle")
            .iter()
            .all(|c| c.attribute("r") != Some("3")));
        assert!(texts(&doc).iter().any(|t| t == "Monza & <friends>"));
        assert!(!texts(&doc).iter().any(|t| t == "spline control points"));
    }

    #[test]
    fn map_axes_have_equal_metres_per_pixel() {
        for (bounds, px) in [
            ([-300.0, 300.0, -150.0, 150.0], (800, 600)),
            ([0.0, 10.0, 0.0, 2000.0], (900, 300)),
        ] {
            let ((x0, x1), (y0, y1), m_per_px) = equal_aspect(bounds, px);
            let (sx, sy) = ((x1 - x0) / f64::from(px.0), (y1 - y0) / f64::from(px.1));
            assert!((sx - sy).abs() < 1e-12 * sx && (sx - m_per_px).abs() < 1e-12 * sx);
            assert!(
                x0 < bounds[0] && x1 > bounds[1] && y0 < bounds[2] && y1 > bounds[3],
                "data inside"
            );
        }
    }

    #[test]
    fn decimation_keeps_the_ends_and_drops_subpixel_steps() {
        let pts: Vec<(f64, f64)> = (0..=1000).map(|i| (i as f64 * 0.01, 0.0)).collect();
        let kept = decimate(&pts, 1.0);
        assert_eq!((kept[0], *kept.last().unwrap()), (pts[0], pts[1000]));
        assert_eq!(kept.len(), 11);
        assert!(kept.windows(2).all(|w| w[1].0 - w[0].0 >= 1.0 - 1e-9));
        // a dense line gives about as many vertices as a sparse one
        let dense = map(&MapOptions::default()).len();
        let cps = control_points();
        let sparse = track_map_svg(
            &oval_geo(),
            &oval_path(360, 0.0),
            &oval_path(60_000, 2.0),
            Some(&cps),
            &MapOptions::default(),
        )
        .unwrap()
        .len();
        assert!(sparse < 2 * dense, "{sparse} vs {dense} bytes");
    }

    #[test]
    fn fitted_height_follows_the_track_and_ticks_have_no_negative_zero() {
        // the oval's edges span 608 m × 308 m
        let h = f64::from(fitted_height_px(&oval_geo(), 1200));
        let plot_w = f64::from(1200 - LEGEND_COLUMN_PX - 2 * MARGIN_PX - Y_LABEL_AREA_PX);
        let plot_h = h - f64::from(2 * MARGIN_PX + X_LABEL_AREA_PX) - 40.0;
        assert!((plot_h - plot_w * 308.0 / 608.0).abs() < 1.0, "{h}");
        assert_eq!(fitted_height_px(&oval_geo(), 200), 400);
        assert_eq!(tick_label(-0.0001, 3), "0.000");
        assert_eq!(tick_label(-0.05, 3), "-0.050");
        assert_eq!(tick_label(40.0, 0), "40");
    }

    #[test]
    fn the_profile_legend_goes_where_the_data_is_not() {
        let corner =
            |pts: &[(f64, f64)]| format!("{:?}", emptiest_corner(pts, (0.0, 100.0), (0.0, 10.0)));
        assert_eq!(corner(&[]), "UpperRight");
        assert_eq!(corner(&[(95.0, 9.5)]), "UpperLeft");
        assert_eq!(corner(&[(95.0, 9.5), (5.0, 9.5)]), "LowerRight");
        assert_eq!(
            corner(&[(95.0, 9.5), (5.0, 9.5), (95.0, 0.5), (99.0, 0.5)]),
            "LowerLeft"
        );
    }

    #[test]
    fn heat_map_runs_continuously_from_blue_to_red() {
        let (slow, fast) = (heat_colour(0.0), heat_colour(1.0));
        assert!(slow.2 > 150 && slow.0 < 50, "{slow:?}");
        assert!(fast.0 > 150 && fast.2 < 50, "{fast:?}");
        let step =
            |a: RGBColor, b: RGBColor| [a.0.abs_diff(b.0), a.1.abs_diff(b.1), a.2.abs_diff(b.2)];
        for k in 0..1000 {
            let d = step(
                heat_colour(k as f64 / 1000.0),
                heat_colour((k + 1) as f64 / 1000.0),
            );
            assert!(d.iter().all(|&c| c <= 2), "jump at {k}: {d:?}");
        }
        assert_eq!(heat_colour(-1.0), slow);
        assert_eq!(heat_colour(f64::NAN), slow);
    }

    #[test]
    fn bad_inputs_are_invalid_input_naming_the_field() {
        let geo = oval_geo();
        let (r, l) = (oval_path(50, 0.0), oval_path(50, 1.0));
        let field = |e: RenderError| match e {
            RenderError::Input(e) => e.field().map(str::to_string),
            other => panic!("{other}"),
        };
        let mut ragged = l.clone();
        ragged.vx_mps.pop();
        let e = track_map_svg(&geo, &r, &ragged, None, &MapOptions::default()).unwrap_err();
        assert_eq!(field(e.clone()).as_deref(), Some("line.vx_mps"), "{e}");
        assert!(
            e.to_string().contains("has 49 values but s_m has 50"),
            "{e}"
        );
        let mut nan = l.clone();
        nan.x_m[7] = f64::NAN;
        let e = track_map_svg(&geo, &r, &nan, None, &MapOptions::default()).unwrap_err();
        assert_eq!(field(e).as_deref(), Some("line.x_m[7]"));
        let e = track_map_svg(
            &geo,
            &r,
            &l,
            Some(&[[0.0, f64::INFINITY]]),
            &MapOptions::default(),
        )
        .unwrap_err();
        assert_eq!(field(e).as_deref(), Some("control_points[0]"));
        let tiny = MapOptions {
            width_px: 10,
            ..MapOptions::default()
        };
        let e = track_map_svg(&geo, &r, &l, None, &tiny).unwrap_err();
        assert_eq!(field(e).as_deref(), Some("map.width_px"));
        let e = profile_svg(
            ("a", &l),
            Some(("b", &Path::default())),
            &ProfileOptions::default(),
        )
        .unwrap_err();
        assert_eq!(field(e).as_deref(), Some("b.s_m"));
        let mut no_kappa = l.clone();
        no_kappa.kappa_radpm.clear();
        let e = profile_svg(("a", &no_kappa), None, &ProfileOptions::default()).unwrap_err();
        assert_eq!(field(e).as_deref(), Some("a.kappa_radpm"));
    }

    #[test]
    fn profile_is_well_formed_with_two_panels_and_a_legend_naming_both_lines() {
        let (r, l) = (oval_path(360, 0.0), oval_path(300, 2.0));
        let opts = ProfileOptions {
            title: "reference vs optimized".into(),
            ..ProfileOptions::default()
        };
        let svg = profile_svg(("reference", &r), Some(("optimized", &l)), &opts).unwrap();
        let doc = parse(&svg);
        let texts = texts(&doc);
        for expected in [
            "reference vs optimized",
            "speed (m/s)",
            "curvature (rad/m)",
            "s (m)",
        ] {
            assert!(
                texts.iter().any(|t| t == expected),
                "no text {expected:?} in {texts:?}"
            );
        }
        // both names in both panels' legends
        assert_eq!(texts.iter().filter(|t| *t == "reference").count(), 2);
        assert_eq!(texts.iter().filter(|t| *t == "optimized").count(), 2);
        // per panel: two data series and two legend samples
        let stroke = |c: RGBColor| format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2);
        let polylines = elements(&doc, "polyline");
        for c in PROFILE_COLOURS {
            assert_eq!(
                polylines
                    .iter()
                    .filter(|p| p.attribute("stroke") == Some(&stroke(c)))
                    .count(),
                4
            );
        }
        let single = profile_svg(("ours", &l), None, &ProfileOptions::default()).unwrap();
        let doc = parse(&single);
        assert_eq!(
            elements(&doc, "polyline")
                .iter()
                .filter(|p| p.attribute("stroke") == Some(&stroke(PROFILE_COLOURS[1])))
                .count(),
            0
        );
    }

    #[test]
    fn optimized_oval_renders_both_views() {
        use crate::{Options, Problem, Vehicle};
        let problem = Problem {
            track: oval_track(),
            vehicle: Vehicle::default(),
            options: Options::default(),
        };
        let solution = crate::optimize(&problem).unwrap();
        let reference = crate::pipeline::reference_path(&problem).unwrap();
        assert_eq!(reference.vx_mps.len(), reference.s_m.len());
        assert_eq!(solution.path.vx_mps.len(), solution.path.s_m.len());
        let cps = &solution.spline.control_points;
        let geo = TrackGeometry::new(&problem.track, &Clock::new(None)).unwrap();
        let svg = track_map_svg(
            &geo,
            &reference,
            &solution.path,
            Some(cps),
            &MapOptions::default(),
        )
        .unwrap();
        let doc = parse(&svg);
        let markers = elements(&doc, "circle")
            .iter()
            .filter(|c| c.attribute("r") == Some("3"))
            .count();
        assert_eq!(markers, cps.len() + 1);
        let profile = profile_svg(
            ("reference", &reference),
            Some(("optimized", &solution.path)),
            &ProfileOptions::default(),
        )
        .unwrap();
        parse(&profile);
    }
}
