//! The coordinator's unit tests: assignment, verdicts, re-queueing and stage completion.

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
    assert!(matches!(alone.assign("w/0"), AssignReply::Wait { .. }), "and nothing else");
}
