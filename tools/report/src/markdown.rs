//! Markdown pieces of the summary: the stage tables with the schedule each stage ran.

use autombpo_proto::Trajectory;

use super::mean_var;
use autombpo_learner::store::StageRecord;

/// The schedule a stage's hyper-episodes ran: mean β, mean G and model trainings per 1000 real
/// steps over all their hyper-steps (`None` without hyper-steps).
fn stage_schedule(runs: &[Trajectory], episodes: &[u64], hyper_step: u32) -> Option<(f64, f64, f64)> {
    let steps: Vec<&autombpo_proto::HyperStep> =
        runs.iter().filter(|t| episodes.contains(&t.episode)).flat_map(|t| t.steps.iter()).collect();
    if steps.is_empty() {
        return None;
    }
    let n = steps.len() as f64;
    let mean = |get: &dyn Fn(&autombpo_proto::HyperStep) -> f64| steps.iter().map(|s| get(s)).sum::<f64>() / n;
    let trained = mean(&|s| s.model_trained as u8 as f64);
    Some((
        mean(&|s| s.knobs.real_ratio as f64),
        mean(&|s| s.knobs.policy_updates as f64),
        trained * 1000.0 / hyper_step.max(1) as f64,
    ))
}

/// A stage table: returns, PPO statistics and (from `runs`) the schedule each stage ran.
pub(super) fn stage_table(md: &mut String, title: &str, stages: &[StageRecord], runs: &[Trajectory], hyper_step: u32) {
    md.push_str(&format!(
        "## {title}\n\n| stage | episodes | ε | mean return | best so far | PPO loss | clip fraction | mean β | mean G | model trainings / 1000 steps |\n|---|---|---|---|---|---|---|---|---|---|\n"
    ));
    for s in stages {
        let schedule = stage_schedule(runs, &s.episodes, hyper_step)
            .map(|(b, g, m)| format!("{b:.3} | {g:.1} | {m:.1}"))
            .unwrap_or_else(|| "- | - | -".into());
        md.push_str(&format!(
            "| {} | {:?} | {:.2} | {:.1} | {:.1} | {:.4} | {:.3} | {schedule} |\n",
            s.stage, s.episodes, s.epsilon, s.mean_return, s.best_return, s.ppo_loss, s.clip_fraction
        ));
    }
    md.push('\n');
}

pub(super) fn mean_std_of(xs: &[f64]) -> (Option<f64>, Option<f64>) {
    match mean_var(xs) {
        Some((m, v)) => (Some(m), Some(v.sqrt())),
        None => (None, None),
    }
}
