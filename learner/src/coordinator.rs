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
    finished: bool,
    rng: StdRng,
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
            finished: false,
            rng: StdRng::from_os_rng(),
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

    /// ε of a stage: max(0, 1 − stage / epsilon_stages), 0 when disabled (docs/ARCHITECTURE.md §6).
    /// RoR never explores less than `ror_min_epsilon` (see `ror.rs`).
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
                        seed: self.seed_base + episode,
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

    /// The next pending episode for `worker`, or wait / finished.
    pub fn assign(&mut self, worker: &str) -> AssignReply {
        if self.finished {
            return AssignReply::Finished;
        }
        let Some(episode) = self.slots.iter().find(|(_, s)| **s == Slot::Pending).map(|(e, _)| *e) else {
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

    /// Whether `(episode, attempt)` is still worth acting for (not superseded).
    pub fn is_live(&self, episode: u64, attempt: u64) -> bool {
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

    /// Re-learns attempts handed out before a restart: their submissions still count,
    /// while the episodes themselves stay pending (their workers are unknown now).
    pub fn restore_issued(&mut self, issued: &[(u64, u64)]) {
        for (episode, attempt) in issued {
            if self.specs.contains_key(episode) && !self.was_issued(*episode, *attempt) {
                self.issued.entry(*episode).or_default().push(*attempt);
            }
        }
    }

    /// Re-queues what the worker slot `worker` (`<process>/<slot>`) still holds. A slot runs one
    /// episode at a time, so a slot that asks for another has given up the one it held (the
    /// episode failed on the worker, or the reply to its last assign query never reached it);
    /// without this the episode would wait for the worker to leave, and its stage with it.
    pub fn release_slot(&mut self, worker: &str) -> Vec<u64> {
        let held: Vec<u64> = self
            .slots
            .iter()
            .filter(|(_, s)| matches!(s, Slot::Running { worker: w, .. } if w == worker))
            .map(|(e, _)| *e)
            .collect();
        for episode in &held {
            self.slots.insert(*episode, Slot::Pending);
        }
        held
    }

    /// Hands the episodes of a vanished worker to others.
    pub fn worker_lost(&mut self, worker: &str) -> Vec<u64> {
        let lost: Vec<u64> = self
            .slots
            .iter()
            .filter(|(_, s)| matches!(s, Slot::Running { worker: w, .. } if worker_process(w) == worker))
            .map(|(e, _)| *e)
            .collect();
        for episode in &lost {
            self.slots.insert(*episode, Slot::Pending);
        }
        lost
    }

    /// Re-queues episodes running for longer than `grace` on workers not in `alive`.
    pub fn requeue_unseen(&mut self, alive: &BTreeSet<String>, grace: Duration) -> Vec<u64> {
        let ghosts: Vec<u64> = self
            .slots
            .iter()
            .filter(|(_, s)| {
                matches!(s, Slot::Running { worker, since, .. }
                    if !alive.contains(worker_process(worker)) && since.elapsed() > grace)
            })
            .map(|(e, _)| *e)
            .collect();
        for episode in &ghosts {
            self.slots.insert(*episode, Slot::Pending);
        }
        ghosts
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

#[cfg(test)]
mod tests {
    use super::*;
    use autombpo_proto::AssignReply;

    fn coordinator() -> Coordinator {
        let config = RunConfig::preset("smoke").unwrap();
        Coordinator::new("r", config, Plan::Train, vec![0.0; 2], 100, 0)
    }

    fn take(c: &mut Coordinator, worker: &str) -> Assignment {
        match c.assign(worker) {
            AssignReply::Assigned(a) => *a,
            other => panic!("expected an assignment, got {other:?}"),
        }
    }

    fn finished(a: &Assignment, complete: bool) -> Trajectory {
        Trajectory {
            run: a.run.clone(),
            episode: a.episode,
            attempt: a.attempt,
            worker: "w".into(),
            mode: a.mode,
            env: "x".into(),
            seed: a.seed,
            complete,
            steps: vec![],
            epoch_returns: F32s(vec![1.0]),
            env_failovers: 0,
            model_errors: F32s::default(),
        }
    }

    #[test]
    fn a_stage_hands_out_each_episode_once_then_waits() {
        let mut c = coordinator();
        let a = take(&mut c, "w1/0");
        let b = take(&mut c, "w1/1");
        assert_ne!(a.episode, b.episode);
        assert_eq!((a.seed, a.epsilon), (100, 1.0));
        assert!(matches!(c.assign("w2/0"), AssignReply::Wait { .. }));
        for x in [&a, &b] {
            let t = finished(x, true);
            assert_eq!(c.verdict(&t), Verdict::Count);
            c.record(t, Verdict::Count);
        }
        assert!(c.stage_complete());
        c.begin_stage(1);
        assert_eq!(c.epsilon(), 0.5);
        let a = take(&mut c, "w1/0");
        assert_eq!(a.episode, 2);
        c.begin_stage(2);
        assert!(c.is_finished());
        assert_eq!(c.assign("w1/0"), AssignReply::Finished);
    }

    #[test]
    fn a_slot_that_asks_again_gives_up_its_episode_and_it_runs_again() {
        let mut c = coordinator();
        let given_up = take(&mut c, "w1/0");
        let kept = take(&mut c, "w2/0");
        assert_eq!(c.release_slot("w2/1"), Vec::<u64>::new(), "another slot of w2 holds nothing");
        assert_eq!(c.release_slot("w1/0"), vec![given_up.episode]);
        assert_eq!(c.counts(), (1, 1, 0));
        let again = take(&mut c, "w3/0");
        assert_eq!(again.episode, given_up.episode);
        assert_ne!(again.attempt, given_up.attempt);
        // The first attempt still counts if it arrives after all; the slot that kept its episode
        // submits as usual.
        for t in [finished(&given_up, true), finished(&kept, true)] {
            assert_eq!(c.verdict(&t), Verdict::Count);
            c.record(t, Verdict::Count);
        }
        assert!(c.stage_complete());
    }

    #[test]
    fn duplicates_and_stale_attempts_are_not_counted_twice() {
        let mut c = coordinator();
        let first = take(&mut c, "w1/0");
        assert_eq!(c.worker_lost("w1"), vec![first.episode]);
        let second = take(&mut c, "w2/0");
        assert_eq!(second.episode, first.episode);
        assert_ne!(second.attempt, first.attempt);
        // The first worker comes back and submits its attempt: it is counted ...
        let t1 = finished(&first, true);
        assert_eq!(c.verdict(&t1), Verdict::Count);
        c.record(t1.clone(), Verdict::Count);
        // ... its retried submit is a duplicate, and the re-assigned attempt is stale.
        assert_eq!(c.verdict(&t1), Verdict::Duplicate);
        assert_eq!(c.verdict(&finished(&second, true)), Verdict::Stale);
        assert!(!c.is_live(second.episode, second.attempt));
        assert_eq!(c.counts(), (1, 0, 1));
        let mut forged = finished(&second, true);
        forged.attempt = 12345;
        assert_eq!(c.verdict(&forged), Verdict::Unknown);
    }

    #[test]
    fn episodes_of_workers_never_seen_alive_are_requeued() {
        let mut c = coordinator();
        let a = take(&mut c, "ghost/0");
        let b = take(&mut c, "real/0");
        let alive: BTreeSet<String> = ["real".to_string()].into();
        assert!(c.requeue_unseen(&alive, Duration::from_secs(60)).is_empty(), "within the grace period");
        assert_eq!(c.requeue_unseen(&alive, Duration::ZERO), vec![a.episode]);
        assert_ne!(a.episode, b.episode);
        assert_eq!(c.counts(), (1, 1, 0));
    }

    #[test]
    fn incomplete_submissions_put_the_episode_back() {
        let mut c = coordinator();
        let a = take(&mut c, "w1/0");
        let t = finished(&a, false);
        assert_eq!(c.verdict(&t), Verdict::Incomplete);
        c.record(t, Verdict::Incomplete);
        assert_eq!(take(&mut c, "w2/0").episode, a.episode);
    }

    #[test]
    fn restore_counts_persisted_episodes_of_the_stage() {
        let mut c = coordinator();
        let a = take(&mut c, "w1/0");
        let mut other_stage = finished(&a, true);
        other_stage.episode = 3;
        let mut baseline_run = finished(&a, true);
        baseline_run.mode = RunMode::Fixed;
        let mut fresh = coordinator();
        assert_eq!(fresh.restore(vec![finished(&a, true), other_stage, baseline_run]), 1);
        assert_eq!(fresh.counts(), (1, 0, 1));
        assert_eq!(fresh.verdict(&finished(&a, true)), Verdict::Duplicate);
    }

    #[test]
    fn attempts_from_before_a_restart_still_count() {
        let mut before = coordinator();
        let a = take(&mut before, "w1/0");
        let mut after = coordinator();
        after.restore_issued(&[(a.episode, a.attempt)]);
        assert!(after.is_live(a.episode, a.attempt));
        assert_eq!(after.verdict(&finished(&a, true)), Verdict::Count);
    }

    #[test]
    fn eval_plan_pairs_controller_and_fixed_runs_on_the_same_seeds() {
        let config = RunConfig::preset("smoke").unwrap();
        let plan = Plan::Eval { seeds: vec![5, 6], fixed: true, acting: Acting::Sample };
        let mut c = Coordinator::new("r", config.clone(), plan, vec![], 0, 0);
        let got: Vec<(RunMode, u64, u32)> =
            (0..4).map(|_| take(&mut c, "w/0")).map(|a| (a.mode, a.seed, a.n_epochs)).collect();
        let n = config.mbpo.eval_epochs;
        assert_eq!(
            got,
            vec![(RunMode::Eval, 5, n), (RunMode::Fixed, 5, n), (RunMode::Eval, 6, n), (RunMode::Fixed, 6, n)]
        );
        let mut alone = Coordinator::new(
            "r",
            config,
            Plan::Eval { seeds: vec![5, 6], fixed: false, acting: Acting::Sample },
            vec![],
            0,
            0,
        );
        let got: Vec<(RunMode, u64)> = (0..2).map(|_| take(&mut alone, "w/0")).map(|a| (a.mode, a.seed)).collect();
        assert_eq!(got, vec![(RunMode::Eval, 5), (RunMode::Eval, 6)], "--controller-only: no fixed runs");
        assert!(matches!(alone.assign("w/0"), AssignReply::Wait { .. }), "and nothing else");
    }
}
