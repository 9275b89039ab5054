//! The 2-core pipeline: a real env server, the real learner and one real
//! worker on loopback, smoke preset with its baseline.

use std::collections::BTreeMap;
use std::path::Path;

use autombpo_tests::*;

fn stage_episodes(dir: &Path) -> Vec<Vec<u64>> {
    std::fs::read_to_string(dir.join("stages.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["episodes"].as_array().unwrap().iter().map(|e| e.as_u64().unwrap()).collect()
        })
        .collect()
}

/// Every episode of the run is counted exactly once, in its own stage.
fn assert_counted_once(dir: &Path) {
    assert_eq!(stage_episodes(dir), vec![vec![0, 1], vec![2, 3]], "two stages of two episodes");
    let mut complete: BTreeMap<u64, usize> = BTreeMap::new();
    for (name, t) in trajectories(dir) {
        if t.complete {
            *complete.entry(t.episode).or_default() += 1;
        } else {
            assert!(name.contains("incomplete"));
        }
    }
    assert_eq!(complete, (0..4).map(|e| (e, 1)).collect(), "one persisted trajectory per episode");
    // One update a stage, none applied twice (a learner killed inside a stage end redoes it from
    // the committed parameters): the controller's version is the number of stages.
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["policy_version"].as_u64(), Some(2), "{state}");
    let current: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("checkpoints/current.json")).unwrap()).unwrap();
    assert_eq!(current["version"].as_u64(), Some(2), "current holds the last update: {current}");
    assert!(!dir.join("checkpoints/next.ot").exists(), "no stage end left half done");
}

#[test]
fn baseline_then_two_training_stages_leave_checkpoints_logs_and_trajectories() {
    let rig = Rig::new("pipeline", "envP");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = logs.path().join("run");
    let dir = run_dir.to_string_lossy().into_owned();

    let mut train_without =
        learner(logs.path(), "refused", &["train", "--preset", "smoke", "--run-dir", &dir], hub, "p1");
    let status = train_without.wait(secs(60)).expect("train without a baseline exits");
    assert!(!status.success());
    assert!(train_without.log_text().contains("autombpo-learner baseline"), "{}", train_without.log_text());

    let mut base = learner(logs.path(), "baseline", &["baseline", "--preset", "smoke", "--run-dir", &dir], hub, "p1");
    let mut w = worker(logs.path(), "w-base", hub, "p1", 1);
    finish(&mut w, secs(300));
    finish(&mut base, secs(60));
    let baseline: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("baseline.json")).unwrap()).unwrap();
    assert_eq!(baseline["curve"].as_array().unwrap().len(), 2, "one value per epoch");

    let mut train = learner(logs.path(), "train", &["train", "--preset", "smoke", "--run-dir", &dir], hub, "p1");
    let mut w = worker(logs.path(), "w-train", hub, "p1", 1);
    finish(&mut w, secs(600));
    finish(&mut train, secs(60));

    for file in
        ["config.toml", "state.json", "checkpoints/best.ot", "checkpoints/current.ot", "checkpoints/config.toml"]
    {
        assert!(run_dir.join(file).is_file(), "{file} missing");
    }
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("state.json")).unwrap()).unwrap();
    assert_eq!((state["stage"].as_u64(), state["finished"].as_bool()), (Some(2), Some(true)));
    assert_counted_once(&run_dir);
}

#[test]
fn a_killed_learner_resumes_and_counts_every_episode_once() {
    let rig = Rig::new("resume", "envR");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();

    let mut first = learner(logs.path(), "learner1", &["train", "--preset", "smoke", "--run-dir", &dir], hub, "p2");
    let mut w = worker(logs.path(), "w-resume", hub, "p2", 1);
    // With the only worker held, stage 1 cannot end while an episode of it is not handed in.
    freeze_when(secs(300), "the first stage", &[&w], || !stage_episodes(&run_dir).is_empty());
    assert!(
        stage_episodes(&run_dir) == vec![vec![0, 1]] && ![2, 3].iter().all(|&e| handed_in(&w.log_text(), e)),
        "the learner is killed after stage 0, inside stage 1"
    );
    first.kill();
    w.thaw();
    let mut second = learner(logs.path(), "learner2", &["train", "--resume", &dir], hub, "p2");
    finish(&mut w, secs(600));
    finish(&mut second, secs(60));
    assert!(second.log_text().contains("resumed run"), "{}", second.log_text());
    assert_counted_once(&run_dir);
}

/// Every file under `dir` with a hash of its bytes.
fn hashes(dir: &Path) -> BTreeMap<String, u32> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, u32>) {
        for entry in std::fs::read_dir(dir).expect("readable dir") {
            let path = entry.expect("dir entry").path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let name = path.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(name, crc32fast::hash(&std::fs::read(&path).expect("readable file")));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// `launch`, as the deploy recipes run it, from an empty run dir: the baseline, then training,
/// with one worker that stays between the two; killed during training it resumes when launched
/// again; launched once more on the finished run it exits at once and changes nothing.
#[test]
fn launch_runs_baseline_then_training_resumes_and_leaves_a_finished_run_alone() {
    let rig = Rig::new("launch", "envL");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = logs.path().join("run");
    let dir = run_dir.to_string_lossy().into_owned();
    let launch = ["launch", "--preset", "smoke", "--run-dir", &dir];

    let mut first = learner(logs.path(), "launch1", &launch, hub, "p3");
    let mut w = worker(logs.path(), "w-launch", hub, "p3", 1);
    wait_until(secs(300), "the baseline and the first trained episode", || {
        run_dir.join("baseline.json").is_file() && trajectories(&run_dir).iter().any(|(_, t)| t.complete)
    });
    first.kill();
    let mut second = learner(logs.path(), "launch2", &launch, hub, "p3");
    finish(&mut w, secs(600));
    finish(&mut second, secs(60));
    assert!(second.log_text().contains("resumed run"), "{}", second.log_text());
    let worker_log = plain(&w.log_text());
    for mode in ["mode=Fixed", "mode=Train"] {
        assert!(worker_log.contains(mode), "one worker serves both phases: no {mode} assignment\n{worker_log}");
    }
    assert_counted_once(&run_dir);

    let before = hashes(&run_dir);
    let mut third = learner(logs.path(), "launch3", &launch, hub, "p3");
    finish(&mut third, secs(30));
    assert!(third.log_text().contains("the run is finished"), "{}", third.log_text());
    assert_eq!(hashes(&run_dir), before, "a finished run launched again is left byte for byte");
}

/// `launch` drains on `<run-dir>/drain` (the Slurm recipe's time-limit path): the episode the
/// worker holds is handed in, no other is handed out, the learner exits 0 with the run
/// unfinished; launched again (the drain file gone) it finishes the run, nothing run twice.
#[test]
fn a_launched_learner_drains_on_its_drain_file_and_a_relaunch_finishes_the_run() {
    let rig = Rig::new("drain", "envD");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();
    let launch = ["launch", "--preset", "smoke", "--run-dir", &dir];

    let mut first = learner(logs.path(), "drain1", &launch, hub, "p4");
    let mut w = worker(logs.path(), "w-drain", hub, "p4", 1);
    // Held with an episode in hand, the worker cannot hand it in before the drain is seen.
    freeze_when(secs(300), "the worker holding a training episode", &[&w], || {
        episode_in_hand(&w.log_text()).is_some_and(|(_, since)| since.contains("mode=Train"))
    });
    let (held, _) = episode_in_hand(&w.log_text()).expect("the frozen worker holds an episode");
    std::fs::write(run_dir.join("drain"), b"").expect("drain file");
    wait_until(secs(30), "the learner draining", || plain(&first.log_text()).contains("draining: "));
    w.thaw();
    finish(&mut first, secs(300));
    let drained = plain(&first.log_text());
    assert!(drained.contains("drained: nothing in flight"), "{drained}");
    let after_drain = &drained[drained.find("draining: ").unwrap_or(0)..];
    assert!(!after_drain.contains("assigned episode="), "an episode handed out while draining:\n{after_drain}");
    assert!(
        after_drain.contains(&format!("submission episode={held} status=Accepted")),
        "episode {held}, in flight at the drain, was not handed in:\n{after_drain}"
    );
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["finished"].as_bool(), Some(false), "a drained run is unfinished");

    std::fs::remove_file(run_dir.join("drain")).expect("drain file removed");
    let mut second = learner(logs.path(), "drain2", &launch, hub, "p4");
    finish(&mut w, secs(600));
    finish(&mut second, secs(60));
    let resumed = plain(&second.log_text());
    assert!(resumed.contains("resumed run"), "{resumed}");
    assert!(!resumed.contains(&format!("assigned episode={held} ")), "episode {held} ran again:\n{resumed}");
    assert_counted_once(&run_dir);
}
