//! Nothing silently lost: a run dir that holds a run is refused byte for byte, and a trajectory
//! with a value no sane worker sends is refused with a typed error before it is stored or
//! trained on, while the run goes on around it.
//!
//! Checked by hand once: with the `RunExists` check removed from `learner::server::run` the
//! first test fails (the learner goes on and rewrites the run dir); with the `check_trajectory` call removed from
//! `handle_submit` the second fails on the reply (the forged trajectory is accepted).

use std::collections::BTreeMap;
use std::path::Path;

use autombpo_proto::codec;
use autombpo_proto::connect::ZenohMode;
use autombpo_proto::keys::RunKeys;
use autombpo_proto::*;
use autombpo_tests::*;
use zenoh::Wait;

/// Every file under `dir` with its contents.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).expect("dir") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.insert(path.display().to_string(), std::fs::read(&path).expect("file"));
            }
        }
    }
    out
}

#[test]
fn a_run_dir_holding_a_run_is_refused_and_left_byte_identical() {
    let logs = TempDir::new("refuse-dir");
    let dir = smoke_run_dir(&logs.path().join("run"));
    let state = r#"{"run": "r", "seed": 0, "stage": 2, "best_return": 30.0, "best_stage": 0, "policy_version": 2, "finished": true}"#;
    std::fs::write(dir.join("state.json"), state).unwrap();
    std::fs::write(dir.join("stages.jsonl"), "{}\n").unwrap();
    std::fs::write(dir.join("config.toml"), RunConfig::preset("smoke").unwrap().to_toml()).unwrap();
    std::fs::create_dir_all(dir.join("baseline")).unwrap();
    std::fs::write(dir.join("baseline").join("state.json"), state).unwrap();
    let before = files(&dir);
    let d = dir.to_string_lossy().into_owned();
    // Nothing listens on the port: each command must stop before it needs the network.
    let nowhere = endpoint(candidate_port());
    let common = ["--run", "r", "--connect", &nowhere, "--zenoh-mode", "client"];
    for command in
        [&["train", "--preset", "smoke"][..], &["baseline", "--preset", "smoke"], &["pbt", "--preset", "smoke"]]
    {
        let mut a = args(command);
        a.extend(args(&["--run-dir", &d]));
        a.extend(args(&common));
        let mut learner = Proc::spawn(command[0], &bin("autombpo-learner"), &a, logs.path());
        let status = learner.wait(secs(60)).expect("the learner exits at once");
        let log = learner.log_text();
        assert!(!status.success(), "{}: accepted a used run dir:\n{log}", command[0]);
        assert!(log.contains("--resume") && log.contains(&d), "{}: {log}", command[0]);
    }
    // Resuming the finished run does nothing.
    let mut a = args(&["train", "--resume", &d]);
    a.extend(args(&common));
    let mut resumed = Proc::spawn("resume", &bin("autombpo-learner"), &a, logs.path());
    finish(&mut resumed, secs(60));
    assert!(resumed.log_text().contains("finished"), "{}", resumed.log_text());
    let after = files(&dir);
    assert_eq!(before.keys().collect::<Vec<_>>(), after.keys().collect::<Vec<_>>(), "files added or removed");
    for (path, bytes) in &before {
        assert!(after[path] == *bytes, "{path} changed");
    }
}

fn query<T: Message>(session: &zenoh::Session, key: &str, frame: Vec<u8>) -> Result<T, ErrorReply> {
    let replies = session.get(key).payload(frame).timeout(secs(10)).wait().expect("query");
    let reply = replies.recv().expect("a reply");
    let bytes = reply.result().expect("an ok reply").payload().to_bytes().into_owned();
    codec::decode_reply::<T>(&bytes).expect("a frame")
}

#[test]
fn a_trajectory_with_a_nan_reward_is_refused_and_the_run_trains_without_it() {
    let rig = Rig::new("refuse-nan", "env-nan");
    let (logs, hub) = (&rig.logs, &rig.hub);
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let mut learner = smoke_learner(logs.path(), &run_dir, hub, "nan");
    let forger = session(ZenohMode::Client, std::slice::from_ref(hub), &[]);
    let keys = RunKeys::new("nan").unwrap();
    let mut assignment = None;
    wait_until(secs(60), "an assignment", || {
        let request = codec::encode(&AssignRequest { worker: "forger".into(), slot: 0 });
        let replies = forger.get(keys.assign()).payload(request).timeout(secs(2)).wait().unwrap();
        let Ok(reply) = replies.recv() else { return false };
        let Ok(sample) = reply.result() else { return false };
        if let Ok(Ok(AssignReply::Assigned(a))) = codec::decode_reply::<AssignReply>(&sample.payload().to_bytes()) {
            assignment = Some(*a);
        }
        assignment.is_some()
    });
    let a = assignment.unwrap();
    let config = RunConfig::preset("smoke").unwrap();
    let controllers = &config.hyper.controllers;
    let step = HyperStep {
        epoch: 0,
        env_steps: 0,
        states: (0..controllers.len()).map(|c| F32s(vec![0.5; config.hyper.state_dim(c)])).collect(),
        actions: controllers
            .iter()
            .map(|k| ControllerAction { heads: vec![1; k.len()], logps: vec![-1.0; k.len()] })
            .collect(),
        answered: true,
        policy_version: 0,
        reward: f32::NAN,
        knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 1.0), (Knob::Rollout, 1.0)]),
        model_trained: true,
    };
    let forged = Trajectory {
        run: "nan".into(),
        episode: a.episode,
        attempt: a.attempt,
        worker: "forger".into(),
        mode: a.mode,
        env: config.env.name.clone(),
        seed: a.seed,
        complete: true,
        steps: vec![step],
        epoch_returns: F32s(vec![20.0; a.n_epochs as usize]),
        env_failovers: 0,
        model_errors: F32s::default(),
    };
    let refused = query::<SubmitAck>(&forger, &keys.submit(), codec::encode(&SubmitRequest { trajectory: forged }));
    let e = refused.expect_err("a NaN reward is refused");
    assert_eq!(e.code, ErrorCode::InvalidArgument, "{e}");
    assert!(e.message.contains("reward"), "{e}");

    // The refused episode runs again on a real worker, and the stage trains on real episodes only.
    let mut worker = worker(logs.path(), "w", hub, "nan", 1);
    finish(&mut learner, secs(600));
    finish(&mut worker, secs(60));
    let stored = trajectories(&run_dir);
    assert!(stored.iter().all(|(_, t)| t.worker != "forger"), "the forged trajectory was stored");
    let stages = std::fs::read_to_string(run_dir.join("stages.jsonl")).unwrap();
    let stage: serde_json::Value = serde_json::from_str(stages.lines().next().unwrap()).unwrap();
    assert_eq!(stage["episodes"], serde_json::json!([0, 1]), "{stages}");
    assert!(stage["ppo_loss"].as_f64().is_some_and(f64::is_finite), "{stages}");
    assert!(learner.log_text().contains("refused"), "{}", learner.log_text());
}
