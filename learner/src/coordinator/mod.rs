//! The run coordinator (Lai et al. 2021, Appendix C "training procedure"):
//! hands out the hyper-episodes of one stage at a time, tracks which worker
//! runs which attempt, and recognises late and duplicate submissions by their
//! attempt nonce so that no episode is counted twice.
//!
//! Pure state: no I/O, no Zenoh. The server persists before it acknowledges.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

use autombpo_proto::config::Algorithm;
use autombpo_proto::{AssignReply, Assignment, F32s, PbtKnobs, RunConfig, RunMode, Trajectory};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::controller::Acting;
use crate::store::RunFailure;

/// What a run consists of.
#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    /// PPO training: `total_episodes / episodes_per_stage` stages of train episodes.
    Train,
    /// `runs` plain-MBPO episodes, for the reward baseline.
    Baseline { runs: u32 },
    /// For each seed, one controller-driven eval episode and (with `fixed`) one
    /// fixed-schedule one; the controller picks its actions as `acting` says.
    Eval { seeds: Vec<u64>, fixed: bool, acting: Acting },
    /// Population-based training: one member per knob set, run side by side (the server
    /// fills the knobs from the run's population).
    Pbt { initial: Vec<PbtKnobs> },
}

#[derive(Debug, Clone, PartialEq)]
struct Spec {
    mode: RunMode,
    seed: u64,
    n_epochs: u32,
    /// A PBT member's own knobs.
    knobs: Option<PbtKnobs>,
}

#[derive(Debug, Clone, PartialEq)]
enum Slot {
    Pending,
    Running { worker: String, attempt: u64, since: Instant },
    Done { attempt: u64 },
}

/// Attempts of an episode that failed with the same message before the run stops on it, on as
/// many different worker processes (up to this many) as are alive: a worker whose own host is
/// broken does not stop a run that other workers could carry.
pub const FAILURES_TO_STOP: usize = 3;

/// How long an episode waits for its worker's liveliness token: one handed to a worker whose
/// token never shows up (or vanished unseen) goes back to the queue after this long, and so
/// does one handed out before a resume whose worker has not reconnected by then (`resume.rs`).
pub const TOKEN_GRACE: Duration = Duration::from_secs(30);

/// One failed attempt, as its worker slot reported it.
#[derive(Debug, Clone, PartialEq)]
struct Failure {
    slot: String,
    message: String,
}

/// What a failure report does to the run.
#[derive(Debug, Clone, PartialEq)]
pub enum FailureVerdict {
    /// Not the running attempt of an episode of this stage (superseded, re-queued, or the run
    /// has stopped already): nothing changes.
    Unknown,
    /// The episode runs again; `alike` attempts of it have failed with this message so far.
    Retry { alike: u32 },
    /// The run stops on the episode.
    Stop(RunFailure),
}

/// How a submission is to be treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// First complete submission of an attempt we issued: persist, then count.
    Count,
    /// This very attempt was already counted.
    Duplicate,
    /// Another attempt of the episode was counted first.
    Stale,
    /// Stopped early: persist, do not count, hand the episode out again.
    Incomplete,
    /// Not an episode or attempt of this run.
    Unknown,
}

pub struct Coordinator {
    run: String,
    config: RunConfig,
    plan: Plan,
    baseline: Vec<f32>,
    seed_base: u64,
    stage: u32,
    epsilon: f32,
    specs: BTreeMap<u64, Spec>,
    slots: BTreeMap<u64, Slot>,
    issued: HashMap<u64, Vec<u64>>,
    done: BTreeMap<u64, Trajectory>,
    /// The failed attempts of the stage's episodes, by episode.
    failures: BTreeMap<u64, Vec<Failure>>,
    /// The episode the run stopped on.
    failure: Option<RunFailure>,
    finished: bool,
    rng: StdRng,
    /// Until then, the episodes of `resumed` wait even for workers not seen alive (`resume.rs`);
    /// `None` until the learner serves.
    resume_settle: Option<Instant>,
    /// The stage's episodes handed out before a resume, not yet running again, by their slot.
    resumed: BTreeMap<u64, String>,
}

impl Coordinator {
    pub fn new(run: &str, config: RunConfig, plan: Plan, baseline: Vec<f32>, seed_base: u64, stage: u32) -> Self {
        let mut c = Self {
            run: run.to_string(),
            config,
            plan,
            baseline,
            seed_base,
            stage,
            epsilon: 0.0,
            specs: BTreeMap::new(),
            slots: BTreeMap::new(),
            issued: HashMap::new(),
            done: BTreeMap::new(),
            failures: BTreeMap::new(),
            failure: None,
            finished: false,
            rng: StdRng::from_os_rng(),
            resume_settle: None,
            resumed: BTreeMap::new(),
        };
        c.begin_stage(stage);
        c
    }

    pub fn total_stages(&self) -> u32 {
        match &self.plan {
            Plan::Train => self.config.learner.total_episodes.div_ceil(self.config.learner.episodes_per_stage),
            Plan::Baseline { .. } | Plan::Eval { .. } | Plan::Pbt { .. } => 1,
        }
    }

    pub fn stage(&self) -> u32 {
        self.stage
    }

    pub fn epsilon(&self) -> f32 {
        self.epsilon
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The episode the run stopped on, once it has.
    pub fn failure(&self) -> Option<&RunFailure> {
        self.failure.as_ref()
    }

    /// ε of a stage: max(0, 1 − stage / epsilon_stages), 0 when disabled (docs/ARCHITECTURE.md §6).
    /// RoR never explores less than `ror_min_epsilon` (see `controller/ror.rs`).
    pub fn epsilon_for(config: &RunConfig, stage: u32) -> f32 {
        let stages = config.learner.epsilon_stages;
        let schedule = if stages == 0 { 0.0 } else { (1.0 - stage as f32 / stages as f32).max(0.0) };
        match config.learner.algorithm {
            Algorithm::Ppo => schedule,
            Algorithm::Ror => schedule.max(config.learner.ror_min_epsilon),
        }
    }

    /// Lays out the episodes of `stage` (all pending).
    pub fn begin_stage(&mut self, stage: u32) {
        self.stage = stage;
        self.specs.clear();
        self.slots.clear();
        self.done.clear();
        // Episode ids are not reused across stages: the last stage's failures are never asked again.
        self.failures.clear();
        if stage >= self.total_stages() {
            self.finished = true;
            return;
        }
        let c = &self.config;
        match &self.plan {
            Plan::Train => {
                self.epsilon = Self::epsilon_for(c, stage);
                let per = c.learner.episodes_per_stage as u64;
                let first = stage as u64 * per;
                let last = (first + per).min(c.learner.total_episodes as u64);
                for episode in first..last {
                    let spec = Spec {
                        mode: RunMode::Train,
                        seed: self.seed_base + episode,
                        n_epochs: c.mbpo.n_epochs,
                        knobs: None,
                    };
                    self.specs.insert(episode, spec);
                }
            }
            Plan::Baseline { runs } => {
                self.epsilon = 0.0;
                for episode in 0..*runs as u64 {
                    let spec = Spec {
                        mode: RunMode::Fixed,
                        seed: self.seed_base + episode,
                        n_epochs: c.mbpo.n_epochs,
                        knobs: None,
                    };
                    self.specs.insert(episode, spec);
                }
            }
            Plan::Eval { seeds, fixed, .. } => {
                self.epsilon = 0.0;
                for (i, seed) in seeds.iter().enumerate() {
                    let n_epochs = c.mbpo.eval_epochs;
                    self.specs.insert(2 * i as u64, Spec { mode: RunMode::Eval, seed: *seed, n_epochs, knobs: None });
                    if *fixed {
                        self.specs.insert(
                            2 * i as u64 + 1,
                            Spec { mode: RunMode::Fixed, seed: *seed, n_epochs, knobs: None },
                        );
                    }
                }
            }
            Plan::Pbt { initial } => {
                self.epsilon = 0.0;
                for (episode, knobs) in initial.iter().enumerate() {
                    let episode = episode as u64;
                    let spec = Spec {
                        mode: RunMode::Pbt,
                        seed: c.pbt.member_seeds.get(episode as usize).copied().unwrap_or(self.seed_base + episode),
                        n_epochs: c.mbpo.n_epochs,
                        knobs: Some(*knobs),
                    };
                    self.specs.insert(episode, spec);
                }
            }
        }
        for episode in self.specs.keys() {
            self.slots.insert(*episode, Slot::Pending);
        }
    }

    /// The next pending episode for the slot `worker` (`<process>/<slot>`) while the worker
    /// processes `alive` are up, or wait / finished. An episode that failed on the slot's process
    /// waits for another live process that has not run it yet, so that its next failures, if
    /// any, are seen on other hosts (PBT aside: its members wait for each other).
    pub fn assign(&mut self, worker: &str, alive: &BTreeSet<String>) -> AssignReply {
        if self.finished || self.failure.is_some() {
            return AssignReply::Finished;
        }
        let process = worker_process(worker);
        let Some(episode) = self
            .slots
            .iter()
            .filter(|(e, s)| {
                **s == Slot::Pending && self.may_run(**e, process, alive) && !self.held_for_resume(**e, alive)
            })
            .map(|(e, _)| *e)
            .next()
        else {
            return AssignReply::Wait { retry_after_ms: 500 };
        };
        let spec = self.specs[&episode].clone();
        let attempt = self.rng.random::<u64>();
        self.issued.entry(episode).or_default().push(attempt);
        self.slots.insert(episode, Slot::Running { worker: worker.to_string(), attempt, since: Instant::now() });
        let baseline = match spec.mode {
            RunMode::Train | RunMode::Eval => F32s(self.baseline.clone()),
            RunMode::Fixed | RunMode::Pbt => F32s::default(),
        };
        let config = match &spec.knobs {
            Some(knobs) => crate::pbt::member_config(&self.config, knobs),
            None => self.config.clone(),
        };
        AssignReply::Assigned(Box::new(Assignment {
            run: self.run.clone(),
            episode,
            attempt,
            mode: spec.mode,
            seed: spec.seed,
            epsilon: self.epsilon,
            n_epochs: spec.n_epochs,
            config,
            baseline,
        }))
    }

    /// Whether the worker process `process` may run `episode`: it has not failed there, or
    /// every live process has run it (or the plan's members must all run at once).
    fn may_run(&self, episode: u64, process: &str, alive: &BTreeSet<String>) -> bool {
        let Some(failures) = self.failures.get(&episode) else { return true };
        let failed_on: BTreeSet<&str> = failures.iter().map(|f| worker_process(&f.slot)).collect();
        let elsewhere = alive.iter().any(|w| !failed_on.contains(w.as_str()));
        !(self.avoids_failed_workers() && failed_on.contains(process) && elsewhere)
    }

    /// Whether a failed episode goes to another worker process: not in PBT, whose members wait
    /// for each other, so the one failed member must not wait for another process's slot.
    fn avoids_failed_workers(&self) -> bool {
        !matches!(self.plan, Plan::Pbt { .. })
    }

    /// Takes a worker's report that `(episode, attempt)` failed on the slot `slot` with
    /// `message`, while the worker processes `alive` are up. The episode runs again, unless the
    /// failure was `fatal` or the same message came back [`FAILURES_TO_STOP`] times, on as many
    /// different processes as are alive (up to that many; one in PBT): then the run stops.
    pub fn failed(
        &mut self,
        episode: u64,
        attempt: u64,
        slot: &str,
        fatal: bool,
        message: &str,
        alive: &BTreeSet<String>,
    ) -> FailureVerdict {
        let running = matches!(self.slots.get(&episode), Some(Slot::Running { attempt: a, .. }) if *a == attempt);
        if self.failure.is_some() || !running {
            return FailureVerdict::Unknown;
        }
        self.slots.insert(episode, Slot::Pending);
        let needed = if self.avoids_failed_workers() { FAILURES_TO_STOP.min(alive.len().max(1)) } else { 1 };
        let failures = self.failures.entry(episode).or_default();
        failures.push(Failure { slot: slot.to_string(), message: message.to_string() });
        let alike: Vec<&Failure> = failures.iter().filter(|f| f.message == message).collect();
        let processes: BTreeSet<&str> = alike.iter().map(|f| worker_process(&f.slot)).collect();
        if !fatal && (alike.len() < FAILURES_TO_STOP || processes.len() < needed) {
            return FailureVerdict::Retry { alike: alike.len() as u32 };
        }
        let failure = RunFailure {
            stage: self.stage,
            episode,
            message: message.to_string(),
            fatal,
            failures: alike.len() as u32,
            workers: alike.iter().map(|f| f.slot.clone()).collect(),
            time_ms: autombpo_proto::metrics::now_ms(),
        };
        self.failure = Some(failure.clone());
        FailureVerdict::Stop(failure)
    }

    /// Whether `(episode, attempt)` is still worth acting for (not superseded, the run not
    /// stopped).
    pub fn is_live(&self, episode: u64, attempt: u64) -> bool {
        if self.failure.is_some() {
            return false;
        }
        match self.slots.get(&episode) {
            Some(Slot::Running { attempt: a, .. }) => *a == attempt || self.was_issued(episode, attempt),
            Some(Slot::Pending) => self.was_issued(episode, attempt),
            Some(Slot::Done { .. }) | None => false,
        }
    }

    /// ε of the episode an act query belongs to.
    pub fn epsilon_of(&self, episode: u64) -> f32 {
        match self.specs.get(&episode) {
            Some(spec) if spec.mode == RunMode::Train => self.epsilon,
            _ => 0.0,
        }
    }

    /// The MBPO seed of a planned episode of the current stage.
    pub fn seed_of(&self, episode: u64) -> Option<u64> {
        self.specs.get(&episode).map(|spec| spec.seed)
    }

    fn was_issued(&self, episode: u64, attempt: u64) -> bool {
        self.issued.get(&episode).is_some_and(|a| a.contains(&attempt))
    }

    /// How to treat a submission (before it is persisted).
    pub fn verdict(&self, t: &Trajectory) -> Verdict {
        if t.run != self.run || !self.was_issued(t.episode, t.attempt) {
            return Verdict::Unknown;
        }
        match self.slots.get(&t.episode) {
            Some(Slot::Done { attempt }) if *attempt == t.attempt => Verdict::Duplicate,
            Some(Slot::Done { .. }) => Verdict::Stale,
            Some(_) if !t.complete => Verdict::Incomplete,
            Some(_) => Verdict::Count,
            None => Verdict::Unknown,
        }
    }

    /// Applies a persisted submission of verdict `Count` or `Incomplete`.
    pub fn record(&mut self, t: Trajectory, verdict: Verdict) {
        match verdict {
            Verdict::Count => {
                self.slots.insert(t.episode, Slot::Done { attempt: t.attempt });
                self.done.insert(t.episode, t);
            }
            Verdict::Incomplete => {
                if matches!(self.slots.get(&t.episode), Some(Slot::Running { attempt, .. }) if *attempt == t.attempt) {
                    self.slots.insert(t.episode, Slot::Pending);
                }
            }
            Verdict::Duplicate | Verdict::Stale | Verdict::Unknown => {}
        }
    }

    /// A refused submission's episode runs again (a new attempt), as an incomplete one does.
    pub fn refused(&mut self, episode: u64, attempt: u64) {
        if matches!(self.slots.get(&episode), Some(Slot::Running { attempt: a, .. }) if *a == attempt) {
            self.slots.insert(episode, Slot::Pending);
        }
    }

    /// Restores counted episodes of the current stage from disk (resume).
    pub fn restore(&mut self, trajectories: Vec<Trajectory>) -> usize {
        let mut restored = 0;
        for t in trajectories {
            let planned = self.specs.get(&t.episode).is_some_and(|spec| spec.mode == t.mode && spec.seed == t.seed);
            if t.run == self.run && planned && t.complete && !self.done.contains_key(&t.episode) {
                self.issued.entry(t.episode).or_default().push(t.attempt);
                self.slots.insert(t.episode, Slot::Done { attempt: t.attempt });
                self.done.insert(t.episode, t);
                restored += 1;
            }
        }
        restored
    }

    /// Re-queues what the worker slot `worker` (`<process>/<slot>`) still holds. A slot runs one
    /// episode at a time, so a slot that asks for another has given up the one it held (the
    /// episode failed on the worker, or the reply to its last assign query never reached it);
    /// without this the episode would wait for the worker to leave, and its stage with it.
    pub fn release_slot(&mut self, worker: &str) -> Vec<u64> {
        self.slot_gave_up(worker);
        self.requeue_running(|w, _| w == worker)
    }

    /// Hands the episodes of a vanished worker to others.
    pub fn worker_lost(&mut self, worker: &str) -> Vec<u64> {
        self.requeue_running(|w, _| worker_process(w) == worker)
    }

    /// Re-queues episodes running for longer than `grace` ([`TOKEN_GRACE`]) on workers not in
    /// `alive`.
    pub fn requeue_unseen(&mut self, alive: &BTreeSet<String>, grace: Duration) -> Vec<u64> {
        self.requeue_running(|w, since| !alive.contains(worker_process(w)) && since.elapsed() > grace)
    }

    /// Makes the running episodes whose slot (`worker`, running since) matches pending again.
    fn requeue_running(&mut self, picked: impl Fn(&str, &Instant) -> bool) -> Vec<u64> {
        let episodes: Vec<u64> = self
            .slots
            .iter()
            .filter(|(_, s)| matches!(s, Slot::Running { worker, since, .. } if picked(worker, since)))
            .map(|(e, _)| *e)
            .collect();
        for episode in &episodes {
            self.slots.insert(*episode, Slot::Pending);
        }
        episodes
    }

    /// Episodes (pending, running, done) of the stage.
    pub fn counts(&self) -> (usize, usize, usize) {
        let mut counts = (0, 0, 0);
        for slot in self.slots.values() {
            match slot {
                Slot::Pending => counts.0 += 1,
                Slot::Running { .. } => counts.1 += 1,
                Slot::Done { .. } => counts.2 += 1,
            }
        }
        counts
    }

    /// The stage's episodes a worker holds now.
    pub fn running(&self) -> Vec<u64> {
        self.slots.iter().filter(|(_, s)| matches!(s, Slot::Running { .. })).map(|(e, _)| *e).collect()
    }

    pub fn stage_complete(&self) -> bool {
        !self.finished && !self.slots.is_empty() && self.slots.values().all(|s| matches!(s, Slot::Done { .. }))
    }

    /// The counted trajectories of the stage, by episode.
    pub fn stage_trajectories(&self) -> Vec<&Trajectory> {
        self.done.values().collect()
    }
}

/// Worker process id of an `AssignRequest` worker string `<process>/<slot>`.
pub fn worker_process(worker: &str) -> &str {
    worker.split('/').next().unwrap_or(worker)
}

mod resume;
#[cfg(test)]
mod tests;
