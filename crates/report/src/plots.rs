//! The report's plots, drawn with `plotters` into an RGB buffer and written as
//! PNG with the `image` crate: the trajectory top-down and side views (estimate after the ATE
//! alignment vs ground truth, coloured by per-frame ATE error, with a colour bar), the ATE error
//! and tracking loss over frames, and the per-frame timings. Text uses the vendored DejaVu Sans
//! (no system fonts are needed, so the plots render the same on a headless server).

use crate::ReportError;
use crate::axes::ViewAxes;
use plotters::backend::RGBPixel;
use plotters::coord::Shift;
use plotters::prelude::*;
use s3slam_math::Vec3;
use std::path::Path;
use std::sync::OnceLock;

/// The font family name the plots use (registered from the vendored file).
pub(crate) const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Registers the vendored font with plotters once per process.
pub(crate) fn ensure_font() -> Result<(), ReportError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    if ok { Ok(()) } else { Err(ReportError::stage("plot font", "the vendored DejaVuSans.ttf did not load")) }
}

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a, RGBPixel>, Shift>;
pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws onto a `width × height` RGB buffer that starts as `background` (white when `None`).
pub(crate) fn draw_rgb(
    path: &Path,
    (width, height): (u32, u32),
    background: Option<Vec<u8>>,
    draw: impl FnOnce(&Area<'_>) -> DrawResult,
) -> Result<Vec<u8>, ReportError> {
    ensure_font()?;
    let plot_err = |msg: String| ReportError::Plot { path: path.to_path_buf(), msg };
    let mut buf = background.unwrap_or_else(|| vec![255u8; width as usize * height as usize * 3]);
    {
        let backend = BitMapBackend::<RGBPixel>::with_buffer_and_format(&mut buf, (width, height))
            .map_err(|e| plot_err(e.to_string()))?;
        let root = backend.into_drawing_area();
        draw(&root).map_err(|e| plot_err(e.to_string()))?;
        root.present().map_err(|e| plot_err(e.to_string()))?;
    }
    Ok(buf)
}

/// Writes an RGB buffer as PNG.
pub(crate) fn save_png(path: &Path, (width, height): (u32, u32), rgb: &[u8]) -> Result<(), ReportError> {
    image::save_buffer(path, rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| ReportError::Plot { path: path.to_path_buf(), msg: format!("writing PNG: {e}") })
}

/// Draws a white `width × height` PNG at `path`.
pub(crate) fn plot_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> DrawResult,
) -> Result<(), ReportError> {
    let buf = draw_rgb(path, size, None, |root| {
        root.fill(&WHITE)?;
        draw(root)
    })?;
    save_png(path, size, &buf)
}

/// Viridis sampled at 9 stops (perceptually uniform, readable in grey and by colour-blind readers).
const VIRIDIS: [[u8; 3]; 9] = [
    [68, 1, 84],
    [71, 44, 122],
    [59, 81, 139],
    [44, 113, 142],
    [33, 144, 141],
    [39, 173, 129],
    [92, 200, 99],
    [170, 220, 50],
    [253, 231, 37],
];

/// Viridis at `t` ∈ [0, 1] (clamped; NaN gives grey).
pub(crate) fn viridis(t: f64) -> [u8; 3] {
    if !t.is_finite() {
        return [128, 128, 128];
    }
    let x = t.clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f64;
    let k = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - k as f64;
    std::array::from_fn(|c| (VIRIDIS[k][c] as f64 * (1.0 - f) + VIRIDIS[k + 1][c] as f64 * f).round() as u8)
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

const GT_GREY: RGBColor = RGBColor(170, 170, 170);
const ORANGE: RGBColor = RGBColor(230, 120, 20);
const DARK_BLUE: RGBColor = RGBColor(20, 60, 170);
const LIGHT_BLUE: RGBColor = RGBColor(120, 170, 230);

pub(crate) fn font(size: u32) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

/// What the trajectory views draw, in the ground truth's world frame.
#[derive(Clone, Debug, Default)]
pub struct TrajectoryPlot {
    /// Ground-truth positions, if any.
    pub gt: Vec<Vec3>,
    /// Estimated positions (after the ATE alignment when there is ground truth), one per row.
    pub est: Vec<Vec3>,
    /// ATE error of each estimate row, metres (`None`: no ground truth for that row).
    pub est_error_m: Vec<Option<f64>>,
    /// Estimate rows that are keyframes.
    pub keyframe_rows: Vec<usize>,
}

/// Which view of the trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrajectoryView {
    /// Looking down along −up.
    TopDown,
    /// Looking horizontally: the more spread horizontal axis against up.
    Side,
}

/// `[lo, hi]` of `v` padded by 8 % (and at least 5 cm), then widened so that `units / px` equals
/// that of the other axis when `match_px` is given.
fn padded(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = (0.08 * (hi - lo)).max(0.05);
    (lo - pad, hi + pad)
}

/// Widens the two ranges so that one metre is as many pixels on both axes (plot area `px`).
fn equal_aspect(x: (f64, f64), y: (f64, f64), px: (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let per_px = ((x.1 - x.0) / px.0).max((y.1 - y.0) / px.1);
    let widen = |r: (f64, f64), n: f64| {
        let (c, half) = (0.5 * (r.0 + r.1), 0.5 * per_px * n);
        (c - half, c + half)
    };
    (widen(x, px.0), widen(y, px.1))
}

const TRAJ_SIZE: (u32, u32) = (1000, 820);
pub(crate) const COLORBAR_W: u32 = 130;

/// Draws one trajectory view to `path`.
pub fn plot_trajectory(path: &Path, data: &TrajectoryPlot, axes: &ViewAxes, view: TrajectoryView) -> DrawOutcome {
    let all: Vec<Vec3> = data.gt.iter().chain(&data.est).copied().collect();
    let side = axes.side_axis(&all);
    let (ix, iy) = match view {
        TrajectoryView::TopDown => (0, 1),
        TrajectoryView::Side => (side, 2),
    };
    let xy = |p: &Vec3| {
        let c = axes.project(p);
        (c[ix], c[iy])
    };
    let errors_cm: Vec<f64> = data.est_error_m.iter().flatten().map(|e| 100.0 * e).collect();
    let max_cm = errors_cm.iter().copied().fold(0.0f64, f64::max).max(1e-3);
    let has_errors = !errors_cm.is_empty();
    let (title, how) = match view {
        TrajectoryView::TopDown => ("Trajectory, top-down", format!("{}–{} plane", axes.labels[0], axes.labels[1])),
        TrajectoryView::Side => ("Trajectory, side view", format!("{}–{} plane", axes.labels[side], axes.labels[2])),
    };
    let axis_label = |i: usize| {
        let l = &axes.labels[i];
        if i == 2 { format!("{l} [m] (up)") } else { format!("{l} [m]") }
    };
    plot_png(path, TRAJ_SIZE, |root| {
        let (main, bar) =
            if has_errors { root.split_horizontally(TRAJ_SIZE.0 - COLORBAR_W) } else { (root.clone(), root.clone()) };
        // Plot area in pixels: the size minus margins (15), label areas (70, 55) and caption (~45).
        let px = ((main.dim_in_pixel().0 as f64 - 100.0).max(10.0), (TRAJ_SIZE.1 as f64 - 115.0).max(10.0));
        let (xr, yr) = equal_aspect(padded(all.iter().map(|p| xy(p).0)), padded(all.iter().map(|p| xy(p).1)), px);
        let mut chart = ChartBuilder::on(&main)
            .caption(format!("{title} ({how}; {})", axes.how), font(16))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
        chart
            .configure_mesh()
            .x_desc(axis_label(ix))
            .y_desc(axis_label(iy))
            .label_style(font(14))
            .axis_desc_style(font(16))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        if !data.gt.is_empty() {
            chart
                .draw_series(LineSeries::new(data.gt.iter().map(xy), GT_GREY.stroke_width(5)))?
                .label("ground truth")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], GT_GREY.stroke_width(5)));
        }
        // The estimate, one segment per pair of rows, coloured by the mean error of its ends.
        let seg_color = |a: usize, b: usize| match (
            data.est_error_m.get(a).copied().flatten(),
            data.est_error_m.get(b).copied().flatten(),
        ) {
            (Some(ea), Some(eb)) => rgb(viridis(50.0 * (ea + eb) / max_cm)),
            _ => RGBColor(40, 40, 40),
        };
        chart.draw_series(
            data.est
                .windows(2)
                .enumerate()
                .map(|(k, w)| PathElement::new(vec![xy(&w[0]), xy(&w[1])], seg_color(k, k + 1).stroke_width(2))),
        )?;
        let est_legend = if has_errors { rgb(viridis(0.5)) } else { RGBColor(40, 40, 40) };
        let est_label =
            if has_errors { "estimate (aligned), coloured by ATE error" } else { "estimate (no ground truth)" };
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())?
            .label(est_label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], est_legend.stroke_width(2)));
        if !data.keyframe_rows.is_empty() {
            chart
                .draw_series(
                    data.keyframe_rows
                        .iter()
                        .filter_map(|&r| data.est.get(r))
                        .map(|p| TriangleMarker::new(xy(p), 6, BLACK.filled())),
                )?
                .label("keyframes")
                .legend(|(x, y)| TriangleMarker::new((x + 12, y), 6, BLACK.filled()));
        }
        if let Some(p) = data.gt.first().or(data.est.first()) {
            chart
                .draw_series(std::iter::once(Circle::new(xy(p), 7, RED.filled())))?
                .label("start")
                .legend(|(x, y)| Circle::new((x + 12, y), 6, RED.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(font(14))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
        if has_errors {
            draw_colorbar(&bar, max_cm, "ATE [cm]")?;
        }
        Ok(())
    })
}

/// `x` rounded to `digits` significant digits.
fn round_sig(x: f64, digits: i32) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let p = 10f64.powi(digits - 1 - x.abs().log10().floor() as i32);
    (x * p).round() / p
}

/// A "nice" tick step (1, 2 or 5 × 10^k) giving about `n` ticks over [0, max].
fn tick_step(max: f64, n: usize) -> f64 {
    let raw = max / n.max(1) as f64;
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|s| *s >= raw).unwrap_or(10.0 * p)
}

/// A vertical viridis colour bar for [0, max], its ticks on the right and its title on top.
pub(crate) fn draw_colorbar(area: &Area<'_>, max: f64, label: &str) -> DrawResult {
    let (_, h) = area.dim_in_pixel();
    let (x0, x1, top, bottom) = (16i32, 40i32, 70i32, h as i32 - 62);
    let span = (bottom - top).max(1);
    for k in 0..span {
        let c = viridis(1.0 - k as f64 / span as f64);
        area.draw(&Rectangle::new([(x0, top + k), (x1, top + k + 1)], rgb(c).filled()))?;
    }
    area.draw(&Rectangle::new([(x0, top), (x1, bottom)], BLACK.stroke_width(1)))?;
    let step = tick_step(max, 6);
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let mut v = 0.0;
    while v <= max * (1.0 + 1e-9) {
        let y = bottom - ((v / max) * span as f64).round() as i32;
        area.draw(&PathElement::new(vec![(x1, y), (x1 + 5, y)], BLACK.stroke_width(1)))?;
        area.draw(&Text::new(format!("{v:.decimals$}"), (x1 + 8, y - 7), font(13)))?;
        v += step;
    }
    area.draw(&Text::new(label.to_string(), (4, top - 30), font(14)))?;
    Ok(())
}

/// (frame, total s, tracking s, mapping s, keyframe).
pub type TimeRow = (usize, f64, f64, f64, bool);

/// The per-frame series of the errors and timings plots.
#[derive(Clone, Debug, Default)]
pub struct FrameSeries {
    /// (frame, ATE error m) of the matched poses.
    pub ate_error_m: Vec<(usize, f64)>,
    /// ATE RMSE, metres.
    pub ate_rmse_m: Option<f64>,
    /// (frame, loss at the initial guess, best loss).
    pub loss: Vec<(usize, f64, f64)>,
    /// Flagged frames.
    pub flagged: Vec<usize>,
    /// Keyframe frames.
    pub keyframes: Vec<usize>,
    /// Per-frame times.
    pub times: Vec<TimeRow>,
}

/// The result of drawing one plot.
pub type DrawOutcome = Result<(), ReportError>;

fn frame_range(frames: impl Iterator<Item = usize>) -> (f64, f64) {
    let (lo, hi) = frames.fold((usize::MAX, 0), |(lo, hi), f| (lo.min(f), hi.max(f)));
    if lo > hi { (0.0, 1.0) } else { (lo as f64, (hi.max(lo + 1)) as f64) }
}

/// Placeholder text centred in an empty panel.
fn empty_panel(area: &Area<'_>, title: &str, msg: &str) -> DrawResult {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Text::new(title.to_string(), (20, 15), font(18)))?;
    area.draw(&Text::new(msg.to_string(), (w as i32 / 2 - 180, h as i32 / 2), font(16)))?;
    Ok(())
}

/// ATE error (top) and tracking loss (bottom, log scale) over frames; keyframes as grey lines,
/// flagged frames as red crosses.
pub fn plot_errors(path: &Path, s: &FrameSeries) -> DrawOutcome {
    let frames = frame_range(
        s.ate_error_m
            .iter()
            .map(|e| e.0)
            .chain(s.loss.iter().map(|l| l.0))
            .chain(s.times.iter().map(|t| t.0))
            .chain(s.keyframes.iter().copied()),
    );
    plot_png(path, (1000, 760), |root| {
        let panels = root.split_evenly((2, 1));
        let top = &panels[0];
        if s.ate_error_m.is_empty() {
            empty_panel(top, "ATE error over frames", "no ground truth: ATE not available")?;
        } else {
            // Headroom for the legend.
            let max_cm = s.ate_error_m.iter().map(|e| 100.0 * e.1).fold(0.0f64, f64::max).max(1e-3) * 1.35;
            let mut chart = ChartBuilder::on(top)
                .caption("ATE error over frames (estimate after Horn alignment, no scale)", font(17))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(frames.0..frames.1, 0.0..max_cm)?;
            chart
                .configure_mesh()
                .x_desc("frame")
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_desc("ATE error [cm]")
                .label_style(font(13))
                .axis_desc_style(font(15))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            keyframe_lines(&mut chart, &s.keyframes, 0.0, max_cm)?;
            chart
                .draw_series(LineSeries::new(
                    s.ate_error_m.iter().map(|&(f, e)| (f as f64, 100.0 * e)),
                    DARK_BLUE.stroke_width(2),
                ))?
                .label("per-frame error")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], DARK_BLUE.stroke_width(2)));
            if let Some(rmse) = s.ate_rmse_m {
                let r = 100.0 * rmse;
                chart
                    .draw_series(DashedLineSeries::new([(frames.0, r), (frames.1, r)], 8, 5, ORANGE.stroke_width(2)))?
                    .label(format!("RMSE {r:.2} cm"))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], ORANGE.stroke_width(2)));
            }
            legend(&mut chart)?;
        }
        let bottom = &panels[1];
        let positive: Vec<f64> = s.loss.iter().flat_map(|l| [l.1, l.2]).filter(|v| v.is_finite() && *v > 0.0).collect();
        if positive.is_empty() {
            empty_panel(
                bottom,
                "Tracking loss over frames",
                "no tracking losses (ground-truth poses, or too few frames)",
            )?;
        } else {
            // log10 of the loss on a linear axis, labelled with the loss itself (plotters' log axis
            // crowds its labels into the top decade).
            let lo = positive.iter().copied().fold(f64::INFINITY, f64::min).log10() - 0.1;
            let hi = positive.iter().copied().fold(0.0f64, f64::max).log10() + 0.1;
            let mut chart = ChartBuilder::on(bottom)
                .caption("Tracking loss over frames (log scale)", font(17))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(frames.0..frames.1, lo..hi)?;
            chart
                .configure_mesh()
                .x_desc("frame")
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_desc("loss")
                .y_label_formatter(&|v| format!("{}", round_sig(10f64.powf(*v), 2)))
                .label_style(font(13))
                .axis_desc_style(font(15))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            keyframe_lines(&mut chart, &s.keyframes, lo, hi)?;
            let ok = |v: f64| v.is_finite() && v > 0.0;
            let lg = |v: f64| v.log10();
            chart
                .draw_series(LineSeries::new(
                    s.loss.iter().filter(|l| ok(l.1)).map(|l| (l.0 as f64, lg(l.1))),
                    LIGHT_BLUE.stroke_width(2),
                ))?
                .label("at the constant-velocity guess")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], LIGHT_BLUE.stroke_width(2)));
            chart
                .draw_series(LineSeries::new(
                    s.loss.iter().filter(|l| ok(l.2)).map(|l| (l.0 as f64, lg(l.2))),
                    DARK_BLUE.stroke_width(2),
                ))?
                .label("best (kept pose)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], DARK_BLUE.stroke_width(2)));
            let flagged: Vec<(f64, f64)> =
                s.loss.iter().filter(|l| s.flagged.contains(&l.0) && ok(l.2)).map(|l| (l.0 as f64, lg(l.2))).collect();
            if !flagged.is_empty() {
                chart
                    .draw_series(flagged.into_iter().map(|p| Cross::new(p, 7, RED.stroke_width(2))))?
                    .label("flagged frames")
                    .legend(|(x, y)| Cross::new((x + 12, y), 6, RED.stroke_width(2)));
            }
            legend(&mut chart)?;
        }
        Ok(())
    })
}

type Chart<'a, 'b, Y> =
    ChartContext<'a, BitMapBackend<'b, RGBPixel>, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>;

/// Light vertical lines at the keyframes (with one legend entry).
fn keyframe_lines<'a, 'b: 'a, Y: Ranged<ValueType = f64>>(
    chart: &mut Chart<'a, 'b, Y>,
    keyframes: &[usize],
    lo: f64,
    hi: f64,
) -> DrawResult {
    if keyframes.is_empty() {
        return Ok(());
    }
    let style = RGBColor(150, 150, 150).stroke_width(1);
    chart
        .draw_series(keyframes.iter().map(|&k| PathElement::new(vec![(k as f64, lo), (k as f64, hi)], style)))?
        .label("keyframes")
        .legend(move |(x, y)| PathElement::new(vec![(x + 12, y - 7), (x + 12, y + 7)], style));
    Ok(())
}

fn legend<'a, 'b: 'a, Y: Ranged<ValueType = f64>>(chart: &mut Chart<'a, 'b, Y>) -> DrawResult {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(font(13))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()?;
    Ok(())
}

/// Per-frame wall time (total, tracking, mapping) with keyframes marked. A first frame that takes
/// more than 3× any other (the map initialisation) is clipped and its time given in the title.
pub fn plot_timings(path: &Path, s: &FrameSeries) -> DrawOutcome {
    plot_png(path, (1000, 480), |root| {
        if s.times.is_empty() {
            return empty_panel(root, "Per-frame time", "not recorded by this run (metrics.json has no frame_times)");
        }
        let frames = frame_range(s.times.iter().map(|t| t.0));
        let rest_max = s.times.iter().skip(1).map(|t| t.1).fold(0.0f64, f64::max);
        let first = s.times[0];
        let clipped = s.times.len() > 1 && first.1 > 3.0 * rest_max && rest_max > 0.0;
        let y_max =
            if clipped { rest_max } else { s.times.iter().map(|t| t.1).fold(0.0f64, f64::max) }.max(1e-6) * 1.15;
        let caption = if clipped {
            format!("Per-frame wall time (frame {}, the map initialisation: {:.1} s, off the scale)", first.0, first.1)
        } else {
            "Per-frame wall time".to_string()
        };
        let mut chart = ChartBuilder::on(root)
            .caption(caption, font(17))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(frames.0..frames.1, 0.0..y_max)?;
        chart
            .configure_mesh()
            .x_desc("frame")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_desc("seconds")
            .label_style(font(13))
            .axis_desc_style(font(15))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        let clip = |v: f64| v.min(y_max);
        let column = |t: &TimeRow, k: usize| [t.1, t.2, t.3][k];
        for (k, (name, color)) in
            [("total", BLACK), ("tracking", DARK_BLUE), ("mapping", ORANGE)].into_iter().enumerate()
        {
            chart
                .draw_series(LineSeries::new(
                    s.times.iter().map(|t| (t.0 as f64, clip(column(t, k)))),
                    color.stroke_width(2),
                ))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2)));
        }
        chart
            .draw_series(s.times.iter().filter(|t| t.4).map(|t| Circle::new((t.0 as f64, clip(t.1)), 4, RED.filled())))?
            .label("keyframe")
            .legend(|(x, y)| Circle::new((x + 12, y), 4, RED.filled()));
        legend(&mut chart)
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn viridis_ends_and_nan() {
        assert_eq!(viridis(0.0), VIRIDIS[0]);
        assert_eq!(viridis(1.0), VIRIDIS[8]);
        assert_eq!(viridis(2.0), VIRIDIS[8]);
        assert_eq!(viridis(f64::NAN), [128, 128, 128]);
        // Halfway between stops 4 and 5.
        let mid = viridis(4.5 / 8.0);
        assert_eq!(mid, [36, 159, 135]);
    }

    #[test]
    fn ticks_and_rounding_by_hand() {
        // 0.93 / 6 = 0.155 → the next nice step is 0.2; 37 / 6 = 6.2 → 10; 5 / 5 = 1 → 1.
        assert!((tick_step(0.93, 6) - 0.2).abs() < 1e-12);
        assert!((tick_step(37.0, 6) - 10.0).abs() < 1e-12);
        assert!((tick_step(5.0, 5) - 1.0).abs() < 1e-12);
        assert!((round_sig(0.1234, 2) - 0.12).abs() < 1e-12);
        assert!((round_sig(8.76, 2) - 8.8).abs() < 1e-12);
        assert_eq!(round_sig(0.0, 2), 0.0);
    }

    #[test]
    fn equal_aspect_gives_equal_metres_per_pixel() {
        let (x, y) = equal_aspect((0.0, 4.0), (0.0, 1.0), (800.0, 400.0));
        assert!(((x.1 - x.0) / 800.0 - (y.1 - y.0) / 400.0).abs() < 1e-12);
        assert_eq!(x, (0.0, 4.0));
        assert_eq!(y, (-0.5, 1.5));
    }
}
