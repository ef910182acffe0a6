//! Race pictures (the track's edges, the ego's path coloured by speed over a band where it planned in SA,
//! the other cars' paths in grey) and the report's bar and line charts.
//! PNG or SVG by the file's extension. The font is embedded (Noto Sans), so text renders on machines
//! with no fonts installed.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use lap_planner::track::Track;
use lap_proto::Mode;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, HSLColor, register_font};

use crate::race::{RaceResult, RaceTrace};
use crate::setup;

const SIZE: (u32, u32) = (1400, 1100);
/// The strip on the right that holds the speed scale, px.
const LEGEND_WIDTH: u32 = 170;
/// Under the ego's path where it planned in SA mode.
const SA_BAND: RGBColor = RGBColor(255, 200, 60);
/// The bars of bar charts.
const BAR: RGBColor = RGBColor(70, 110, 180);

/// Draws `trace` on `track` into `path` (.png or .svg), titled from `result`.
pub fn race_plot(path: &Path, track: &Track, trace: &RaceTrace, result: &RaceResult) -> Result<()> {
    embedded_font()?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or_default().to_ascii_lowercase();
    let drawn = match ext.as_str() {
        "png" => draw(BitMapBackend::new(path, SIZE).into_drawing_area(), track, trace, result),
        "svg" => draw(SVGBackend::new(path, SIZE).into_drawing_area(), track, trace, result),
        _ => bail!("cannot plot to {}: the file name must end in .png or .svg", path.display()),
    };
    drawn.with_context(|| format!("drawing {}", path.display()))
}

fn embedded_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, notosans::REGULAR_TTF).is_ok());
    if ok { Ok(()) } else { Err(anyhow!("the embedded font did not load")) }
}

/// Blue (slow) to red (fast).
fn speed_colour(v: f64, lo: f64, hi: f64) -> HSLColor {
    let t = ((v - lo) / (hi - lo).max(1e-9)).clamp(0.0, 1.0);
    HSLColor(0.66 * (1.0 - t), 0.9, 0.45)
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    track: &Track,
    trace: &RaceTrace,
    result: &RaceResult,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let (area, legend) = root.split_horizontally(SIZE.0 - LEGEND_WIDTH);
    let edge = |side: f64| -> Vec<(f64, f64)> {
        let mut pts: Vec<(f64, f64)> = track
            .points()
            .iter()
            .map(|p| {
                let (x, y, _) = track.to_world(p.s, side * if side > 0.0 { p.width_left } else { p.width_right });
                (x, y)
            })
            .collect();
        pts.extend(pts.first().copied());
        pts
    };
    let (left, right) = (edge(1.0), edge(-1.0));

    // Equal scale on both axes: pad the track's box to the picture's aspect ratio.
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in left.iter().chain(&right) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    let plot_aspect = f64::from(SIZE.0 - LEGEND_WIDTH - 120) / f64::from(SIZE.1 - 120);
    let (w, h) = ((x1 - x0) * 1.04, (y1 - y0) * 1.04);
    let (w, h) = if w / h > plot_aspect { (w, w / plot_aspect) } else { (h * plot_aspect, h) };
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));

    let lap = result.lap_time_s.map_or("no lap finished".to_string(), |t| format!("best lap {t:.2} s"));
    let title = format!(
        "{} ({:.0} m), {}: {lap}, max {:.0} km/h, {} collisions ({} at fault), {} off-track",
        result.track,
        result.track_length_m,
        setup::planner_name(result.planner, result.switcher, result.fixed),
        result.max_speed_kmh,
        result.collisions,
        result.collisions_at_fault,
        result.off_track_events
    );
    let mut chart = ChartBuilder::on(&area)
        .caption(title, ("sans-serif", 26))
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(cx - w / 2.0..cx + w / 2.0, cy - h / 2.0..cy + h / 2.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(err)?;
    for side in [left, right] {
        chart.draw_series(LineSeries::new(side, BLACK.stroke_width(2))).map_err(err)?;
    }
    for path in &trace.others {
        chart
            .draw_series(path.iter().map(|&(x, y)| Circle::new((x, y), 2, RGBColor(150, 150, 150).filled())))
            .map_err(err)?;
    }
    let (lo, hi) = trace.ego.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p.speed), hi.max(p.speed)));
    // SA stretches: a wide band under the path.
    chart
        .draw_series(
            trace.ego.windows(2).filter(|seg| seg[0].mode == Some(Mode::Sa)).map(|seg| {
                PathElement::new(vec![(seg[0].x, seg[0].y), (seg[1].x, seg[1].y)], SA_BAND.stroke_width(11))
            }),
        )
        .map_err(err)?;
    chart
        .draw_series(trace.ego.windows(2).map(|seg| {
            let colour = speed_colour(0.5 * (seg[0].speed + seg[1].speed), lo, hi);
            PathElement::new(vec![(seg[0].x, seg[0].y), (seg[1].x, seg[1].y)], colour.stroke_width(3))
        }))
        .map_err(err)?;
    if let Some(p) = trace.ego.first() {
        chart.draw_series(std::iter::once(Circle::new((p.x, p.y), 7, BLACK.filled()))).map_err(err)?;
    }
    chart
        .draw_series(
            trace
                .others
                .iter()
                .filter_map(|p| p.last())
                .map(|&(x, y)| Circle::new((x, y), 5, RGBColor(90, 90, 90).filled())),
        )
        .map_err(err)?;

    // Speed scale: a vertical bar in the legend strip, fast at the top.
    if lo <= hi {
        let (bx, top, bar) = (30, 120, 600);
        for k in 0..bar {
            let c = speed_colour(hi - (hi - lo) * f64::from(k) / f64::from(bar - 1), lo, hi);
            legend.draw(&Rectangle::new([(bx, top + k), (bx + 24, top + k + 1)], c.filled())).map_err(err)?;
        }
        let style = ("sans-serif", 16).into_font().color(&BLACK);
        legend.draw(&Text::new("ego speed", (bx - 10, top - 50), style.clone())).map_err(err)?;
        legend.draw(&Text::new(format!("{:.0} km/h", hi * 3.6), (bx + 30, top - 8), style.clone())).map_err(err)?;
        legend
            .draw(&Text::new(format!("{:.0} km/h", lo * 3.6), (bx + 30, top + bar - 8), style.clone()))
            .map_err(err)?;
        legend.draw(&Text::new("grey: other cars", (bx - 10, top + bar + 40), style.clone())).map_err(err)?;
        if trace.ego.iter().any(|p| p.mode == Some(Mode::Sa)) {
            let y = top + bar + 80;
            legend.draw(&Rectangle::new([(bx - 10, y), (bx + 14, y + 10)], SA_BAND.filled())).map_err(err)?;
            legend.draw(&Text::new("SA mode", (bx + 20, y - 3), style)).map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Horizontal bars, one per row, labelled with their values, into a PNG.
pub fn bar_chart(path: &Path, title: &str, axis: &str, rows: &[(String, f64)], unit: &str) -> Result<()> {
    let rows: Vec<Bar> = rows.iter().map(|(n, v)| (n.clone(), *v, None)).collect();
    bars(path, title, axis, &rows, unit)
}

/// [`bar_chart`] with each value's interval drawn as a whisker and printed beside it.
pub fn interval_chart(
    path: &Path,
    title: &str,
    axis: &str,
    rows: &[(String, f64, (f64, f64))],
    unit: &str,
) -> Result<()> {
    let rows: Vec<Bar> = rows.iter().map(|(n, v, i)| (n.clone(), *v, Some(*i))).collect();
    bars(path, title, axis, &rows, unit)
}

/// A bar's name, value and interval.
type Bar = (String, f64, Option<(f64, f64)>);

fn bars(path: &Path, title: &str, axis: &str, rows: &[Bar], unit: &str) -> Result<()> {
    embedded_font()?;
    let root = BitMapBackend::new(path, (1200, 120 + 60 * rows.len().max(1) as u32)).into_drawing_area();
    let err = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
    root.fill(&WHITE).map_err(err)?;
    let reach = |r: &Bar| r.2.map_or(r.1, |(_, high)| high.max(r.1));
    let top = rows.iter().map(reach).filter(|v| v.is_finite()).fold(0.0, f64::max).max(1e-9) * 1.25;
    let n = rows.len() as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 26))
        .margin(20)
        .x_label_area_size(40)
        .build_cartesian_2d(0.0..top, 0.0..n.max(1.0))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_y_axis()
        .disable_mesh()
        .x_desc(axis)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(err)?;
    for (k, (name, value, interval)) in rows.iter().enumerate() {
        let y = n - k as f64 - 1.0;
        chart
            .draw_series(std::iter::once(Rectangle::new([(0.0, y + 0.15), (*value, y + 0.85)], BAR.filled())))
            .map_err(err)?;
        let mut label = format!("{name}: {value:.2}{unit}");
        if let Some((low, high)) = interval {
            let whisker = vec![(low.max(0.0), y + 0.5), (*high, y + 0.5)];
            chart.draw_series(std::iter::once(PathElement::new(whisker, BLACK.stroke_width(2)))).map_err(err)?;
            label.push_str(&format!(" ({low:.2}-{high:.2})"));
        }
        let style = ("sans-serif", 18).into_font().color(&BLACK);
        chart.draw_series(std::iter::once(Text::new(label, (top * 0.01, y + 0.7), style))).map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// One line with markers per series of (x, y) points, into a PNG.
pub fn line_chart(path: &Path, title: &str, axes: (&str, &str), series: &[(String, Vec<(f64, f64)>)]) -> Result<()> {
    embedded_font()?;
    let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
    let err = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
    root.fill(&WHITE).map_err(err)?;
    let points = || series.iter().flat_map(|s| s.1.iter().copied());
    let (x0, x1) = points().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
    let y1 = points().fold(0.0, |hi: f64, p| hi.max(p.1)).max(1e-9) * 1.1;
    let (x0, x1) = if x0 <= x1 { (x0 - 0.3, x1 + 0.3) } else { (0.0, 1.0) };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 26))
        .margin(20)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, 0.0..y1)
        .map_err(err)?;
    chart.configure_mesh().x_desc(axes.0).y_desc(axes.1).label_style(("sans-serif", 16)).draw().map_err(err)?;
    for (k, (name, line)) in series.iter().enumerate() {
        let colour = Palette99::pick(k).to_rgba();
        chart
            .draw_series(LineSeries::new(line.iter().copied(), colour.stroke_width(3)))
            .map_err(err)?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3)));
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 5, colour.filled()))).map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 18))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}
