//! `autombpo-report run D`: plots, a markdown summary and `summary.json` from a run dir.
//!
//! Learning curves (mean and 95 % band over runs) of the controller against plain MBPO, the
//! schedules the controller chose (β, G, k and model-training frequency over real steps, mean
//! and band over runs, MBPO's fixed schedule beside them: the paper's Figures 3 and 9), the
//! training hyper-episodes' curves by fifths of training (the paper's Figure 8), the histogram
//! of model error on fresh real transitions (Appendix B), the mean return and PPO statistics of
//! each stage, and Welch's t-test of controller against MBPO on the final-epoch returns. An
//! evaluation run (`eval.json`) finds its training run through the controller it evaluated.
//! Other runs — PBT (`pbt.json`), RoR or any other controller — are drawn beside them with
//! `--compare LABEL=DIR`.
//!
//! A tool beside the product: the learner and worker binaries carry none of it. This file holds
//! the schedules and [`render`]; `curves.rs` the curves and their bands over runs, `load.rs` reads the run dirs' JSON and curves,
//! `markdown.rs` writes the stage tables, `learning.rs` the plain-MBPO learning report against
//! the published curves.

mod curves;
mod error;
mod learning;
mod load;
mod markdown;
mod plot;
mod stats;

use std::path::{Path, PathBuf};

use autombpo_proto::config::Algorithm;
use autombpo_proto::{RunConfig, RunMode, Trajectory};
use plotters::prelude::*;

pub use curves::Curves;
pub use learning::{learning_report, reference_curve};
pub use load::comparison_curves;
use load::{curves_of, pbt_curves, read_json, training_dir};
use markdown::{mean_std_of, stage_table};
use plot::{both, draw_curves, draw_histogram, draw_schedules, draw_stages, plot_err, register_font, Knob};
pub use stats::{mean_ci95, mean_var, welch};

use autombpo_learner::store::{read_baseline, RunDir, StageRecord};
pub use error::{Error, Result};

/// What the report wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub summary: PathBuf,
    pub summary_json: PathBuf,
    pub plots: Vec<PathBuf>,
}

/// The training hyper-episodes (complete, in episode order) in five consecutive parts of
/// (nearly) equal size; fewer than five episodes make no fifths.
fn fifths(training: &[Trajectory]) -> Vec<Curves> {
    let mut runs: Vec<&Trajectory> =
        training.iter().filter(|t| t.mode == RunMode::Train && t.complete && !t.epoch_returns.is_empty()).collect();
    runs.sort_by_key(|t| t.episode);
    runs.dedup_by_key(|t| t.episode);
    if runs.len() < 5 {
        return Vec::new();
    }
    (0..5)
        .map(|i| {
            let part = &runs[i * runs.len() / 5..(i + 1) * runs.len() / 5];
            let (first, last) = (part[0].episode, part[part.len() - 1].episode);
            Curves {
                label: format!("fifth {} (episodes {first}–{last})", i + 1),
                runs: part.iter().map(|t| t.epoch_returns.0.clone()).collect(),
            }
        })
        .collect()
}

/// The schedules of `runs` per knob, and the fixed schedule of `config` at the same real steps.
fn knobs(runs: &[&Trajectory], config: Option<&RunConfig>) -> Vec<Knob> {
    let points = |get: fn(&autombpo_proto::HyperStep) -> f64| -> Vec<Vec<(f64, f64)>> {
        runs.iter().map(|t| t.steps.iter().map(|s| (s.env_steps as f64, get(s))).collect()).collect()
    };
    // Model trainings per 1000 real steps, per epoch, placed at the epoch's last hyper-step.
    let frequency: Vec<Vec<(f64, f64)>> = runs
        .iter()
        .map(|t| {
            let mut per_epoch: Vec<(f64, f64, f64)> = Vec::new();
            for s in &t.steps {
                match per_epoch.last_mut() {
                    Some(last) if last.0 == s.epoch as f64 => {
                        last.1 = s.env_steps as f64;
                        last.2 += s.model_trained as u8 as f64;
                    }
                    _ => per_epoch.push((s.epoch as f64, s.env_steps as f64, s.model_trained as u8 as f64)),
                }
            }
            let epoch_length = config.map(|c| c.mbpo.epoch_length as f64).unwrap_or(1000.0);
            per_epoch.into_iter().map(|(_, x, n)| (x, n * 1000.0 / epoch_length)).collect()
        })
        .collect();
    let grid: Vec<(f64, u32)> = runs
        .iter()
        .max_by_key(|t| t.steps.len())
        .map(|t| t.steps.iter().map(|s| (s.env_steps as f64, s.epoch)).collect())
        .unwrap_or_default();
    let fixed = |value: &dyn Fn(&RunConfig, u32) -> f64| -> Vec<(f64, f64)> {
        config.map(|c| grid.iter().map(|(x, epoch)| (*x, value(c, *epoch))).collect()).unwrap_or_default()
    };
    vec![
        Knob {
            name: "real ratio β",
            runs: points(|s| s.knobs.real_ratio as f64),
            fixed: fixed(&|c, _| c.mbpo.fixed.real_ratio as f64),
        },
        Knob {
            name: "policy updates G",
            runs: points(|s| s.knobs.policy_updates as f64),
            fixed: fixed(&|c, _| c.mbpo.fixed.policy_updates as f64),
        },
        Knob {
            name: "rollout length k",
            runs: points(|s| s.knobs.rollout_length as f64),
            fixed: fixed(&|c, e| c.mbpo.fixed.rollout_length(e) as f64),
        },
        Knob {
            name: "model trainings per 1000 real steps",
            runs: frequency,
            fixed: fixed(&|c, _| 1000.0 / c.mbpo.fixed_model_train_every.max(1) as f64),
        },
    ]
}

/// What a report reads from a run dir (and, for an evaluation, from its training run).
struct RunData {
    trajectories: Vec<Trajectory>,
    stages: Vec<StageRecord>,
    config: Option<RunConfig>,
    /// AutoMBPO's PPO or RoR's value learner, as the resolved config says.
    method: &'static str,
    env: String,
    /// The episodes of the controller's runs among `trajectories`: a training run's last
    /// stage (empty: every train or eval episode).
    last_stage_episodes: Vec<u64>,
    controller: Curves,
    fixed: Curves,
    training: Option<PathBuf>,
    training_runs: Vec<Trajectory>,
    training_stages: Vec<StageRecord>,
}

impl RunData {
    /// The controller's runs: the last stage's episodes of a training run, or an eval's.
    fn controller_runs(&self) -> impl Iterator<Item = &Trajectory> {
        controller_runs(&self.trajectories, &self.last_stage_episodes)
    }

    fn load(run_dir: &Path) -> Result<RunData> {
        let dir = RunDir::open(run_dir)?;
        let trajectories = dir.load_trajectories()?;
        let stages = dir.read_stages()?;
        let baseline = read_baseline(&dir.baseline_path())?;
        let eval = read_json(&run_dir.join("eval.json"))?;
        let config = dir.read_config().ok().and_then(|t| RunConfig::resolve("paper-hopper", Some(&t), &[]).ok());
        let method = match &config {
            Some(c) if c.learner.algorithm == Algorithm::Ror => "RoR",
            _ => "AutoMBPO",
        };
        let last_stage_episodes: Vec<u64> = stages.last().map(|s| s.episodes.clone()).unwrap_or_default();
        let mut controller = Curves {
            label: format!("{method} (last stage)"),
            runs: controller_runs(&trajectories, &last_stage_episodes).map(|t| t.epoch_returns.0.clone()).collect(),
        };
        let mut fixed = Curves {
            label: "MBPO (baseline)".into(),
            runs: baseline.as_ref().map(|b| b.runs.clone()).unwrap_or_default(),
        };
        if let Some(eval) = &eval {
            controller = Curves { label: format!("{method} (eval)"), runs: curves_of(&eval["controller_runs"]) };
            fixed = Curves { label: "MBPO (same seeds)".into(), runs: curves_of(&eval["fixed_runs"]) };
        }
        let env = config
            .as_ref()
            .map(|c| c.env.name.clone())
            .or_else(|| baseline.as_ref().map(|b| b.env.clone()))
            .or_else(|| trajectories.first().map(|t| t.env.clone()))
            .unwrap_or_default();
        let training = training_dir(run_dir, eval.as_ref());
        let (training_runs, training_stages) = match &training {
            Some(d) if d != run_dir => {
                let d = RunDir::open(d)?;
                (d.load_trajectories()?, d.read_stages()?)
            }
            Some(_) => (trajectories.clone(), stages.clone()),
            None => (Vec::new(), Vec::new()),
        };
        Ok(RunData {
            trajectories,
            stages,
            config,
            method,
            env,
            last_stage_episodes,
            controller,
            fixed,
            training,
            training_runs,
            training_stages,
        })
    }
}

fn controller_runs<'a>(trajectories: &'a [Trajectory], last_stage: &'a [u64]) -> impl Iterator<Item = &'a Trajectory> {
    trajectories.iter().filter(move |t| {
        matches!(t.mode, RunMode::Train | RunMode::Eval) && (last_stage.is_empty() || last_stage.contains(&t.episode))
    })
}

/// Renders the report of `run_dir` into `out` (default `<run_dir>/report`), with the curves of
/// other runs (`label=dir`) beside its own.
pub fn render(run_dir: &Path, out: Option<&Path>, compare: &[(String, PathBuf)]) -> Result<Report> {
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| run_dir.join("report"));
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    register_font()?;
    let run = RunData::load(run_dir)?;
    let mut sets: Vec<Curves> =
        [run.controller.clone(), run.fixed.clone()].into_iter().filter(|c| !c.runs.is_empty()).collect();
    if let Some(pbt) = read_json(&run_dir.join("pbt.json"))? {
        sets.extend(pbt_curves("PBT", &pbt).into_iter().filter(|c| !c.runs.is_empty()));
    }
    for (label, dir) in compare {
        sets.extend(comparison_curves(label, dir)?);
    }
    let parts = fifths(&run.training_runs);
    let plots = draw_plots(run_dir, &run, &sets, &parts, &out)?;
    let (md, summary_value) = summarise(run_dir, &run, &sets, &parts, &plots);
    let summary = out.join("summary.md");
    autombpo_learner::store::write_atomic(&summary, md.as_bytes())?;
    let summary_json = out.join("summary.json");
    let text =
        serde_json::to_string_pretty(&summary_value).map_err(|e| Error::Corrupt(format!("summary.json: {e}")))?;
    autombpo_learner::store::write_atomic(&summary_json, text.as_bytes())?;
    Ok(Report { summary, summary_json, plots })
}

/// Every plot there is data for, each as PNG and SVG.
fn draw_plots(run_dir: &Path, run: &RunData, sets: &[Curves], parts: &[Curves], out: &Path) -> Result<Vec<PathBuf>> {
    let (env, method) = (&run.env, run.method);
    let mut plots = Vec::new();
    if !sets.is_empty() {
        let title = format!("{env}: learning curves (mean; band: 95 % CI within the runs)");
        plots.extend(both!(out, "learning_curves", (900, 540), |root| draw_curves(&root, &title, sets)));
    }
    if !parts.is_empty() {
        let title = format!("{env}: training hyper-episodes by fifths (mean; 95 % CI within the runs)");
        plots.extend(both!(out, "training_fifths", (900, 540), |root| draw_curves(&root, &title, parts)));
    }
    let scheduled: Vec<&Trajectory> = run.controller_runs().filter(|t| !t.steps.is_empty()).collect();
    if !scheduled.is_empty() {
        let knobs = knobs(&scheduled, run.config.as_ref());
        let method = format!("{method} (mean; 95 % CI within the runs)");
        plots.extend(both!(out, "schedules", (900, 1100), |root| draw_schedules(&root, &method, &knobs)));
    }
    let baseline_dir = run_dir.join("baseline");
    let baseline_runs = if baseline_dir.join("trajectories").is_dir() {
        RunDir::open(&baseline_dir)?.load_trajectories()?
    } else {
        run.trajectories.iter().filter(|t| t.mode == RunMode::Fixed).cloned().collect()
    };
    let errors: Vec<(String, Vec<f32>)> = [
        (method.to_string(), run.controller_runs().flat_map(|t| t.model_errors.0.iter().copied()).collect()),
        ("MBPO".to_string(), baseline_runs.iter().flat_map(|t| t.model_errors.0.iter().copied()).collect::<Vec<_>>()),
    ]
    .into_iter()
    .filter(|(_, e)| !e.is_empty())
    .collect();
    if !errors.is_empty() {
        plots.extend(both!(out, "model_error", (900, 540), |root| draw_histogram(&root, &errors)));
    }
    let shown_stages = if run.training_stages.is_empty() { &run.stages } else { &run.training_stages };
    let means: Vec<(u32, f64)> = shown_stages.iter().map(|s| (s.stage, s.mean_return)).collect();
    if !means.is_empty() {
        plots.extend(both!(out, "stage_returns", (900, 540), |root| draw_stages(&root, &means)));
    }
    Ok(plots)
}

/// `summary.md` and `summary.json`: the controller against MBPO (Welch on the final-epoch
/// returns), every curve, the training fifths and the stage tables.
fn summarise(
    run_dir: &Path,
    run: &RunData,
    sets: &[Curves],
    parts: &[Curves],
    plots: &[PathBuf],
) -> (String, serde_json::Value) {
    let (env, method) = (&run.env, run.method);
    let (a, b) = (run.controller.finals(), run.fixed.finals());
    let test = welch(&a, &b);
    let hyper_step = run.config.as_ref().map(|c| c.hyper.hyper_step).unwrap_or(1);
    let mut md = format!("# {method} report: {}\n\nenv: `{env}`\n\n", run_dir.display());
    if let Some(t) = &run.training {
        md.push_str(&format!("training run: `{}`\n\n", t.display()));
    }
    for plot in plots.iter().filter(|p| p.extension().is_some_and(|e| e == "png")) {
        let name = plot.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        md.push_str(&format!("![{name}]({name}) ([svg]({}))\n\n", name.replace(".png", ".svg")));
    }
    md.push_str("## Controller against MBPO (final-epoch return, Welch's t-test)\n\n");
    md.push_str("| env | controller mean | n | MBPO mean | n | t | df | p |\n|---|---|---|---|---|---|---|---|\n");
    let fmt_mean = |xs: &[f64]| mean_var(xs).map(|(m, _)| format!("{m:.1}")).unwrap_or_else(|| "-".into());
    let shown_test = test
        .map(|(t, df, p)| format!("{t:.3} | {df:.1} | {p:.4}"))
        .unwrap_or_else(|| "- | - | - (needs ≥ 2 runs on each side, not all equal)".into());
    md.push_str(&format!(
        "| {env} | {} | {} | {} | {} | {shown_test} |\n",
        fmt_mean(&a),
        a.len(),
        fmt_mean(&b),
        b.len()
    ));
    md.push_str("\n## Every curve (final-epoch return)\n\n| curve | runs | epochs | mean | 95 % CI ± |\n|---|---|---|---|---|\n");
    for set in sets {
        let finals = set.finals();
        let (mean, half) =
            mean_ci95(&finals).map(|(m, h)| (format!("{m:.1}"), format!("{h:.1}"))).unwrap_or(("-".into(), "-".into()));
        let epochs = set.runs.iter().map(Vec::len).max().unwrap_or(0);
        md.push_str(&format!("| {} | {} | {epochs} | {mean} | {half} |\n", set.label, set.runs.len()));
    }
    let fifth_rows = fifth_rows(parts);
    if !fifth_rows.is_empty() {
        md.push_str("\n## Training hyper-episodes by fifths\n\n| part | episodes | final-epoch mean | mean over epochs |\n|---|---|---|---|\n");
        for row in &fifth_rows {
            let num = |k: &str| row[k].as_f64().map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
            md.push_str(&format!(
                "| {} | {} | {} | {} |\n",
                row["label"].as_str().unwrap_or(""),
                row["episodes"],
                num("final_mean"),
                num("epoch_mean")
            ));
        }
    }
    md.push('\n');
    if !run.training_stages.is_empty() && run.training.as_deref() != Some(run_dir) {
        stage_table(&mut md, "Training stages", &run.training_stages, &run.training_runs, hyper_step);
    }
    stage_table(&mut md, "Stages", &run.stages, &run.trajectories, hyper_step);

    let (autombpo_mean, autombpo_std) = mean_std_of(&a);
    let (mbpo_mean, mbpo_std) = mean_std_of(&b);
    let summary = serde_json::json!({
        "preset": run.config.as_ref().map(|c| c.preset.clone()),
        "env": env,
        "method": method,
        "run_dir": run_dir.display().to_string(),
        "training_run": run.training.as_ref().map(|t| t.display().to_string()),
        "hyper_episodes": run.training_runs.iter().filter(|t| t.mode == RunMode::Train && t.complete).count(),
        "autombpo_seeds": a.len(),
        "mbpo_seeds": b.len(),
        "autombpo_finals": a,
        "mbpo_finals": b,
        "autombpo_final_mean": autombpo_mean,
        "autombpo_final_std": autombpo_std,
        "mbpo_final_mean": mbpo_mean,
        "mbpo_final_std": mbpo_std,
        "welch_t": test.map(|t| t.0),
        "welch_df": test.map(|t| t.1),
        "p_value": test.map(|t| t.2),
        "training_fifths": fifth_rows,
    });
    (md, summary)
}

/// Per fifth of training: its episodes, the mean final-epoch return and the mean over epochs.
fn fifth_rows(parts: &[Curves]) -> Vec<serde_json::Value> {
    parts
        .iter()
        .map(|part| {
            let finals = part.finals();
            let means: Vec<f64> =
                part.runs.iter().map(|r| r.iter().map(|x| *x as f64).sum::<f64>() / r.len().max(1) as f64).collect();
            serde_json::json!({
                "label": part.label,
                "episodes": part.runs.len(),
                "final_mean": mean_var(&finals).map(|m| m.0),
                "epoch_mean": mean_var(&means).map(|m| m.0),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use autombpo_proto::{codec, F32s, HyperStep, Knob, Knobs, SubmitRequest};

    use autombpo_learner::store::StageRecord;

    use super::*;

    /// A hyper-episode of `epochs` epochs, 2 hyper-steps each, its returns `returns`.
    fn trajectory(episode: u64, mode: RunMode, returns: Vec<f32>, beta: f32) -> Trajectory {
        let steps = (0..returns.len() as u32 * 2)
            .map(|i| HyperStep {
                epoch: i / 2,
                env_steps: 100 * i as u64,
                states: vec![],
                actions: vec![],
                answered: true,
                policy_version: 0,
                reward: 0.0,
                knobs: Knobs::with(&[(Knob::Ratio, beta as f64), (Knob::Policy, (5 + i) as f64), (Knob::Rollout, 1.0)]),
                model_trained: i % 2 == 0,
            })
            .collect();
        Trajectory {
            run: "t".into(),
            episode,
            attempt: 0,
            worker: "w".into(),
            mode,
            env: "Pendulum-v1".into(),
            seed: episode,
            complete: true,
            steps,
            epoch_returns: F32s(returns),
            env_failovers: 0,
            model_errors: F32s(vec![]),
        }
    }

    fn store(dir: &RunDir, t: &Trajectory) {
        let frame = codec::encode(&SubmitRequest { trajectory: t.clone() });
        dir.write_trajectory(t, &frame).unwrap();
    }

    #[test]
    fn an_evaluation_reports_its_training_run_fifths_schedules_and_summary() {
        let root = std::env::temp_dir().join(format!("autombpo-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let config = RunConfig::preset("study-pendulum").unwrap();
        let train = RunDir::open(&root.join("train")).unwrap();
        train.write_config(&config.to_toml()).unwrap();
        for episode in 0..12 {
            store(&train, &trajectory(episode, RunMode::Train, vec![-1000.0, -800.0 + 10.0 * episode as f32], 0.1));
        }
        train
            .append_stage(&StageRecord {
                stage: 0,
                episodes: (0..12).collect(),
                epsilon: 0.0,
                mean_return: -700.0,
                best_return: -690.0,
                ppo_loss: 0.1,
                clip_fraction: 0.2,
                policy_version: 1,
                time_ms: 10,
            })
            .unwrap();
        let eval = RunDir::open(&root.join("eval")).unwrap();
        eval.write_config(&config.to_toml()).unwrap();
        for (i, beta) in [0.1, 0.3, 0.2].into_iter().enumerate() {
            store(&eval, &trajectory(100 + i as u64, RunMode::Eval, vec![-900.0, -300.0 - 10.0 * i as f32], beta));
        }
        let eval_json = serde_json::json!({
            "env": "Pendulum-v1",
            "controller": root.join("train").join("best").display().to_string(),
            "controller_runs": [{"seed": 0, "returns": [-900.0, -300.0]}, {"seed": 1, "returns": [-900.0, -310.0]}, {"seed": 2, "returns": [-900.0, -320.0]}],
            "fixed_runs": [{"seed": 0, "returns": [-900.0, -500.0]}, {"seed": 1, "returns": [-900.0, -520.0]}, {"seed": 2, "returns": [-900.0, -560.0]}],
        });
        std::fs::write(root.join("eval").join("eval.json"), eval_json.to_string()).unwrap();

        let report = render(&root.join("eval"), Some(&root.join("out")), &[]).unwrap();
        let names: Vec<String> =
            report.plots.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
        for plot in ["learning_curves.png", "training_fifths.png", "schedules.png", "stage_returns.svg"] {
            assert!(names.contains(&plot.to_string()), "{names:?}");
        }
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report.summary_json).unwrap()).unwrap();
        assert_eq!(summary["preset"], "study-pendulum");
        assert_eq!(summary["hyper_episodes"], 12);
        assert_eq!(summary["autombpo_seeds"], 3);
        assert_eq!(summary["mbpo_final_mean"], -(500.0 + 520.0 + 560.0) / 3.0);
        let fifths = summary["training_fifths"].as_array().unwrap();
        assert_eq!(fifths.len(), 5);
        // 12 episodes in fifths of 2, 2, 3, 2, 3; the last fifth holds episodes 9–11.
        assert_eq!(fifths[4]["episodes"], 3);
        assert_eq!(fifths[4]["final_mean"], -800.0 + 100.0);
        let (t, _, p) = welch(&[-300.0, -310.0, -320.0], &[-500.0, -520.0, -560.0]).unwrap();
        assert_eq!(summary["welch_t"].as_f64(), Some(t));
        assert_eq!(summary["p_value"].as_f64(), Some(p));
        let md = std::fs::read_to_string(&report.summary).unwrap();
        assert!(md.contains("## Training stages"), "{md}");
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn schedules_carry_the_model_training_frequency_and_the_fixed_schedule() {
        let config = RunConfig::preset("study-pendulum").unwrap();
        let (a, b) = (trajectory(0, RunMode::Eval, vec![0.0; 3], 0.1), trajectory(1, RunMode::Eval, vec![0.0; 2], 0.3));
        let knobs = knobs(&[&a, &b], Some(&config));
        let beta = curves::band(&knobs[0].runs);
        assert!((beta[0].mean - 0.2).abs() < 1e-6 && beta[0].n == 2, "{beta:?}");
        assert_eq!(beta.last().map(|s| s.n), Some(1), "the longer run goes on alone");
        // Two runs at 0.1 and 0.3: the t band (±1.27) is cut to what they span.
        assert!((beta[0].low - 0.1).abs() < 1e-6 && (beta[0].high - 0.3).abs() < 1e-6, "{beta:?}");
        // One training in each epoch's two hyper-steps: 1 per 200 steps, 5 per 1000.
        assert_eq!(knobs[3].runs[0], vec![(100.0, 5.0), (300.0, 5.0), (500.0, 5.0)]);
        let every = config.mbpo.fixed_model_train_every as f64;
        assert!(knobs[3].fixed.iter().all(|p| p.1 == 1000.0 / every));
        assert_eq!(knobs[1].fixed.len(), 6);
        assert!(knobs[1].fixed.iter().all(|p| p.1 == config.mbpo.fixed.policy_updates as f64));
    }
}
