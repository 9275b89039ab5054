//! The worker's side of the PBT baseline (Lai et al. 2021, Appendix E, after Zhang et al. 2021,
//! "On the importance of hyperparameter optimization for model-based reinforcement learning"):
//! a member runs plain MBPO with its own knobs; after every epoch it reports its evaluation
//! return and waits until the learner has ranked the whole population, then goes on, stores a
//! snapshot for others to copy, copies a better member (networks, optimisers, buffers and
//! knobs), or takes re-drawn knobs. The snapshots go through [`crate::checkpoint`].

use std::sync::atomic::Ordering;
use std::time::Duration;

use autombpo_proto::config::{Knob, RunConfig};
use autombpo_proto::{snapshot_checksum, Assignment, ErrorCode, PbtAction, PbtKnobs, PbtReply, PbtReport, SnapshotId};
use tracing::{info, warn};

use super::record::{
    epoch_record, scheduler_error, worker_record, EpisodeRecord, EpisodeScheduler, MetricsSink, Superseded,
};
use crate::checkpoint::{history_of, put_history, Checkpoints, TransferError};
use crate::mbpo::{self, Agent, AgentState, EpochStats, Knobs, Scheduler, StepContext, StepDecision};
use crate::net::{query, QueryError};

/// How long an exploiting member waits for the snapshot it copies before it keeps its own
/// state (the member it copies may have died before storing it).
const SNAPSHOT_WAIT: Duration = Duration::from_secs(300);

/// The knobs a member starts with: the learner writes them into the assignment's fixed schedule.
pub fn assigned_knobs(config: &RunConfig) -> PbtKnobs {
    let fixed = &config.mbpo.fixed;
    PbtKnobs {
        knobs: Knobs { rollout_length: fixed.rollout_max, ..Knobs::fixed(fixed, 0) },
        model_train_every: config.mbpo.fixed_model_train_every,
    }
}

/// Knobs stored inside a snapshot, so that a resumed member goes on with them: each knob of
/// the table under `pbt.<its field>`.
pub fn put_knobs(state: &mut AgentState, knobs: &PbtKnobs) {
    for knob in Knob::ALL {
        if let (Some(field), Some(value)) = (knob.field(), knobs.knobs.get(knob)) {
            if knob.counts() {
                state.put_int(format!("pbt.{field}"), value as i64);
            } else {
                state.put_float(format!("pbt.{field}"), value);
            }
        }
    }
    state.put_int("pbt.model_train_every".into(), knobs.model_train_every as i64);
}

pub fn knobs_of(state: &AgentState) -> mbpo::Result<PbtKnobs> {
    let small = |name: &str| -> mbpo::Result<u32> {
        let v = state.int(name)?;
        u32::try_from(v)
            .ok()
            .filter(|&v| v >= 1)
            .ok_or_else(|| mbpo::Error::invalid(name, format!("{v} in the snapshot")))
    };
    let mut knobs = Knobs::default();
    for knob in Knob::ALL {
        if let Some(field) = knob.field() {
            let name = format!("pbt.{field}");
            knobs.set(knob, if knob.counts() { small(&name)? as f64 } else { state.float(&name)? });
        }
    }
    Ok(PbtKnobs { knobs, model_train_every: small("pbt.model_train_every")? })
}

/// What one member did over its run (for its trajectory and the logs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MemberLog {
    pub uploads: u32,
    pub exploits: u32,
    pub explores: u32,
}

/// A PBT member's scheduler.
pub struct PbtScheduler {
    knobs: PbtKnobs,
    episode: u64,
    attempt: u64,
    n_epochs: u32,
    pbt_key: String,
    timeout: Duration,
    snapshots: Checkpoints,
    sink: MetricsSink,
    tags: Vec<(String, String)>,
    fresh: usize,
    model_errors: Vec<f32>,
    pub log: MemberLog,
}

impl PbtScheduler {
    /// The scheduler of member `a` (its episode), starting from `knobs`.
    pub fn new(
        knobs: PbtKnobs,
        a: &Assignment,
        pbt_key: String,
        timeout: Duration,
        snapshots: Checkpoints,
        sink: MetricsSink,
        tags: Vec<(String, String)>,
    ) -> Self {
        PbtScheduler {
            knobs,
            episode: a.episode,
            attempt: a.attempt,
            n_epochs: a.n_epochs,
            pbt_key,
            timeout,
            snapshots,
            sink,
            tags,
            // Model error on the freshest τ transitions, as the other modes record it.
            fresh: a.config.hyper.hyper_step as usize,
            model_errors: Vec::new(),
            log: MemberLog::default(),
        }
    }

    pub fn knobs(&self) -> PbtKnobs {
        self.knobs
    }

    /// Reports `epoch` and waits for the population's decision.
    fn report(&mut self, epoch: u32, eval_return: f64) -> mbpo::Result<(PbtAction, PbtKnobs)> {
        let report = PbtReport { episode: self.episode, attempt: self.attempt, epoch, eval_return: eval_return as f32 };
        let mut backoff = Duration::from_millis(200);
        loop {
            let link = self.snapshots.link();
            if link.stop.load(Ordering::Relaxed) {
                return Err(scheduler_error(TransferError::Stopped));
            }
            match query::<_, PbtReply>(&link.session, &self.pbt_key, &report, self.timeout) {
                Ok(PbtReply::Go { epoch: e, action, knobs }) if e == epoch => return Ok((action, knobs)),
                Ok(PbtReply::Go { epoch: e, .. }) => {
                    return Err(scheduler_error(TransferError::Unexpected(format!(
                        "decision for epoch {e}, not {epoch}"
                    ))))
                }
                Ok(PbtReply::Wait { retry_after_ms }) => {
                    std::thread::sleep(Duration::from_millis(retry_after_ms.clamp(20, 5000) as u64))
                }
                Err(QueryError::Refused { reply, .. }) if reply.code == ErrorCode::NotAssigned => {
                    return Err(scheduler_error(Superseded(reply.message)))
                }
                Err(e) => {
                    warn!(epoch, error = %e, "no PBT decision yet");
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
            }
        }
    }
}

impl Scheduler for PbtScheduler {
    fn initial_knobs(&self) -> Knobs {
        self.knobs.knobs
    }

    fn before_step(&mut self, ctx: &StepContext, agent: &mut Agent, _: &mut Knobs) -> mbpo::Result<StepDecision> {
        if ctx.step_in_epoch == 0 {
            self.model_errors.extend(agent.model_errors(self.fresh)?);
        }
        let step = ctx.epoch as u64 * ctx.epoch_length as u64 + ctx.step_in_epoch as u64;
        Ok(StepDecision { train_model: step.is_multiple_of(self.knobs.model_train_every.max(1) as u64) })
    }

    fn after_epoch(&mut self, epoch: u32, eval_return: f64, stats: &EpochStats) -> mbpo::Result<()> {
        let record = worker_record("epoch", &self.tags)
            .value("pbt/model_train_every", self.knobs.model_train_every as f64)
            .value("pbt/exploits", self.log.exploits as f64);
        (self.sink)(epoch_record(record, stats));
        self.snapshots.record(eval_return);
        if epoch + 1 == self.n_epochs {
            // The last epoch's return completes the population's curves; nothing follows it.
            self.report(epoch, eval_return)?;
        }
        Ok(())
    }

    fn between_epochs(&mut self, stats: &EpochStats, agent: &mut Agent, knobs: &mut Knobs) -> mbpo::Result<()> {
        let (action, next) = self.report(stats.epoch, stats.eval_return)?;
        match action {
            PbtAction::Continue => {}
            PbtAction::Upload => {
                let knobs = self.knobs;
                self.snapshots.store(stats, agent, |state| put_knobs(state, &knobs))?;
                self.log.uploads += 1;
            }
            PbtAction::Exploit { from } => {
                let source = SnapshotId { episode: from, epoch: stats.epoch };
                match self.snapshots.link().download(source, SNAPSHOT_WAIT) {
                    Ok(bytes) => {
                        let copied = AgentState::from_bytes(&bytes)?;
                        agent.restore(&copied)?;
                        self.log.exploits += 1;
                        // The restored state, taken again: equal to the copied bytes when
                        // every part of the member (weights, buffers, counters, rng) came over.
                        // Only the seed differs: it names the member (its evaluation seeds).
                        let mut again = agent.snapshot()?;
                        put_knobs(&mut again, &next);
                        put_history(&mut again, &history_of(&copied));
                        again.put_int("agent.seed".into(), copied.int("agent.seed")?);
                        again.put_int("run.env_steps".into(), copied.int("run.env_steps")?);
                        let state_crc32 = snapshot_checksum(&again.to_bytes());
                        info!(
                            epoch = stats.epoch,
                            from,
                            bytes = bytes.len(),
                            real = agent.real_buffer().len(),
                            state_crc32,
                            identical = state_crc32 == snapshot_checksum(&bytes),
                            "copied a better member"
                        );
                    }
                    Err(TransferError::NotStored(_)) => {
                        warn!(from, "the member to copy never stored its snapshot; keeping this state");
                    }
                    Err(e) => return Err(scheduler_error(e)),
                }
            }
            PbtAction::Explore => self.log.explores += 1,
        }
        self.knobs = next;
        *knobs = next.knobs;
        Ok(())
    }
}

impl EpisodeScheduler for PbtScheduler {
    fn finish(self: Box<Self>) -> EpisodeRecord {
        info!(episode = self.episode, log = ?self.log, "member done");
        EpisodeRecord { steps: Vec::new(), model_errors: self.model_errors }
    }
}
