//! The paper's baselines and studies on the smoke preset, with the real binaries over loopback:
//! PBT exchanging a snapshot, a controller transferred to another env, an ablation that shrinks
//! the controller's input, an evaluation that gives the same bits on any number of slots, and
//! one that acts by argmax.

use std::path::Path;
use std::sync::Mutex;

use autombpo_proto::Trajectory;
use autombpo_tests::*;

/// The studies each run a whole pipeline; one at a time keeps them inside their timeouts on
/// two cores.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// The JSON in `path`, or None while it is missing or half written.
fn read_json_if(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn rig(tag: &str) -> Rig {
    Rig::new(tag, &format!("env-{tag}"))
}

fn persisted(dir: &Path) -> Vec<Trajectory> {
    trajectories(dir).into_iter().map(|(_, t)| t).collect()
}

/// `train` on the smoke preset for one stage of one hyper-episode into `dir`, as run `run`;
/// returns the run dir's path.
fn train_one_stage(rig: &Rig, dir: &Path, run: &str) -> String {
    let logs = rig.logs.path();
    let src = smoke_run_dir(dir).to_string_lossy().into_owned();
    let mut train_args = vec!["train", "--preset", "smoke", "--run-dir", &src];
    train_args.extend(["--set", "learner.total_episodes=1", "--set", "learner.episodes_per_stage=1"]);
    let mut train = learner(logs, &format!("train-{run}"), &train_args, &rig.hub, run);
    let mut w = worker(logs, &format!("w-train-{run}"), &rig.hub, run, 1);
    finish(&mut w, secs(300));
    finish(&mut train, secs(60));
    src
}

#[test]
fn pbt_population_of_three_exchanges_a_snapshot_and_the_copy_continues_from_it() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("pbt");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = logs.path().join("pbt-run");
    let dir = run_dir.to_string_lossy().into_owned();

    let mut pbt =
        learner(logs.path(), "pbt", &["pbt", "--preset", "smoke", "--population", "3", "--run-dir", &dir], hub, "s1");
    let mut w = worker(logs.path(), "w-pbt", hub, "s1", 3);
    finish(&mut w, secs(600));
    finish(&mut pbt, secs(60));

    let report = read_json(&run_dir.join("pbt.json"));
    let members = report["members"].as_array().unwrap();
    assert_eq!(members.len(), 3);
    for m in members {
        assert_eq!(m["returns"].as_array().unwrap().len(), 2, "a return per epoch: {m}");
    }
    assert_eq!(report["best_curve"].as_array().unwrap().len(), 2);
    let exploit = report["events"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["action"].get("Exploit").is_some())
        .unwrap_or_else(|| panic!("no exploit in {report}"))
        .clone();
    let from = exploit["action"]["Exploit"]["from"].as_u64().unwrap();
    let epoch = exploit["epoch"].as_u64().unwrap();
    assert_eq!(epoch, 0, "the only exchange of a two-epoch run follows epoch 0");

    // The copied member's snapshot is on the learner's disk, whole.
    let snapshot = std::fs::read(run_dir.join(format!("snapshots/member-{from}-epoch-0.bin"))).unwrap();
    let stored_crc = crc32fast::hash(&snapshot);

    // The receiving member continued from exactly that state: its own snapshot, taken right
    // after the restore, has the same bytes (weights, optimisers, buffers, counters, rng).
    let log = plain(&w.log_text());
    let line = log.lines().find(|l| l.contains("copied a better member")).unwrap_or_else(|| panic!("no copy:\n{log}"));
    assert_eq!(log_field(line, "from"), Some(from.to_string().as_str()), "{line}");
    assert_eq!(log_field(line, "state_crc32"), Some(stored_crc.to_string().as_str()), "{line}");
    assert_eq!(log_field(line, "identical"), Some("true"), "{line}");
    // The source's buffer: exploration's whole paths (at least 200 transitions) and the paths
    // that ended during one 200-step epoch.
    let real: usize = log_field(line, "real").and_then(|r| r.parse().ok()).unwrap_or_else(|| panic!("{line}"));
    assert!((200..=400 + 1000).contains(&real), "{line}");

    // Every member handed in its whole run, and the population state persisted.
    let mut episodes: Vec<u64> = persisted(&run_dir).iter().filter(|t| t.complete).map(|t| t.episode).collect();
    episodes.sort();
    assert_eq!(episodes, vec![0, 1, 2]);
    assert!(run_dir.join("pbt-state.json").is_file());
}

#[test]
fn a_controller_trained_on_one_env_drives_mbpo_on_another() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("transfer");
    let (logs, hub) = (&rig.logs, &rig.hub);

    // A controller trained (one short stage) on InvertedPendulum...
    let src = train_one_stage(&rig, &logs.path().join("source"), "s2");
    assert!(Path::new(&src).join("checkpoints/best.ot").is_file());

    // ...evaluated on Pendulum, with a Pendulum baseline.
    let target = logs.path().join("target");
    std::fs::create_dir_all(&target).unwrap();
    let baseline = target.join("pendulum-baseline.json");
    std::fs::write(&baseline, r#"{"preset": "smoke", "env": "Pendulum-v1", "curve": [-1200.0, -1100.0], "runs": []}"#)
        .unwrap();
    let (tgt, base) = (target.join("eval").to_string_lossy().into_owned(), baseline.to_string_lossy().into_owned());
    let controller = format!("{src}/best");
    let eval_args = [
        "eval",
        "--preset",
        "smoke",
        "--set",
        "env.name=Pendulum-v1",
        "--set",
        "mbpo.eval_epochs=2",
        "--controller",
        &controller,
        "--seeds",
        "0",
        "--baseline",
        &base,
        "--run-dir",
        &tgt,
    ];
    let mut eval = learner(logs.path(), "eval", &eval_args, hub, "s3");
    let mut w = worker(logs.path(), "w-eval", hub, "s3", 1);
    finish(&mut w, secs(300));
    finish(&mut eval, secs(60));
    let report = read_json(&target.join("eval/eval.json"));
    assert_eq!(report["env"], "Pendulum-v1");
    let runs = report["controller_runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0]["returns"].as_array().unwrap().len(), 2);
    assert_eq!(report["fixed_runs"].as_array().unwrap().len(), 1);
    let controlled: Vec<Trajectory> =
        persisted(&target.join("eval")).into_iter().filter(|t| t.mode == autombpo_proto::RunMode::Eval).collect();
    assert!(controlled.iter().any(|t| t.steps.iter().any(|s| s.answered)), "the transferred controller answered");
}

/// Each evaluation run's returns and schedule, by seed.
type EvalRuns = std::collections::BTreeMap<u64, serde_json::Value>;

/// `eval --controller-only` of the smoke run `src`'s best controller as run `run`, on a worker
/// of `slots` slots (one libtorch thread each); `extra` goes to the learner. Returns the report
/// and its runs.
fn evaluate(rig: &Rig, src: &str, run: &str, slots: u32, extra: &[&str]) -> (serde_json::Value, EvalRuns) {
    let logs = rig.logs.path();
    let (controller, baseline) = (format!("{src}/checkpoints/best.ot"), format!("{src}/baseline.json"));
    let dir = logs.join(run).to_string_lossy().into_owned();
    let mut eval_args = vec!["eval", "--preset", "smoke", "--controller", &controller, "--controller-only"];
    eval_args.extend(["--baseline", &baseline, "--run-dir", &dir]);
    eval_args.extend(extra);
    let mut eval = learner(logs, &format!("eval-{run}"), &eval_args, &rig.hub, run);
    let mut w = worker(logs, &format!("w-{run}"), &rig.hub, run, slots);
    finish(&mut w, secs(300));
    finish(&mut eval, secs(60));
    let report = read_json(&logs.join(run).join("eval.json"));
    let runs = report["controller_runs"].as_array().unwrap_or_else(|| panic!("no controller runs: {report}"));
    let runs = runs.iter().map(|r| (r["seed"].as_u64().unwrap(), serde_json::json!([r["returns"], r["schedule"]])));
    let runs = runs.collect();
    (report, runs)
}

#[test]
fn an_evaluation_gives_the_same_bits_on_two_slots_as_on_one_in_another_order() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("bits");
    let src = train_one_stage(&rig, &rig.logs.path().join("source"), "b1");
    // The study's evaluation: the controller samples, each run from its own generator, and each
    // slot computes on one libtorch thread (the test workers' threads = slots).
    let (_, side_by_side) = evaluate(&rig, &src, "b2", 2, &["--seeds", "0,1"]);
    let (_, one_by_one) = evaluate(&rig, &src, "b3", 1, &["--seeds", "1,0"]);
    assert_eq!(side_by_side.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
    for (seed, run) in &side_by_side {
        assert!(run[0].as_array().is_some_and(|r| r.len() >= 2), "returns of several epochs, seed {seed}: {run}");
    }
    assert_eq!(side_by_side, one_by_one, "the same seeds on one slot, in the other order");
}

/// `eval --act argmax` (study protocol 2's ablation) takes each head's most probable action:
/// under two learner seeds, whose draws differ, its runs are the same bits, while sampling's
/// schedules differ with the seed.
#[test]
fn argmax_acting_gives_the_same_runs_whatever_the_learner_seed_and_sampling_does_not() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("argmax");
    let src = train_one_stage(&rig, &rig.logs.path().join("source"), "a1");
    let act = |run: &str, act: &str, seed: &str| {
        let extra = ["--set", "mbpo.eval_epochs=2", "--seeds", "3", "--act", act, "--seed", seed];
        let (report, runs) = evaluate(&rig, &src, run, 1, &extra);
        assert_eq!(report["acting"], act, "eval.json says how the controller acted");
        runs
    };
    let (argmax_1, argmax_2) = (act("a2", "argmax", "1"), act("a3", "argmax", "2"));
    assert_eq!(argmax_1, argmax_2, "argmax draws nothing: the learner seed changes no bit");
    let (sample_1, sample_2) = (act("a4", "sample", "1"), act("a5", "sample", "2"));
    assert_ne!(sample_1[&3][1], sample_2[&3][1], "sampling's draws follow the learner seed");
}

#[test]
fn an_ablation_schedules_one_knob_on_a_reduced_state() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("ablation");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();
    // AutoMBPO-SA without N_real and the model loss, scheduling G alone, starting from G = 3.
    let train_args = [
        "train",
        "--preset",
        "smoke",
        "--run-dir",
        &dir,
        "--set",
        "learner.total_episodes=1",
        "--set",
        "learner.episodes_per_stage=1",
        "--set",
        r#"hyper.controllers=[["policy"]]"#,
        "--set",
        "hyper.feature_progress=false",
        "--set",
        "hyper.feature_model_loss=false",
        "--set",
        "hyper.initial_policy_updates=3",
    ];
    let mut train = learner(logs.path(), "train", &train_args, hub, "s4");
    let mut w = worker(logs.path(), "w-ablation", hub, "s4", 1);
    finish(&mut w, secs(300));
    finish(&mut train, secs(60));

    let log = plain(&train.log_text());
    let line = log.lines().find(|l| l.contains("hyper-controller built")).unwrap_or_else(|| panic!("{log}"));
    // progress and model loss ablated: value loss, policy shift, return, and G/20
    assert_eq!(log_field(line, "state_dims"), Some("[4]"), "{line}");
    assert_eq!(log_field(line, "heads"), Some("[[3]]"), "{line}");
    let t = persisted(&run_dir).into_iter().find(|t| t.complete).expect("a complete episode");
    assert!(!t.steps.is_empty());
    for step in &t.steps {
        assert_eq!(step.states.len(), 1, "one controller");
        assert_eq!(step.states[0].len(), 4, "the reduced hyper-state");
        assert_eq!(step.actions[0].heads.len(), 1, "one head: G");
        // β, which no controller schedules here, stays at the preset's initial value.
        assert_eq!(step.knobs.real_ratio, 0.5);
    }
    // The first action moves G by at most one from its initial 3.
    assert!((2..=4).contains(&t.steps[0].knobs.policy_updates), "{:?}", t.steps[0]);
}

#[test]
fn a_long_plain_mbpo_run_resumes_from_its_snapshot_after_its_worker_dies() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("checkpoint");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = logs.path().join("run");
    let dir = run_dir.to_string_lossy().into_owned();
    let baseline_args = [
        "baseline",
        "--preset",
        "smoke",
        "--runs",
        "1",
        "--run-dir",
        &dir,
        "--set",
        "mbpo.n_epochs=4",
        "--set",
        "mbpo.checkpoint_every=1",
    ];
    let mut base = learner(logs.path(), "baseline", &baseline_args, hub, "s5");
    let mut first = worker(logs.path(), "w-first", hub, "s5", 1);
    let snapshots = run_dir.join("baseline/snapshots");
    let stored = |epoch: u32| snapshots.join(format!("member-0-epoch-{epoch}.bin")).is_file();
    wait_until(secs(300), "the second epoch's snapshot", || stored(1));
    first.kill();
    let mut second = worker(logs.path(), "w-second", hub, "s5", 1);
    finish(&mut second, secs(300));
    finish(&mut base, secs(60));

    let log = plain(&second.log_text());
    let line = log.lines().find(|l| l.contains("resumed from the run's snapshot")).unwrap_or_else(|| panic!("{log}"));
    let epoch: u32 = log_field(line, "epoch").unwrap().parse().unwrap();
    assert!((2..4).contains(&epoch), "resumed at epoch {epoch}: {line}");
    let baseline = read_json(&run_dir.join("baseline.json"));
    assert_eq!(baseline["curve"].as_array().unwrap().len(), 4, "the whole curve, epochs before the crash included");
    let counted: Vec<Trajectory> = persisted(&run_dir.join("baseline")).into_iter().filter(|t| t.complete).collect();
    assert_eq!(counted.len(), 1);
    assert_eq!(counted[0].epoch_returns.len(), 4);
    assert!(!stored(3) && std::fs::read_dir(&snapshots).unwrap().next().is_none(), "a finished run's snapshots go");
}

#[test]
fn ror_learns_the_schedule_on_the_same_hyper_mdp_and_resumes_with_its_replay() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let rig = rig("ror");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();
    let ror = [
        "--set",
        r#"learner.algorithm="ror""#,
        "--set",
        "learner.total_episodes=2",
        "--set",
        "learner.episodes_per_stage=1",
    ];
    let mut first_args = vec!["train", "--preset", "smoke", "--run-dir", &dir];
    first_args.extend(ror);
    let mut first = learner(logs.path(), "ror1", &first_args, hub, "s6");
    let mut w = worker(logs.path(), "w-ror", hub, "s6", 1);
    let stages = || std::fs::read_to_string(run_dir.join("stages.jsonl")).unwrap_or_default().lines().count();
    // The commit point of a stage is state.json (its stages.jsonl line comes just before): a
    // kill after it resumes with stage 0's episode in the replay memory.
    let stage = || read_json_if(&run_dir.join("state.json")).and_then(|s| s["stage"].as_u64());
    // With the only worker held, stage 1 cannot commit while its episode is not handed in: the
    // kill lands between the two commits.
    freeze_when(secs(300), "RoR's first stage committed", &[&w], || stage().is_some_and(|s| s >= 1));
    assert!(
        stage() == Some(1) && !handed_in(&w.log_text(), 1),
        "the learner is killed after stage 0's commit, before stage 1's"
    );
    first.kill();
    w.thaw();
    let mut second = learner(logs.path(), "ror2", &["train", "--resume", &dir], hub, "s6");
    finish(&mut w, secs(300));
    finish(&mut second, secs(60));

    let log = plain(&second.log_text());
    let line = log.lines().find(|l| l.contains("RoR replay memory refilled")).unwrap_or_else(|| panic!("{log}"));
    assert_eq!(log_field(line, "episodes"), Some("1"), "{line}");
    assert_eq!(stages(), 2);
    let state = read_json(&run_dir.join("state.json"));
    assert_eq!((state["finished"].as_bool(), state["policy_version"].as_u64()), (Some(true), Some(2)));
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains(r#"algorithm = "ror""#), "the resumed run is still RoR:\n{config}");
    // Its report names the method.
    let mut report = Proc::spawn("report", &bin("autombpo-report"), &args(&["run", &dir]), logs.path());
    finish(&mut report, secs(60));
    let summary = std::fs::read_to_string(run_dir.join("report/summary.md")).unwrap();
    assert!(summary.contains("| RoR (last stage) |"), "{summary}");
    // The first episode ran before the restart: the value learner answered every hyper-step.
    let first_episode = persisted(&run_dir).into_iter().find(|t| t.complete && t.episode == 0).unwrap();
    assert!(first_episode.steps.iter().all(|s| s.answered));
}

/// Protocols 1 and 2 name their config by the SHA-256 of `config --preset study-pendulum`; a
/// new config field must leave that text as it was (at its default) or the protocols' runs no
/// longer resolve to their config.
#[test]
fn the_study_preset_resolves_to_the_config_its_protocols_name() {
    let out = std::process::Command::new(bin("autombpo-learner"))
        .args(["config", "--preset", "study-pendulum"])
        .output()
        .expect("autombpo-learner config runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut sum = std::process::Command::new("sha256sum")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("sha256sum runs");
    use std::io::Write;
    sum.stdin.take().expect("stdin").write_all(&out.stdout).unwrap();
    let digest = String::from_utf8(sum.wait_with_output().unwrap().stdout).unwrap();
    for protocol in ["protocol-1", "protocol-2"] {
        let named = std::fs::read_to_string(root().join("docs/study").join(protocol).join("config.sha256")).unwrap();
        assert_eq!(digest.split_whitespace().next(), named.split_whitespace().next(), "{protocol}'s config hash");
    }
}
