//! The drawings of a report: learning curves (mean and 95 % band), the schedules a controller
//! chose, stage returns, model-error histograms; every one written as PNG and SVG.

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::curves::{band, BandPoint, Curves};
use crate::error::{Error, Result};

pub const COLORS: [RGBColor; 7] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

/// Registers the font of the PNG text (SVG text needs none): DejaVu Sans, compiled into the
/// binary (the `dejavu` crate), so plots carry text on a machine with no fonts installed.
pub fn register_font() -> Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
        .map_err(|_| Error::Plot("the embedded DejaVu Sans font did not load".into()))
}

pub fn plot_err<E: std::fmt::Debug>(e: E) -> Error {
    Error::Plot(format!("{e:?}"))
}

/// Writes `name`.png and `name`.svg with the same drawing (`$draw` sees `$root` as each backend's area).
macro_rules! both {
    ($out:expr, $name:expr, $size:expr, |$root:ident| $draw:expr) => {{
        let png = $out.join(format!("{}.png", $name));
        let svg = $out.join(format!("{}.svg", $name));
        {
            let $root = BitMapBackend::new(&png, $size).into_drawing_area();
            $root.fill(&WHITE).map_err(plot_err)?;
            $draw?;
            $root.present().map_err(plot_err)?;
        }
        {
            let $root = SVGBackend::new(&svg, $size).into_drawing_area();
            $root.fill(&WHITE).map_err(plot_err)?;
            $draw?;
            $root.present().map_err(plot_err)?;
        }
        vec![png, svg]
    }};
}
pub(crate) use both;

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

/// Up to this many runs a set is drawn run by run: a t band over so few spans far more than the
/// runs do (n = 2: ±12.7 standard errors) and says less than the runs themselves.
pub const FEW_RUNS: usize = 3;

/// The legend of a set of runs: n, and where it falls when some runs are shorter.
fn legend(label: &str, stats: &[BandPoint], unit: &str) -> String {
    let first = stats.first().map(|s| s.n).unwrap_or(0);
    match stats.iter().position(|s| s.n < first) {
        Some(j) => format!("{label} (n = {first}, {} from {unit} {j})", stats[stats.len() - 1].n),
        None => format!("{label} (n = {first})"),
    }
}

/// A chart with f64 axes, as every plot here draws on.
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A titled chart over `x` × `y` with its mesh and axis names drawn.
fn chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    (title, size): (&str, u32),
    (x, y): (std::ops::Range<f64>, std::ops::Range<f64>),
    (x_desc, y_desc): (&str, &str),
) -> Result<Chart<'a, DB>> {
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", size))
        .margin(if size > 20 { 12 } else { 8 })
        .x_label_area_size(if size > 20 { 40 } else { 30 })
        .y_label_area_size(if size > 20 { 60 } else { 50 })
        .build_cartesian_2d(x, y)
        .map_err(plot_err)?;
    chart.configure_mesh().x_desc(x_desc).y_desc(y_desc).draw().map_err(plot_err)?;
    Ok(chart)
}

/// A chart's mean line with its band (the 95 % interval, clipped to the runs).
fn draw_bands<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    color: RGBColor,
    label: Option<String>,
    stats: &[BandPoint],
) -> Result<()> {
    let mut area: Vec<(f64, f64)> = stats.iter().map(|s| (s.x, s.high)).collect();
    area.extend(stats.iter().rev().map(|s| (s.x, s.low)));
    chart.draw_series(std::iter::once(Polygon::new(area, color.mix(0.2)))).map_err(plot_err)?;
    draw_mean(chart, color, label, stats)
}

/// A chart's mean line, labelled.
fn draw_mean<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    color: RGBColor,
    label: Option<String>,
    stats: &[BandPoint],
) -> Result<()> {
    let line = chart
        .draw_series(LineSeries::new(stats.iter().map(|s| (s.x, s.mean)), color.stroke_width(2)))
        .map_err(plot_err)?;
    if let Some(label) = label {
        line.label(label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    Ok(())
}

/// Learning curves: per set, the mean evaluation return per epoch with its band, or, for a set
/// of at most [`FEW_RUNS`] runs, each run itself beside the mean. The axes follow what is drawn.
pub fn draw_curves<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, title: &str, sets: &[Curves]) -> Result<()> {
    let stats: Vec<Vec<BandPoint>> = sets.iter().map(Curves::per_epoch).collect();
    let epochs = stats.iter().map(Vec::len).max().unwrap_or(1).max(2);
    let runs = sets.iter().flat_map(|s| s.runs.iter().flatten().map(|&y| f64::from(y)));
    let (lo, hi) = range(stats.iter().flatten().flat_map(|s| [s.low, s.high]).chain(runs));
    let mut chart = chart(root, (title, 22), (0f64..(epochs - 1) as f64, lo..hi), ("epoch", "evaluation return"))?;
    for (i, (set, stat)) in sets.iter().zip(&stats).enumerate() {
        let color = COLORS[i % COLORS.len()];
        let label = Some(legend(&set.label, stat, "epoch"));
        if set.runs.len() <= FEW_RUNS {
            for run in &set.runs {
                let points = run.iter().enumerate().map(|(e, &y)| (e as f64, f64::from(y)));
                chart.draw_series(LineSeries::new(points, color.mix(0.45).stroke_width(1))).map_err(plot_err)?;
            }
            draw_mean(&mut chart, color, label, stat)?;
        } else {
            draw_bands(&mut chart, color, label, stat)?;
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(plot_err)?;
    Ok(())
}

/// One knob of the schedules figure: the controller's runs (points over real steps) and the
/// fixed schedule's values at the same steps.
pub struct Knob {
    pub name: &'static str,
    pub runs: Vec<Vec<(f64, f64)>>,
    pub fixed: Vec<(f64, f64)>,
}

/// The schedules: per knob, the controller's mean over its runs with a 95 % band, and MBPO's
/// fixed schedule dashed.
pub fn draw_schedules<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, method: &str, knobs: &[Knob]) -> Result<()> {
    let panels = root.split_evenly((knobs.len(), 1));
    for (panel, knob) in panels.iter().zip(knobs) {
        let stats = band(&knob.runs);
        let max_x = stats.iter().map(|s| s.x).chain(knob.fixed.iter().map(|p| p.0)).fold(1.0, f64::max);
        let (lo, hi) = range(stats.iter().flat_map(|s| [s.low, s.high]).chain(knob.fixed.iter().map(|p| p.1)));
        let mut chart = chart(panel, (knob.name, 18), (0f64..max_x, lo..hi), ("real steps", ""))?;
        draw_bands(&mut chart, COLORS[0], Some(legend(method, &stats, "point")), &stats)?;
        if !knob.fixed.is_empty() {
            let color = COLORS[1];
            chart
                .draw_series(DashedLineSeries::new(knob.fixed.iter().copied(), 6, 4, color.stroke_width(2)))
                .map_err(plot_err)?
                .label("MBPO (fixed)")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }
    Ok(())
}

pub fn draw_stages<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, means: &[(u32, f64)]) -> Result<()> {
    let n = means.len().max(2);
    let (lo, hi) = range(means.iter().map(|(_, m)| *m));
    let mut chart = chart(
        root,
        ("mean return of each stage", 22),
        (0f64..(n - 1) as f64, lo..hi),
        ("stage", "mean evaluation return"),
    )?;
    let points: Vec<(f64, f64)> = means.iter().map(|(s, m)| (*s as f64, *m)).collect();
    chart.draw_series(LineSeries::new(points.clone(), COLORS[0].stroke_width(2))).map_err(plot_err)?;
    chart.draw_series(points.into_iter().map(|p| Circle::new(p, 4, COLORS[0].filled()))).map_err(plot_err)?;
    Ok(())
}

/// Model-error histograms (share of transitions per bin), one colour per set.
pub fn draw_histogram<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, sets: &[(String, Vec<f32>)]) -> Result<()> {
    const BINS: usize = 30;
    let mut all: Vec<f32> = sets.iter().flat_map(|(_, e)| e.iter().copied()).filter(|x| x.is_finite()).collect();
    all.sort_by(f32::total_cmp);
    // The top 1% would stretch the axis over a long thin tail.
    let hi = all.get(all.len().saturating_sub(1) * 99 / 100).copied().unwrap_or(1.0).max(1e-6) as f64;
    let width = hi / BINS as f64;
    let shares: Vec<Vec<f64>> = sets
        .iter()
        .map(|(_, errors)| {
            let mut counts = vec![0.0; BINS];
            for e in errors.iter().filter(|x| x.is_finite()) {
                counts[((*e as f64 / width) as usize).min(BINS - 1)] += 1.0;
            }
            let n = errors.len().max(1) as f64;
            counts.into_iter().map(|c| c / n).collect()
        })
        .collect();
    let top = shares.iter().flatten().copied().fold(0.0, f64::max).max(1e-3) * 1.1;
    let mut chart = chart(
        root,
        ("model error ‖ŝ′ − s′‖ on fresh real transitions", 22),
        (0f64..hi, 0f64..top),
        ("‖ŝ′ − s′‖", "share of transitions"),
    )?;
    for (i, ((label, errors), share)) in sets.iter().zip(&shares).enumerate() {
        let color = COLORS[i % COLORS.len()];
        chart
            .draw_series(share.iter().enumerate().map(|(b, s)| {
                Rectangle::new([(b as f64 * width, 0.0), ((b + 1) as f64 * width, *s)], color.mix(0.45).filled())
            }))
            .map_err(plot_err)?
            .label(format!("{label} (n = {})", errors.len()))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], color.mix(0.45).filled()));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(plot_err)?;
    Ok(())
}
