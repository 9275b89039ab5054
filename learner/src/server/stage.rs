//! Stage ends: the controllers' update (by the run's rule, `controller/`) or the plan's curve
//! files, and the stage and status metrics.

use std::sync::Arc;
use std::time::Duration;

use autombpo_proto::config::Algorithm;
use autombpo_proto::keys::Role;
use autombpo_proto::*;
use tracing::{info, warn};

use super::ctx::{lock, Ctx};
use super::policy::{call_policy, PolicyMsg};
use crate::controller::UpdateStats;
use crate::coordinator::Plan;
use crate::error::{Error, Result};
use crate::store::{write_atomic, Baseline, StageRecord};

/// Starts the end-of-stage work once every episode of the stage is in.
pub(super) fn maybe_finish_stage(ctx: &Arc<Ctx>) {
    {
        let mut shared = lock(ctx);
        if shared.coordinator.is_finished() {
            drop(shared);
            // The next phase answers the workers at once, on the same session.
            start_linger(ctx, if ctx.settings.next_phase { Duration::ZERO } else { ctx.settings.linger });
            return;
        }
        if shared.stage_running || !shared.coordinator.stage_complete() {
            return;
        }
        shared.stage_running = true;
    }
    let ctx = ctx.clone();
    tokio::spawn(async move {
        if let Err(e) = finish_stage(&ctx).await {
            warn!(error = %e, "stage end failed; retrying in {STAGE_RETRY:?}");
            tokio::time::sleep(STAGE_RETRY).await;
        }
        lock(&ctx).stage_running = false;
        maybe_finish_stage(&ctx);
    });
}

/// A stage end that failed (a full disk, say) is retried after this long.
const STAGE_RETRY: Duration = Duration::from_secs(5);

/// Ends the select loop after `linger`.
pub(super) fn start_linger(ctx: &Arc<Ctx>, linger: Duration) {
    let ctx = ctx.clone();
    tokio::spawn(async move {
        tokio::time::sleep(linger).await;
        ctx.done.cancel();
    });
}

/// Mean over the stage's episodes of their mean per-epoch evaluation return.
fn mean_return(trajectories: &[&Trajectory]) -> f64 {
    let per_episode: Vec<f64> = trajectories
        .iter()
        .filter(|t| !t.epoch_returns.is_empty())
        .map(|t| t.epoch_returns.0.iter().map(|&r| r as f64).sum::<f64>() / t.epoch_returns.len() as f64)
        .collect();
    if per_episode.is_empty() {
        return 0.0;
    }
    per_episode.iter().sum::<f64>() / per_episode.len() as f64
}

async fn finish_stage(ctx: &Arc<Ctx>) -> Result<()> {
    let (stage, epsilon, trajectories, mut run_state) = {
        let shared = lock(ctx);
        let trajectories: Vec<Trajectory> = shared.coordinator.stage_trajectories().into_iter().cloned().collect();
        (shared.coordinator.stage(), shared.coordinator.epsilon(), trajectories, shared.run_state.clone())
    };
    let episodes: Vec<u64> = trajectories.iter().map(|t| t.episode).collect();
    let refs: Vec<&Trajectory> = trajectories.iter().collect();
    let mean = mean_return(&refs);
    let config = &ctx.settings.config;
    let mut stats = UpdateStats::default();
    match &ctx.settings.plan {
        Plan::Train => {
            if run_state.best_return.is_none_or(|best| mean > best) {
                // `best` holds the parameters that produced the best stage, i.e. before its update.
                let path = ctx.dir.checkpoint("best");
                call_policy(&ctx.policy, |done| PolicyMsg::Save { path, done }).await?;
                run_state.best_return = Some(mean);
                run_state.best_stage = Some(stage);
            }
            let steps = (config.learner.updates_per_episode as usize) * trajectories.len();
            let minibatch = config.learner.minibatch_size as usize;
            stats = call_policy(&ctx.policy, |done| PolicyMsg::Learn { trajectories, steps, minibatch, done }).await?;
            // Written beside `current` and promoted only after state.json commits the stage: a
            // learner killed in between resumes from the parameters the committed state names,
            // and never applies a stage's update twice (RunDir::settle_next).
            let path = ctx.dir.checkpoint("next");
            call_policy(&ctx.policy, |done| PolicyMsg::Save { path, done }).await?;
            run_state.policy_version += 1;
        }
        Plan::Baseline { .. } => write_baseline_curve(ctx, &refs)?,
        Plan::Eval { .. } => write_eval(ctx, &refs)?,
        Plan::Pbt { .. } => write_pbt(ctx, &refs)?,
    }
    let record = StageRecord {
        stage,
        episodes,
        epsilon,
        mean_return: mean,
        best_return: run_state.best_return.unwrap_or(mean),
        ppo_loss: stats.loss,
        clip_fraction: stats.clip_fraction,
        policy_version: run_state.policy_version,
        time_ms: autombpo_proto::metrics::now_ms(),
    };
    ctx.dir.append_stage(&record)?;
    run_state.stage = stage + 1;
    run_state.finished = run_state.stage >= lock(ctx).coordinator.total_stages();
    ctx.dir.write_state(&run_state)?;
    ctx.dir.settle_next(run_state.policy_version)?;
    info!(stage, mean_return = mean, ppo_loss = stats.loss, clip_fraction = stats.clip_fraction, "stage done");
    let metrics = MetricsRecord::new(&ctx.settings.run, Role::Learner.as_str(), &ctx.settings.id, "stage")
        .value("charts/stage", stage as f64)
        .value("charts/hyper_episodes", record.episodes.iter().map(|e| e + 1).max().unwrap_or(0) as f64)
        .value("charts/epsilon", epsilon as f64)
        .value("charts/stage_mean_return", mean)
        .value("charts/best_return", record.best_return)
        .value(
            match config.learner.algorithm {
                Algorithm::Ppo => "losses/ppo",
                Algorithm::Ror => "losses/td",
            },
            stats.loss,
        )
        .value("losses/clip_fraction", stats.clip_fraction)
        .value("charts/policy_version", run_state.policy_version as f64);
    publish(ctx, metrics).await;
    let mut shared = lock(ctx);
    shared.run_state = run_state;
    shared.coordinator.begin_stage(stage + 1);
    Ok(())
}

fn write_baseline_curve(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let runs: Vec<Vec<f32>> = trajectories.iter().map(|t| t.epoch_returns.0.clone()).collect();
    let epochs = runs.iter().map(Vec::len).min().unwrap_or(0);
    let curve = (0..epochs).map(|e| runs.iter().map(|r| r[e]).sum::<f32>() / runs.len() as f32).collect();
    let config = &ctx.settings.config;
    let seeds = trajectories.iter().map(|t| t.seed).collect();
    let baseline = Baseline { preset: config.preset.clone(), env: config.env.name.clone(), curve, runs, seeds };
    let path = ctx.settings.baseline.clone().unwrap_or_else(|| ctx.dir.baseline_path());
    crate::store::write_baseline(&path, &baseline)?;
    info!(path = %path.display(), "baseline curve written");
    Ok(())
}

fn write_eval(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let curves = |mode: RunMode| -> Vec<serde_json::Value> {
        trajectories
            .iter()
            .filter(|t| t.mode == mode)
            .map(|t| {
                serde_json::json!({
                    "seed": t.seed,
                    "returns": t.epoch_returns.0,
                    "schedule": {
                        "model_trained": t.steps.iter().map(|s| s.model_trained).collect::<Vec<_>>(),
                        "real_ratio": t.steps.iter().map(|s| s.knobs.real_ratio).collect::<Vec<_>>(),
                        "policy_updates": t.steps.iter().map(|s| s.knobs.policy_updates).collect::<Vec<_>>(),
                    },
                })
            })
            .collect()
    };
    let report = serde_json::json!({
        "env": ctx.settings.config.env.name,
        "controller": ctx.settings.controller.as_ref().map(|p| p.display().to_string()),
        "acting": match ctx.settings.plan {
            Plan::Eval { acting, .. } => Some(acting),
            _ => None,
        },
        "controller_runs": curves(RunMode::Eval),
        "fixed_runs": curves(RunMode::Fixed),
    });
    let path = ctx.dir.root().join("eval.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| Error::serialize("eval.json", e))?;
    crate::store::write_atomic(&path, text.as_bytes())?;
    info!(path = %path.display(), "evaluation curves written");
    Ok(())
}

fn write_pbt(ctx: &Ctx, trajectories: &[&Trajectory]) -> Result<()> {
    let report = {
        let shared = lock(ctx);
        let Some(p) = shared.population.as_ref() else { return Ok(()) };
        serde_json::json!({
            "env": ctx.settings.config.env.name,
            "population": p.members(),
            "best_curve": p.best_curve(),
            "members": p.curves().iter().enumerate().map(|(m, curve)| serde_json::json!({
                "member": m,
                "initial": p.initial_knobs()[m],
                "final": p.knobs(m as u64),
                "returns": curve,
            })).collect::<Vec<_>>(),
            "events": p.events(),
            "trajectories": trajectories.iter().map(|t| serde_json::json!({
                "member": t.episode, "seed": t.seed, "returns": t.epoch_returns.0,
            })).collect::<Vec<_>>(),
        })
    };
    let path = ctx.dir.root().join("pbt.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| Error::serialize("pbt.json", e))?;
    write_atomic(&path, text.as_bytes())?;
    info!(path = %path.display(), "pbt curves written");
    Ok(())
}

pub(super) async fn publish(ctx: &Ctx, record: MetricsRecord) {
    let key = ctx.keys.metrics(Role::Learner, &ctx.settings.id);
    if let Err(e) = ctx.session.put(key, record.to_json()).await {
        warn!(error = %e, "metrics put failed");
    }
}

pub(super) async fn publish_status(ctx: &Ctx) {
    let record = {
        let shared = lock(ctx);
        let (pending, running, done) = shared.coordinator.counts();
        let record = MetricsRecord::new(&ctx.settings.run, Role::Learner.as_str(), &ctx.settings.id, "status")
            .value("charts/stage", shared.coordinator.stage() as f64)
            .value("charts/stages_total", shared.coordinator.total_stages() as f64)
            .value("charts/epsilon", shared.coordinator.epsilon() as f64)
            .value("charts/episodes_pending", pending as f64)
            .value("charts/episodes_running", running as f64)
            .value("charts/episodes_done", done as f64)
            .value("charts/workers_alive", shared.workers.len() as f64)
            .value("charts/submissions_refused", shared.refused_submissions as f64)
            .value("charts/best_return", shared.run_state.best_return.unwrap_or(f64::NAN))
            .value("charts/policy_version", shared.run_state.policy_version as f64)
            .tag("finished", shared.coordinator.is_finished().to_string());
        match shared.coordinator.failure() {
            Some(failure) => record.tag("failed", failure.to_string()),
            None => record,
        }
    };
    publish(ctx, record).await;
}
