//! `autombpo-learner report D`: plots and a markdown summary from a run dir.
//!
//! Learning curves (mean ± std over runs) of the controller against the
//! plain-MBPO baseline, the hyperparameter schedules the controller chose
//! (β, G, k over real steps), the histogram of model error on fresh real
//! transitions (the paper's Appendix B), the mean return of each stage, and a Welch
//! t-test of controller against baseline on the final-epoch returns. Other runs
//! — PBT (`pbt.json`: its best member at each epoch, and the members), RoR or
//! any other controller (`eval.json`, else its last stage) — are drawn beside
//! them with `--compare LABEL=DIR`. Every plot is written as PNG and SVG.

use std::path::{Path, PathBuf};

use autombpo_proto::config::Algorithm;
use autombpo_proto::{RunConfig, RunMode, Trajectory};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::store::{read_baseline, RunDir};

/// Fonts tried for the PNG text (SVG text needs none).
const FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// What the report wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub summary: PathBuf,
    pub plots: Vec<PathBuf>,
}

/// A named set of per-epoch curves (one per run).
#[derive(Debug, Clone, PartialEq)]
pub struct Curves {
    pub label: String,
    pub runs: Vec<Vec<f32>>,
}

impl Curves {
    fn mean_std(&self) -> Vec<(f64, f64)> {
        let epochs = self.runs.iter().map(Vec::len).min().unwrap_or(0);
        (0..epochs)
            .map(|e| {
                let xs: Vec<f64> = self.runs.iter().map(|r| r[e] as f64).collect();
                mean_var(&xs).map(|(m, v)| (m, v.sqrt())).unwrap_or((0.0, 0.0))
            })
            .collect()
    }

    fn finals(&self) -> Vec<f64> {
        self.runs.iter().filter_map(|r| r.last().map(|x| *x as f64)).collect()
    }
}

fn mean_var(xs: &[f64]) -> Option<(f64, f64)> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    Some((mean, var))
}

fn register_font() -> bool {
    for path in FONTS {
        if let Ok(bytes) = std::fs::read(path) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return true;
            }
        }
    }
    false
}

fn plot_err<E: std::fmt::Debug>(e: E) -> Error {
    Error::Usage(format!("plotting: {e:?}"))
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

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

const COLORS: [RGBColor; 7] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

fn draw_curves<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, title: &str, sets: &[Curves]) -> Result<()> {
    let stats: Vec<Vec<(f64, f64)>> = sets.iter().map(Curves::mean_std).collect();
    let epochs = stats.iter().map(Vec::len).max().unwrap_or(1).max(2);
    let (lo, hi) = range(stats.iter().flatten().flat_map(|(m, s)| [m - s, m + s]));
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..(epochs - 1) as f64, lo..hi)
        .map_err(plot_err)?;
    chart.configure_mesh().x_desc("epoch").y_desc("evaluation return").draw().map_err(plot_err)?;
    for (i, (set, stat)) in sets.iter().zip(&stats).enumerate() {
        let color = COLORS[i % COLORS.len()];
        let mut band: Vec<(f64, f64)> = stat.iter().enumerate().map(|(e, (m, s))| (e as f64, m + s)).collect();
        band.extend(stat.iter().enumerate().rev().map(|(e, (m, s))| (e as f64, m - s)));
        chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.2)))).map_err(plot_err)?;
        chart
            .draw_series(LineSeries::new(
                stat.iter().enumerate().map(|(e, (m, _))| (e as f64, *m)),
                color.stroke_width(2),
            ))
            .map_err(plot_err)?
            .label(format!("{} (n = {})", set.label, set.runs.len()))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(plot_err)?;
    Ok(())
}

/// One scheduled value of a hyper-step.
type StepValue = fn(&autombpo_proto::HyperStep) -> f64;

fn draw_schedules<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, runs: &[&Trajectory]) -> Result<()> {
    let panels = root.split_evenly((3, 1));
    let series: [(&str, StepValue); 3] = [
        ("real ratio β", |s| s.real_ratio as f64),
        ("policy updates G", |s| s.policy_updates as f64),
        ("rollout length k", |s| s.rollout_length as f64),
    ];
    let max_steps = runs.iter().flat_map(|t| t.steps.iter().map(|s| s.env_steps)).max().unwrap_or(1).max(1) as f64;
    for (panel, (name, get)) in panels.iter().zip(series) {
        let (lo, hi) = range(runs.iter().flat_map(|t| t.steps.iter().map(get)));
        let mut chart = ChartBuilder::on(panel)
            .caption(name, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..max_steps, lo..hi)
            .map_err(plot_err)?;
        chart.configure_mesh().x_desc("real steps").draw().map_err(plot_err)?;
        for (i, t) in runs.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            chart
                .draw_series(LineSeries::new(t.steps.iter().map(|s| (s.env_steps as f64, get(s))), color.mix(0.8)))
                .map_err(plot_err)?;
        }
    }
    Ok(())
}

fn draw_stages<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, means: &[(u32, f64)]) -> Result<()> {
    let n = means.len().max(2);
    let (lo, hi) = range(means.iter().map(|(_, m)| *m));
    let mut chart = ChartBuilder::on(root)
        .caption("mean return of each stage", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..(n - 1) as f64, lo..hi)
        .map_err(plot_err)?;
    chart.configure_mesh().x_desc("stage").y_desc("mean evaluation return").draw().map_err(plot_err)?;
    let points: Vec<(f64, f64)> = means.iter().map(|(s, m)| (*s as f64, *m)).collect();
    chart.draw_series(LineSeries::new(points.clone(), COLORS[0].stroke_width(2))).map_err(plot_err)?;
    chart.draw_series(points.into_iter().map(|p| Circle::new(p, 4, COLORS[0].filled()))).map_err(plot_err)?;
    Ok(())
}

/// Model-error histograms (share of transitions per bin), one colour per set.
fn draw_histogram<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, sets: &[(String, Vec<f32>)]) -> Result<()> {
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
    let mut chart = ChartBuilder::on(root)
        .caption("model error ‖ŝ′ − s′‖ on fresh real transitions", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..hi, 0f64..top)
        .map_err(plot_err)?;
    chart.configure_mesh().x_desc("‖ŝ′ − s′‖").y_desc("share of transitions").draw().map_err(plot_err)?;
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

/// Welch's t-test: (t, degrees of freedom, two-sided p).
pub fn welch(a: &[f64], b: &[f64]) -> Option<(f64, f64, f64)> {
    let (ma, va) = mean_var(a)?;
    let (mb, vb) = mean_var(b)?;
    let (na, nb) = (a.len() as f64, b.len() as f64);
    if na < 2.0 || nb < 2.0 {
        return None;
    }
    let se2 = va / na + vb / nb;
    if se2 <= 0.0 {
        return None;
    }
    let t = (ma - mb) / se2.sqrt();
    let df = se2.powi(2) / ((va / na).powi(2) / (na - 1.0) + (vb / nb).powi(2) / (nb - 1.0));
    let p = incomplete_beta(df / 2.0, 0.5, df / (df + t * t));
    Some((t, df, p))
}

/// Regularised incomplete beta I_x(a, b) by Lentz's continued fraction.
fn incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - incomplete_beta(b, a, 1.0 - x);
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = if d.abs() < tiny { 1.0 / tiny } else { 1.0 / d };
    let mut f = d;
    for m in 1..300 {
        let m = m as f64;
        for numerator in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + numerator * d;
            d = if d.abs() < tiny { 1.0 / tiny } else { 1.0 / d };
            c = 1.0 + numerator / c;
            if c.abs() < tiny {
                c = tiny;
            }
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-12 {
            break;
        }
    }
    (ln_front.exp() * f / a).clamp(0.0, 1.0)
}

/// ln Γ(x) (Lanczos, g = 7).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = G[0];
    for (i, g) in G.iter().enumerate().skip(1) {
        sum += g / (x + i as f64);
    }
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

fn curves_of(value: &serde_json::Value) -> Vec<Vec<f32>> {
    value
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|r| r.get("returns").unwrap_or(r).as_array())
                .map(|r| r.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect())
                .collect()
        })
        .unwrap_or_default()
}

fn read_json(path: &Path) -> Result<Option<serde_json::Value>> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            serde_json::from_str(&text).map(Some).map_err(|e| Error::Corrupt(format!("{}: {e}", path.display())))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// A PBT run's curves: the population's best member at each epoch, and every member.
fn pbt_curves(label: &str, pbt: &serde_json::Value) -> Vec<Curves> {
    let best: Vec<f32> = pbt["best_curve"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect())
        .unwrap_or_default();
    vec![
        Curves { label: format!("{label} (best member)"), runs: vec![best] },
        Curves { label: format!("{label} (members)"), runs: curves_of(&pbt["members"]) },
    ]
}

/// The curves another run dir contributes to the comparison, labelled `label`.
pub fn comparison_curves(label: &str, dir: &Path) -> Result<Vec<Curves>> {
    let sets = if let Some(pbt) = read_json(&dir.join("pbt.json"))? {
        pbt_curves(label, &pbt)
    } else if let Some(eval) = read_json(&dir.join("eval.json"))? {
        vec![Curves { label: format!("{label} (eval)"), runs: curves_of(&eval["controller_runs"]) }]
    } else if dir.join("stages.jsonl").is_file() {
        let run = RunDir::open(dir)?;
        let last: Vec<u64> = run.read_stages()?.last().map(|s| s.episodes.clone()).unwrap_or_default();
        let runs = run
            .load_trajectories()?
            .into_iter()
            .filter(|t| t.complete && t.mode == RunMode::Train && last.contains(&t.episode))
            .map(|t| t.epoch_returns.0)
            .collect();
        vec![Curves { label: format!("{label} (last stage)"), runs }]
    } else {
        Vec::new()
    };
    let sets: Vec<Curves> = sets.into_iter().filter(|c| !c.runs.is_empty()).collect();
    if sets.is_empty() {
        return Err(Error::Usage(format!(
            "{} has no learning curves (no pbt.json, eval.json or finished stage)",
            dir.display()
        )));
    }
    Ok(sets)
}

/// Renders the report of `run_dir` into `out` (default `<run_dir>/report`), with the curves of
/// other runs (`label=dir`) beside its own.
pub fn render(run_dir: &Path, out: Option<&Path>, compare: &[(String, PathBuf)]) -> Result<Report> {
    let dir = RunDir::open(run_dir)?;
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| run_dir.join("report"));
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    if !register_font() {
        tracing::warn!("no TrueType font found: PNG plots carry no text (SVGs do)");
    }
    let trajectories = dir.load_trajectories()?;
    let stages = dir.read_stages()?;
    let baseline = read_baseline(&dir.baseline_path())?;
    let eval = std::fs::read_to_string(run_dir.join("eval.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());

    // A run's controller is AutoMBPO's PPO or RoR's value learner (its resolved config says).
    let method = match dir.read_config().ok().and_then(|t| RunConfig::resolve("paper-hopper", Some(&t), &[]).ok()) {
        Some(c) if c.learner.algorithm == Algorithm::Ror => "RoR",
        _ => "AutoMBPO",
    };
    let last_stage_episodes: Vec<u64> = stages.last().map(|s| s.episodes.clone()).unwrap_or_default();
    let controller_runs: Vec<&Trajectory> = trajectories
        .iter()
        .filter(|t| {
            matches!(t.mode, RunMode::Train | RunMode::Eval)
                && (last_stage_episodes.is_empty() || last_stage_episodes.contains(&t.episode))
        })
        .collect();
    let mut controller = Curves {
        label: format!("{method} (last stage)"),
        runs: controller_runs.iter().map(|t| t.epoch_returns.0.clone()).collect(),
    };
    let mut fixed =
        Curves { label: "MBPO (baseline)".into(), runs: baseline.as_ref().map(|b| b.runs.clone()).unwrap_or_default() };
    if let Some(eval) = &eval {
        let runs = |key: &str| -> Vec<Vec<f32>> {
            eval[key]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|r| r["returns"].as_array())
                        .map(|r| r.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect())
                        .collect()
                })
                .unwrap_or_default()
        };
        controller = Curves { label: format!("{method} (eval)"), runs: runs("controller_runs") };
        fixed = Curves { label: "MBPO (same seeds)".into(), runs: runs("fixed_runs") };
    }
    let env = baseline
        .as_ref()
        .map(|b| b.env.clone())
        .or_else(|| trajectories.first().map(|t| t.env.clone()))
        .unwrap_or_default();

    let mut plots = Vec::new();
    let mut sets: Vec<Curves> = [controller, fixed].into_iter().filter(|c| !c.runs.is_empty()).collect();
    let welch_pair = match sets.as_slice() {
        [c, f] => (c.finals(), f.finals()),
        _ => (vec![], vec![]),
    };
    if let Some(pbt) = read_json(&run_dir.join("pbt.json"))? {
        sets.extend(pbt_curves("PBT", &pbt).into_iter().filter(|c| !c.runs.is_empty()));
    }
    for (label, dir) in compare {
        sets.extend(comparison_curves(label, dir)?);
    }
    if !sets.is_empty() {
        let title = format!("{env}: learning curves (mean ± std)");
        plots.extend(both!(out, "learning_curves", (900, 540), |root| draw_curves(&root, &title, &sets)));
    }
    let scheduled: Vec<&Trajectory> = controller_runs.iter().copied().filter(|t| !t.steps.is_empty()).collect();
    if !scheduled.is_empty() {
        plots.extend(both!(out, "schedules", (900, 900), |root| draw_schedules(&root, &scheduled)));
    }
    let baseline_dir = run_dir.join("baseline");
    let baseline_runs = if baseline_dir.join("trajectories").is_dir() {
        RunDir::open(&baseline_dir)?.load_trajectories()?
    } else {
        vec![]
    };
    let errors: Vec<(String, Vec<f32>)> = [
        (method.to_string(), controller_runs.iter().flat_map(|t| t.model_errors.0.iter().copied()).collect::<Vec<_>>()),
        ("MBPO".to_string(), baseline_runs.iter().flat_map(|t| t.model_errors.0.iter().copied()).collect()),
    ]
    .into_iter()
    .filter(|(_, e)| !e.is_empty())
    .collect();
    if !errors.is_empty() {
        plots.extend(both!(out, "model_error", (900, 540), |root| draw_histogram(&root, &errors)));
    }
    let means: Vec<(u32, f64)> = stages.iter().map(|s| (s.stage, s.mean_return)).collect();
    if !means.is_empty() {
        plots.extend(both!(out, "stage_returns", (900, 540), |root| draw_stages(&root, &means)));
    }

    let mut md =
        format!("# AutoMBPO report: {}\n\nenv: `{env}`; run dir: `{}`\n\n", run_dir.display(), run_dir.display());
    for plot in plots.iter().filter(|p| p.extension().is_some_and(|e| e == "png")) {
        let name = plot.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        md.push_str(&format!("![{name}]({name}) ([svg]({}))\n\n", name.replace(".png", ".svg")));
    }
    md.push_str("## Stages\n\n| stage | episodes | ε | mean return | best so far | PPO loss | clip fraction |\n|---|---|---|---|---|---|---|\n");
    for s in &stages {
        md.push_str(&format!(
            "| {} | {:?} | {:.2} | {:.1} | {:.1} | {:.4} | {:.3} |\n",
            s.stage, s.episodes, s.epsilon, s.mean_return, s.best_return, s.ppo_loss, s.clip_fraction
        ));
    }
    md.push_str("\n## Controller against baseline (final-epoch return, Welch's t-test)\n\n");
    md.push_str("| env | controller mean | n | baseline mean | n | t | df | p |\n|---|---|---|---|---|---|---|---|\n");
    let (a, b) = welch_pair;
    let fmt_mean = |xs: &[f64]| mean_var(xs).map(|(m, _)| format!("{m:.1}")).unwrap_or_else(|| "-".into());
    let test = welch(&a, &b)
        .map(|(t, df, p)| format!("{t:.3} | {df:.1} | {p:.4}"))
        .unwrap_or_else(|| "- | - | - (needs ≥ 2 runs on each side)".into());
    md.push_str(&format!("| {env} | {} | {} | {} | {} | {test} |\n", fmt_mean(&a), a.len(), fmt_mean(&b), b.len()));
    md.push_str(
        "\n## Every curve (final-epoch return)\n\n| curve | runs | epochs | mean | std |\n|---|---|---|---|---|\n",
    );
    for set in &sets {
        let finals = set.finals();
        let (mean, std) = mean_var(&finals)
            .map(|(m, v)| (format!("{m:.1}"), format!("{:.1}", v.sqrt())))
            .unwrap_or(("-".into(), "-".into()));
        let epochs = set.runs.iter().map(Vec::len).min().unwrap_or(0);
        md.push_str(&format!("| {} | {} | {epochs} | {mean} | {std} |\n", set.label, set.runs.len()));
    }
    let summary = out.join("summary.md");
    crate::store::write_atomic(&summary, md.as_bytes())?;
    Ok(Report { summary, plots })
}

/// The published per-epoch returns of plain MBPO (`reference/mbpo_curves.csv`: `env,epoch,return`,
/// `#` comments) for `env`.
pub fn reference_curve(csv: &Path, env: &str) -> Result<Vec<f32>> {
    let text = std::fs::read_to_string(csv).map_err(|e| Error::io(csv, e))?;
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("env,") {
            continue;
        }
        let bad = || Error::Corrupt(format!("{}:{}: `{line}` is not env,epoch,return", csv.display(), n + 1));
        let mut cols = line.split(',');
        let (Some(name), Some(epoch), Some(ret)) = (cols.next(), cols.next(), cols.next()) else { return Err(bad()) };
        if name == env {
            let epoch: usize = epoch.trim().parse().map_err(|_| bad())?;
            let ret: f32 = ret.trim().parse().map_err(|_| bad())?;
            points.push((epoch, ret));
        }
    }
    points.sort_by_key(|p| p.0);
    if points.is_empty() {
        return Err(Error::Usage(format!("{} has no curve for {env}", csv.display())));
    }
    if points.iter().enumerate().any(|(i, p)| p.0 != i) {
        return Err(Error::Corrupt(format!("{}: the epochs of {env} are not 0, 1, 2, ...", csv.display())));
    }
    Ok(points.into_iter().map(|p| p.1).collect())
}

/// The per-run curves of a finished baseline, from the `baseline.json` that `autombpo-learner
/// baseline` writes beside its run dir `dir`. It is JSON, so it still reads when the run's
/// trajectory files are frames of another wire-format version.
fn finished_baseline(dir: &Path) -> Result<Option<Vec<Vec<f32>>>> {
    let Some(parent) = dir.parent() else { return Ok(None) };
    Ok(read_baseline(&parent.join("baseline.json"))?.map(|b| b.runs).filter(|runs| !runs.is_empty()))
}

/// The learning curves of the plain-MBPO runs in `dir` (a baseline run dir), one per seed: the
/// finished run, else the longest part handed in by a stopped one; and how many are unfinished.
fn fixed_runs(dir: &Path) -> Result<(Vec<Vec<f32>>, usize)> {
    if !dir.join("trajectories").is_dir() {
        return Err(Error::Usage(format!("{} is not a run dir (no trajectories/)", dir.display())));
    }
    let run = RunDir::open(dir)?;
    let mut runs: Vec<(u64, bool, Vec<f32>)> = run
        .load_trajectories()?
        .into_iter()
        .filter(|t| t.mode == RunMode::Fixed && !t.epoch_returns.is_empty())
        .map(|t| (t.seed, t.complete, t.epoch_returns.0))
        .collect();
    // Per seed: complete first, then the longest.
    runs.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)).then(b.2.len().cmp(&a.2.len())));
    runs.dedup_by_key(|r| r.0);
    let unfinished = runs.iter().filter(|r| !r.1).count();
    Ok((runs.into_iter().map(|r| r.2).collect(), unfinished))
}

/// Plain MBPO on this system against the published curve: a plot per env and a markdown table of
/// the per-epoch gap. `runs` are (env, baseline run dir) pairs.
pub fn learning_report(runs: &[(String, PathBuf)], reference: &Path, out: &Path) -> Result<(String, Vec<PathBuf>)> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    register_font();
    let mut md = String::new();
    let mut plots = Vec::new();
    for (env, dir) in runs {
        let reference_curve = reference_curve(reference, env)?;
        let (runs, unfinished) = match finished_baseline(dir)? {
            Some(runs) => (runs, 0),
            None => fixed_runs(dir)?,
        };
        let ours = Curves { label: "this MBPO".into(), runs };
        let published = Curves { label: "published MBPO".into(), runs: vec![reference_curve.clone()] };
        let stats = ours.mean_std();
        let name = format!("learning_{}", env.to_lowercase());
        let title = format!("{env}: plain MBPO against the published curve");
        let sets = [ours.clone(), published];
        plots.extend(both!(out, name, (900, 540), |root| draw_curves(&root, &title, &sets)));
        md.push_str(&format!(
            "### {env}\n\n{} run(s) in `{}`, {unfinished} of them unfinished (the epochs handed in so far; \
             the same command continues them); plot `{name}.png`.\n\n",
            ours.runs.len(),
            dir.display()
        ));
        md.push_str("| epoch | this MBPO (mean ± std) | published | gap | ratio |\n|---|---|---|---|---|\n");
        for (epoch, (mean, std)) in stats.iter().enumerate() {
            let Some(reference) = reference_curve.get(epoch).map(|r| *r as f64) else { break };
            md.push_str(&format!(
                "| {epoch} | {mean:.1} ± {std:.1} | {reference:.1} | {:+.1} | {:.2} |\n",
                mean - reference,
                mean / reference
            ));
        }
        md.push('\n');
    }
    Ok((md, plots))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_csv_reads_per_env_and_refuses_gaps() {
        let dir = std::env::temp_dir().join(format!("autombpo-ref-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("ref.csv");
        std::fs::write(&csv, "# note\nenv,epoch,return\nHopper,1,20\nHopper,0,10.5\nAnt,0,3\n").unwrap();
        assert_eq!(reference_curve(&csv, "Hopper").unwrap(), vec![10.5, 20.0]);
        assert_eq!(reference_curve(&csv, "Ant").unwrap(), vec![3.0]);
        std::fs::write(&csv, "Hopper,0,1\nHopper,2,3\n").unwrap();
        assert!(reference_curve(&csv, "Hopper").is_err());
        std::fs::write(&csv, "Hopper,zero,1\n").unwrap();
        assert!(reference_curve(&csv, "Hopper").is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_finished_baseline_reports_from_its_json_whatever_its_trajectories_hold() {
        let root = std::env::temp_dir().join(format!("autombpo-learning-{}", std::process::id()));
        let run_dir = root.join("baseline");
        std::fs::create_dir_all(run_dir.join("trajectories")).unwrap();
        // A trajectory frame of a wire-format version this build does not read.
        std::fs::write(run_dir.join("trajectories").join("ep000000-0.bin"), [0xff; 16]).unwrap();
        let csv = root.join("ref.csv");
        std::fs::write(&csv, "env,epoch,return\nHopper,0,100\nHopper,1,200\n").unwrap();
        let reported = || learning_report(&[("Hopper".into(), run_dir.clone())], &csv, &root.join("out"));
        assert!(reported().is_err(), "an unfinished run is read from its trajectories");
        let baseline = crate::store::Baseline {
            preset: "paper-hopper".into(),
            env: "Hopper".into(),
            curve: vec![150.0, 300.0],
            runs: vec![vec![100.0, 200.0], vec![200.0, 400.0]],
        };
        crate::store::write_baseline(&root.join("baseline.json"), &baseline).unwrap();
        let (markdown, plots) = reported().unwrap();
        assert!(markdown.contains("2 run(s)"), "{markdown}");
        assert!(markdown.contains("| 1 | 300.0 ± 141.4 | 200.0 | +100.0 | 1.50 |"), "{markdown}");
        assert!(plots.iter().all(|p| p.exists()));
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn welch_matches_a_hand_computed_case() {
        // a: mean 2, var 1 (n 3); b: mean 5, var 1 (n 3) → t = −3/√(2/3) = −3.674, df = 4, p ≈ 0.0213.
        let (t, df, p) = welch(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0]).unwrap();
        assert!((t + 3.674_234).abs() < 1e-5, "{t}");
        assert!((df - 4.0).abs() < 1e-9, "{df}");
        assert!((p - 0.021_311).abs() < 1e-4, "{p}");
        assert!(welch(&[1.0], &[2.0, 3.0]).is_none());
    }
}
