//! The coordinator's unit tests: assignment, verdicts, re-queueing, stage completion and the
//! failed-episode bookkeeping that stops a run.

use super::*;
use autombpo_proto::{AssignReply, Knob, Knobs};

use crate::store::Issued;

fn coordinator() -> Coordinator {
    let config = RunConfig::preset("smoke").unwrap();
    Coordinator::new("r", config, Plan::Train, vec![0.0; 2], 100, 0)
}

fn take(c: &mut Coordinator, worker: &str) -> Assignment {
    take_among(c, worker, &BTreeSet::new())
}

fn take_among(c: &mut Coordinator, worker: &str, alive: &BTreeSet<String>) -> Assignment {
    match c.assign(worker, alive) {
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
    assert!(matches!(c.assign("w2/0", &BTreeSet::new()), AssignReply::Wait { .. }));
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
    assert_eq!(c.assign("w1/0", &BTreeSet::new()), AssignReply::Finished);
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
    after.restore_issued(&[Issued { episode: a.episode, attempt: a.attempt, slot: None }]);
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
    assert_eq!(got, vec![(RunMode::Eval, 5, n), (RunMode::Fixed, 5, n), (RunMode::Eval, 6, n), (RunMode::Fixed, 6, n)]);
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
    assert!(matches!(alone.assign("w/0", &BTreeSet::new()), AssignReply::Wait { .. }), "and nothing else");
}

fn alive(processes: &[&str]) -> BTreeSet<String> {
    processes.iter().map(|p| p.to_string()).collect()
}

const REFUSED: &str = "env server e1 refused to make the env: InvalidArgument: env 'CartPole-v1': its action space is \
                       Discrete(2); AutoMBPO needs a flat (1-D) continuous Box";
const LOST: &str = "environment lost: no env server with free room is alive";

/// Runs `episode` (the next one handed to `slot`) and reports it failed with `message`.
fn fail(c: &mut Coordinator, slot: &str, message: &str, alive: &BTreeSet<String>) -> (u64, FailureVerdict) {
    let a = take_among(c, slot, alive);
    (a.episode, c.failed(a.episode, a.attempt, slot, false, message, alive))
}

#[test]
fn a_fatal_failure_stops_the_run_at_once_with_the_env_server_s_message() {
    let mut c = coordinator();
    let up = alive(&["w1", "w2"]);
    let a = take_among(&mut c, "w1/0", &up);
    let FailureVerdict::Stop(failure) = c.failed(a.episode, a.attempt, "w1/0", true, REFUSED, &up) else {
        panic!("a fatal failure stops the run");
    };
    assert_eq!((failure.episode, failure.stage, failure.fatal, failure.failures), (a.episode, 0, true, 1));
    assert_eq!((failure.message.as_str(), failure.workers.clone()), (REFUSED, vec!["w1/0".to_string()]));
    assert_eq!(c.failure(), Some(&failure));
    // Nothing more is handed out or acted for, and later reports change nothing.
    assert_eq!(c.assign("w2/0", &up), AssignReply::Finished);
    assert!(!c.is_live(a.episode, a.attempt));
    assert_eq!(c.failed(a.episode, a.attempt, "w1/0", true, REFUSED, &up), FailureVerdict::Unknown);
}

#[test]
fn three_alike_failures_on_the_only_worker_stop_the_run_and_other_messages_do_not_add_up() {
    let mut c = coordinator();
    let up = alive(&["w1"]);
    assert_eq!(fail(&mut c, "w1/0", LOST, &up).1, FailureVerdict::Retry { alike: 1 });
    assert_eq!(fail(&mut c, "w1/0", "environment lost: timeout on e2", &up).1, FailureVerdict::Retry { alike: 1 });
    assert_eq!(fail(&mut c, "w1/0", LOST, &up).1, FailureVerdict::Retry { alike: 2 });
    assert_eq!(c.counts(), (2, 0, 0), "each failed attempt's episode is pending again");
    let (episode, verdict) = fail(&mut c, "w1/0", LOST, &up);
    let FailureVerdict::Stop(failure) = verdict else { panic!("the third alike failure stops the run: {verdict:?}") };
    assert_eq!((failure.episode, failure.fatal, failure.failures), (episode, false, 3));
    assert_eq!(failure.workers, vec!["w1/0"; 3]);
    assert!(failure.to_string().contains("failed 3 times alike") && failure.to_string().contains(LOST));
}

#[test]
fn with_several_workers_alive_a_failed_episode_goes_elsewhere_and_stops_only_on_three_of_them() {
    let mut c = coordinator();
    let up = alive(&["w1", "w2", "w3"]);
    let (failed, _) = fail(&mut c, "w1/0", LOST, &up);
    // w1 (any of its slots) gets the other episode; once that is taken, it waits.
    let other = take_among(&mut c, "w1/1", &up);
    assert_ne!(other.episode, failed);
    assert!(matches!(c.assign("w1/0", &up), AssignReply::Wait { .. }), "not the episode that failed on w1");
    let (again, verdict) = fail(&mut c, "w2/0", LOST, &up);
    assert_eq!((again, verdict), (failed, FailureVerdict::Retry { alike: 2 }));
    let (again, verdict) = fail(&mut c, "w3/0", LOST, &up);
    assert_eq!(again, failed);
    assert!(matches!(verdict, FailureVerdict::Stop(ref f) if f.failures == 3 && f.workers == ["w1/0", "w2/0", "w3/0"]));

    // Three alike on one of two live workers do not stop the run: every live one must have seen it.
    let mut c = coordinator();
    let two = alive(&["w1", "w2"]);
    let _busy = take_among(&mut c, "w2/0", &two);
    let (failed, _) = fail(&mut c, "w1/0", LOST, &two);
    assert!(matches!(c.assign("w1/0", &two), AssignReply::Wait { .. }), "it waits for w2");
    // While w1 is the only one alive, the episode comes back to it.
    let one = alive(&["w1"]);
    assert_eq!(fail(&mut c, "w1/0", LOST, &one), (failed, FailureVerdict::Retry { alike: 2 }));
    let a = take_among(&mut c, "w1/0", &one);
    assert_eq!(
        c.failed(a.episode, a.attempt, "w1/0", false, LOST, &two),
        FailureVerdict::Retry { alike: 3 },
        "w2 is back"
    );
}

#[test]
fn reports_of_attempts_not_running_are_not_counted_and_lost_workers_count_nothing() {
    let mut c = coordinator();
    let up = alive(&["w1", "w2"]);
    let a = take_among(&mut c, "w1/0", &up);
    // The worker left: the episode is re-queued, uncounted; its late report changes nothing.
    assert_eq!(c.worker_lost("w1"), vec![a.episode]);
    assert_eq!(c.failed(a.episode, a.attempt, "w1/0", true, REFUSED, &up), FailureVerdict::Unknown);
    let b = take_among(&mut c, "w2/0", &up);
    assert_eq!(b.episode, a.episode, "not held back: it never failed");
    assert_eq!(c.failed(b.episode, 12345, "w2/0", true, REFUSED, &up), FailureVerdict::Unknown, "forged attempt");
    assert_eq!(c.failed(b.episode, b.attempt, "w2/0", false, LOST, &up), FailureVerdict::Retry { alike: 1 });
    assert_eq!(c.failed(b.episode, b.attempt, "w2/0", false, LOST, &up), FailureVerdict::Unknown, "reported twice");
    assert!(c.failure().is_none());
    // A slot that asks again without a report gives its episode up uncounted, as before.
    let d = take_among(&mut c, "w1/0", &up);
    assert_eq!(c.release_slot("w1/0"), vec![d.episode]);
    assert!(c.failure().is_none());
}

#[test]
fn a_pbt_member_that_failed_runs_again_on_the_same_worker_and_stops_there() {
    let config = RunConfig::preset("smoke").unwrap();
    let knobs = PbtKnobs {
        knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 10.0), (Knob::Rollout, 1.0)]),
        model_train_every: 250,
    };
    let mut c = Coordinator::new("r", config, Plan::Pbt { initial: vec![knobs; 2] }, vec![], 0, 0);
    let up = alive(&["w1", "w2"]);
    let _other = take_among(&mut c, "w2/0", &up);
    let (member, _) = fail(&mut c, "w1/0", LOST, &up);
    assert_eq!(fail(&mut c, "w1/0", LOST, &up), (member, FailureVerdict::Retry { alike: 2 }));
    assert!(matches!(fail(&mut c, "w1/0", LOST, &up), (m, FailureVerdict::Stop(_)) if m == member));
}

#[test]
fn pbt_members_run_the_given_seeds_or_the_seed_base_plus_their_index() {
    let knobs = PbtKnobs {
        knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 10.0), (Knob::Rollout, 1.0)]),
        model_train_every: 250,
    };
    let mut config = RunConfig::preset("smoke").unwrap();
    let c = Coordinator::new("r", config.clone(), Plan::Pbt { initial: vec![knobs; 3] }, vec![], 40, 0);
    assert_eq!((0..3).map(|m| c.seed_of(m)).collect::<Vec<_>>(), [Some(40), Some(41), Some(42)]);
    config.pbt.member_seeds = vec![6000, 7000, 7016];
    let c = Coordinator::new("r", config, Plan::Pbt { initial: vec![knobs; 3] }, vec![], 40, 0);
    assert_eq!((0..3).map(|m| c.seed_of(m)).collect::<Vec<_>>(), [Some(6000), Some(7000), Some(7016)]);
}

#[test]
fn an_episode_handed_out_before_a_resume_waits_for_its_slot_and_its_act_takes_it_back() {
    let mut before = coordinator();
    let a = take(&mut before, "w1/0");
    let alive: BTreeSet<String> = ["w1".to_string(), "w2".to_string()].into();
    let mut after = coordinator();
    after.restore_issued(&[Issued { episode: a.episode, attempt: a.attempt, slot: Some("w1/0".into()) }]);
    after.serving_since(Instant::now());
    // Other slots get the stage's other episode, not the one w1/0 still runs.
    let b = take_among(&mut after, "w2/0", &alive);
    assert_ne!(b.episode, a.episode);
    assert!(matches!(after.assign("w2/1", &alive), AssignReply::Wait { .. }));
    assert!(!after.adopt(a.episode, a.attempt ^ 1), "an attempt never handed out takes nothing back");
    assert!(after.adopt(a.episode, a.attempt));
    assert!(!after.adopt(a.episode, a.attempt), "taken back once");
    let mut running = vec![a.episode, b.episode];
    running.sort();
    assert_eq!(after.running(), running);
    assert_eq!(after.worker_lost("w1"), vec![a.episode], "running on its slot again, it goes with its worker");
    assert_eq!(after.verdict(&finished(&a, true)), Verdict::Count);
}

#[test]
fn an_episode_from_before_a_resume_goes_to_others_once_its_slot_asks_again() {
    let mut before = coordinator();
    let a = take(&mut before, "w1/0");
    let alive: BTreeSet<String> = ["w1".to_string()].into();
    let mut after = coordinator();
    after.restore_issued(&[Issued { episode: a.episode, attempt: a.attempt, slot: Some("w1/0".into()) }]);
    after.serving_since(Instant::now());
    let other = take_among(&mut after, "w1/1", &alive);
    assert_ne!(other.episode, a.episode, "w1/0 may still run it");
    after.release_slot("w1/0");
    assert_eq!(take_among(&mut after, "w1/0", &alive).episode, a.episode, "a slot that asks has given it up");
}

#[test]
fn an_episode_from_before_a_resume_waits_for_its_worker_to_reconnect_for_the_token_grace() {
    let mut before = coordinator();
    let a = take(&mut before, "w1/0");
    let nobody = BTreeSet::new();
    let mut after = coordinator();
    after.restore_issued(&[Issued { episode: a.episode, attempt: a.attempt, slot: Some("w1/0".into()) }]);
    // The learner is w1's router: w1 is not seen until it has reconnected, seconds after.
    assert_ne!(take_among(&mut after, "w2/0", &nobody).episode, a.episode, "held before serving");
    after.serving_since(Instant::now() - TOKEN_GRACE / 2);
    assert!(matches!(after.assign("w2/1", &nobody), AssignReply::Wait { .. }), "held within the grace");
    after.serving_since(Instant::now() - TOKEN_GRACE - Duration::from_secs(1));
    assert_eq!(take_among(&mut after, "w2/1", &nobody).episode, a.episode, "w1 never came back");
}
