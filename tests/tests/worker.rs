//! The real worker binary against real env servers on loopback, with a small
//! learner stand-in in the test answering assign / act / submit.

use std::sync::{Arc, Mutex};

use autombpo_proto::codec::{self, decode};
use autombpo_proto::connect::ZenohMode;
use autombpo_proto::keys::RunKeys;
use autombpo_proto::*;
use autombpo_tests::*;
use zenoh::query::{Query, Queryable};
use zenoh::Wait;

const BASELINE: [f32; 2] = [10.0, 20.0];

/// The smoke preset with every knob scheduled, by the three controllers of the authors' staged
/// scheme (`main.py`), so that one run exercises every head.
fn staged_smoke() -> RunConfig {
    let mut config = RunConfig::preset("smoke").unwrap();
    config.hyper.controllers = vec![vec![Knob::Model, Knob::Ratio], vec![Knob::Policy], vec![Knob::Rollout]];
    config
}

#[derive(Default)]
struct State {
    /// The hyper-episode's length in epochs; the smoke preset's when 0.
    n_epochs: u32,
    /// From this hyper-step on the stand-in answers nothing, as a learner that has gone would;
    /// `away` says it has.
    leaves_at: Option<u32>,
    away: bool,
    handed_out: bool,
    acts: u32,
    submissions: Vec<Trajectory>,
    /// What the stand-in's callbacks found wrong: a panic there would be lost on a Zenoh
    /// thread, so each check lands here and the test thread asserts the list is empty.
    violations: Vec<String>,
}

/// The stand-in's state once the worker is done, failing the test on any violation its
/// callbacks recorded. Checked by hand once: expecting one state feature more than the worker
/// sends makes `worker_runs_a_hyper_episode_and_applies_the_actions` fail here.
fn settled(state: &Arc<Mutex<State>>) -> std::sync::MutexGuard<'_, State> {
    let st = state.lock().unwrap();
    assert!(st.violations.is_empty(), "the learner stand-in saw: {:?}", st.violations);
    st
}

/// A learner stand-in on its own session, so it can go away and come back.
struct StandIn {
    session: zenoh::Session,
    _queryables: Vec<Queryable<()>>,
}

fn reply(query: &Query, frame: Vec<u8>) {
    query.reply(query.key_expr().clone(), frame).wait().expect("reply");
}

fn assignment(run: &str, n_epochs: u32) -> Assignment {
    let config = staged_smoke();
    Assignment {
        run: run.into(),
        episode: 0,
        attempt: 77,
        mode: RunMode::Train,
        seed: 5,
        epsilon: 0.0,
        n_epochs: if n_epochs == 0 { config.mbpo.n_epochs } else { n_epochs },
        config,
        baseline: F32s(BASELINE.to_vec()),
    }
}

/// Scripted hyper-actions: the model is trained at odd hyper-steps, every other knob goes up.
fn scripted_action(config: &RunConfig, hyper_step: u32) -> Vec<ControllerAction> {
    config
        .hyper
        .controllers
        .iter()
        .map(|knobs| ControllerAction {
            heads: knobs.iter().map(|k| if *k == Knob::Model { hyper_step % 2 } else { 2 }).collect(),
            logps: vec![-1.0; knobs.len()],
        })
        .collect()
}

impl StandIn {
    fn start(hub: &str, run: &str, state: Arc<Mutex<State>>) -> Self {
        let session = session(ZenohMode::Client, &[hub.to_string()], &[]);
        let keys = RunKeys::new(run).unwrap();
        let (s1, s2, s3) = (state.clone(), state.clone(), state);
        let run1 = run.to_string();
        let assign = session
            .declare_queryable(keys.assign())
            .callback(move |query| {
                let mut st = s1.lock().unwrap();
                let answer = if st.handed_out {
                    AssignReply::Finished
                } else {
                    st.handed_out = true;
                    AssignReply::Assigned(Box::new(assignment(&run1, st.n_epochs)))
                };
                reply(&query, codec::encode(&answer));
            })
            .wait()
            .unwrap();
        let config = staged_smoke();
        let act = session
            .declare_queryable(keys.act())
            .callback(move |query| {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let mut st = s2.lock().unwrap();
                let request: ActRequest = match decode(&bytes) {
                    Ok(r) => r,
                    Err(e) => return st.violations.push(format!("an act request that does not decode: {e}")),
                };
                st.away |= st.leaves_at.is_some_and(|h| request.hyper_step >= h);
                if st.away {
                    // Dropped unanswered: the worker's query ends with no reply.
                    return;
                }
                let dims: Vec<usize> = request.states.iter().map(|s| s.len()).collect();
                let expected: Vec<usize> =
                    (0..config.hyper.controllers.len()).map(|c| config.hyper.state_dim(c)).collect();
                if dims != expected {
                    st.violations
                        .push(format!("hyper-step {}: state sizes {dims:?}, not {expected:?}", request.hyper_step));
                }
                st.acts += 1;
                drop(st);
                let answer = ActReply { actions: scripted_action(&config, request.hyper_step), policy_version: 5 };
                reply(&query, codec::encode(&answer));
            })
            .wait()
            .unwrap();
        let submit = session
            .declare_queryable(keys.submit())
            .callback(move |query| {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let request: SubmitRequest = match decode(&bytes) {
                    Ok(r) => r,
                    Err(e) => {
                        return s3.lock().unwrap().violations.push(format!("a submission that does not decode: {e}"))
                    }
                };
                let t = request.trajectory;
                let ack = SubmitAck { episode: t.episode, attempt: t.attempt, status: SubmitStatus::Accepted };
                let mut st = s3.lock().unwrap();
                if st.away {
                    return;
                }
                st.submissions.push(t);
                drop(st);
                reply(&query, codec::encode(&ack));
            })
            .wait()
            .unwrap();
        Self { session, _queryables: vec![assign, act, submit] }
    }

    fn stop(self) {
        drop(self._queryables);
        self.session.close().wait().unwrap();
    }
}

struct Rig {
    logs: TempDir,
    hub_endpoint: String,
    _hub: zenoh::Session,
    metrics: Arc<Mutex<Vec<MetricsRecord>>>,
    _metrics_sub: zenoh::pubsub::Subscriber<()>,
}

fn rig(tag: &str, run: &str, env_servers: &[&str]) -> (Rig, Vec<Proc>) {
    let logs = TempDir::new(tag);
    let Hub { session: hub, endpoint: hub_endpoint, .. } = router();
    let servers: Vec<Proc> = env_servers.iter().map(|id| spawn_env_server(id, &hub_endpoint, logs.path())).collect();
    for id in env_servers {
        wait_for_env_server(&hub, id, secs(60));
    }
    let metrics = Arc::new(Mutex::new(Vec::new()));
    let sink = metrics.clone();
    let sub = hub
        .declare_subscriber(RunKeys::new(run).unwrap().metrics_all())
        .callback(move |sample| {
            if let Ok(record) = MetricsRecord::from_json(&sample.payload().to_bytes()) {
                sink.lock().unwrap().push(record);
            }
        })
        .wait()
        .unwrap();
    (Rig { logs, hub_endpoint, _hub: hub, metrics, _metrics_sub: sub }, servers)
}

/// A worker whose SAC and model training run on `kernels` (`libtorch` or `own`).
fn spawn_worker(rig: &Rig, run: &str, kernels: &str) -> Proc {
    // Short, so the absent-learner test's waits are short; stretched on a slow machine.
    let (act_ms, env_ms) = (secs(1).as_millis().to_string(), secs(3).as_millis().to_string());
    let args: Vec<String> = [
        "--run",
        run,
        "--id",
        "wtest",
        "--connect",
        &rig.hub_endpoint,
        "--zenoh-mode",
        "client",
        "--act-timeout-ms",
        &act_ms,
        "--env-timeout-ms",
        &env_ms,
        "--threads",
        "1",
        "--kernels",
        kernels,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    Proc::spawn("worker", &bin("autombpo-worker"), &args, rig.logs.path())
}

fn hyper_step_records(rig: &Rig) -> usize {
    rig.metrics.lock().unwrap().iter().filter(|r| r.event == "hyper_step").count()
}

fn expected_steps(config: &RunConfig) -> usize {
    (config.mbpo.n_epochs * config.mbpo.epoch_length / config.hyper.hyper_step) as usize
}

#[test]
fn worker_runs_a_hyper_episode_and_applies_the_actions() {
    let run = "wk1";
    let (rig, _servers) = rig("worker-run", run, &["envA"]);
    let state = Arc::new(Mutex::new(State::default()));
    let standin = StandIn::start(&rig.hub_endpoint, run, state.clone());
    // The worker's own kernels here (the other tests run libtorch's): a whole hyper-episode on them.
    let mut worker = spawn_worker(&rig, run, "own");
    let status = worker.wait(secs(300)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    standin.stop();

    let st = settled(&state);
    assert_eq!(st.submissions.len(), 1, "submitted once");
    let t = &st.submissions[0];
    let config = staged_smoke();
    let per_epoch = (config.mbpo.epoch_length / config.hyper.hyper_step) as usize;
    assert!(t.complete);
    assert_eq!((t.episode, t.attempt, t.mode), (0, 77, RunMode::Train));
    assert_eq!(t.steps.len(), expected_steps(&config), "n_epochs × epoch_length / τ hyper-steps");
    assert_eq!(t.epoch_returns.len(), config.mbpo.n_epochs as usize);
    assert_eq!(st.acts as usize, t.steps.len());

    let hyper = &config.hyper;
    let mut beta = hyper.initial_real_ratio;
    let mut g = hyper.initial_policy_updates;
    let mut k = hyper.initial_rollout_length;
    for (i, step) in t.steps.iter().enumerate() {
        assert!(step.answered && step.policy_version == 5, "step {i}");
        assert_eq!(step.epoch as usize, i / per_epoch);
        beta = (beta * hyper.ratio_factor).min(1.0);
        g = (g + 1).min(hyper.policy_updates_max);
        if i % per_epoch == 0 {
            k = (k + 1).min(hyper.rollout_max);
        }
        assert!((step.knobs.real_ratio - beta).abs() < 1e-6, "β at step {i}: {} vs {beta}", step.knobs.real_ratio);
        assert_eq!((step.knobs.policy_updates, step.knobs.rollout_length), (g, k), "G, k at step {i}");
        let train = i % 2 == 1;
        assert_eq!(step.model_trained, train, "model decision at step {i}");
        let mut reward = if train { -hyper.model_decision_bonus } else { hyper.model_decision_bonus };
        if i % per_epoch == per_epoch - 1 {
            let epoch = step.epoch as usize;
            reward += (t.epoch_returns.0[epoch] - BASELINE[epoch]) / hyper.reward_scale;
        }
        assert!((step.reward - reward).abs() < 1e-5, "reward at step {i}: {} vs {reward}", step.reward);
        // The rollout-only controller acts once per epoch; its other actions are recorded as none.
        assert_eq!(step.actions[2].heads.is_empty(), i % per_epoch != 0);
    }

    let records = rig.metrics.lock().unwrap();
    let applied: Vec<f64> = records
        .iter()
        .filter(|r| r.event == "hyper_step")
        .filter_map(|r| r.values.get("charts/real_ratio").copied())
        .collect();
    let recorded: Vec<f64> = t.steps.iter().map(|s| s.knobs.real_ratio as f64).collect();
    assert_eq!(applied.len(), recorded.len(), "one metrics record per hyper-step");
    for (a, r) in applied.iter().zip(&recorded) {
        assert!((a - r).abs() < 1e-6, "metrics show the applied β");
    }
    let epochs: Vec<&MetricsRecord> = records.iter().filter(|r| r.event == "epoch").collect();
    assert_eq!(epochs.len(), 2);
    assert!(epochs
        .iter()
        .all(|r| r.values.contains_key("charts/eval_return") && r.values.contains_key("perf/eta_seconds")));
}

#[test]
fn worker_survives_an_env_server_killed_mid_run() {
    let run = "wk2";
    let (rig, mut servers) = rig("worker-failover", run, &["envA", "envB"]);
    let state = Arc::new(Mutex::new(State::default()));
    let _standin = StandIn::start(&rig.hub_endpoint, run, state.clone());
    let mut worker = spawn_worker(&rig, run, "libtorch");
    // Kill the server hosting the training env (the evaluation envs sit on the other one), with
    // the worker held by SIGSTOP where its frozen log shows the training env's server and all
    // of its epochs ahead, so it steps that env again once it goes on.
    freeze_when(secs(120), "the first hyper-step", &[&worker], || hyper_step_records(&rig) >= 1);
    let log = plain(&worker.log_text());
    let made = log.lines().find(|l| l.contains("env made")).expect("the training env made");
    let victim = log_field(made, "server").expect("the env's server").trim_matches('"').to_string();
    assert!(!log.contains("epoch done"), "the worker is held with its epochs ahead:\n{log}");
    let client = session(ZenohMode::Client, std::slice::from_ref(&rig.hub_endpoint), &[]);
    let open = |id: &str| -> u32 {
        let replies = client
            .get(keys::env::status(id))
            .payload(codec::encode(&EnvStatusRequest {}))
            .timeout(secs(5))
            .wait()
            .unwrap();
        let sample = replies.recv().unwrap().into_result().unwrap();
        decode::<EnvStatusReply>(&sample.payload().to_bytes()).unwrap().envs_open
    };
    assert_eq!(open(&victim), 1, "{victim} holds the training env alone");
    let index = ["envA", "envB"].iter().position(|id| *id == victim).expect("one of the test's env servers");
    servers[index].kill();
    worker.thaw();
    let status = worker.wait(secs(300)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    let st = settled(&state);
    assert_eq!(st.submissions.len(), 1);
    let t = &st.submissions[0];
    assert!(t.complete, "the run finished on the other server");
    assert!(t.env_failovers >= 1, "the failover is counted");
    assert_eq!(t.steps.len(), expected_steps(&staged_smoke()));
}

#[test]
fn worker_waits_out_an_absent_learner_and_submits_once() {
    let run = "wk3";
    let (rig, _servers) = rig("worker-absent", run, &["envA"]);
    // The stand-in answers hyper-step 0, then goes: every later hyper-step finds no learner.
    let state = Arc::new(Mutex::new(State { leaves_at: Some(1), ..State::default() }));
    let standin = StandIn::start(&rig.hub_endpoint, run, state.clone());
    let mut worker = spawn_worker(&rig, run, "libtorch");
    wait_until(secs(120), "the stand-in gone at hyper-step 1", || state.lock().unwrap().away);
    standin.stop();
    // Stay away until the worker has finished the run and is retrying its submission.
    wait_until(secs(300), "a retried submission", || worker.log_text().contains("submission not acknowledged"));
    state.lock().unwrap().away = false;
    let _back = StandIn::start(&rig.hub_endpoint, run, state.clone());
    let status = worker.wait(secs(120)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    let st = settled(&state);
    assert_eq!(st.submissions.len(), 1, "acknowledged exactly once");
    let t = &st.submissions[0];
    assert!(t.complete);
    assert_eq!(t.steps.len(), expected_steps(&staged_smoke()));
    let answered: Vec<bool> = t.steps.iter().map(|s| s.answered).collect();
    assert!(
        answered[0] && answered[1..].iter().all(|a| !a),
        "hyper-steps without the learner are marked: {answered:?}"
    );
    assert!(t.steps.iter().filter(|s| !s.answered).all(|s| s.actions.iter().all(|a| a.heads.is_empty())));
}

#[test]
fn sigterm_hands_in_an_incomplete_trajectory_and_exits_cleanly() {
    let run = "wk4";
    let (rig, _servers) = rig("worker-sigterm", run, &["envA"]);
    // A hyper-episode far longer than the test waits, so SIGTERM always lands inside it.
    let n_epochs = 1000;
    let state = Arc::new(Mutex::new(State { n_epochs, ..State::default() }));
    let _standin = StandIn::start(&rig.hub_endpoint, run, state.clone());
    let mut worker = spawn_worker(&rig, run, "libtorch");
    wait_until(secs(120), "the first hyper-step", || hyper_step_records(&rig) >= 1);
    let status = worker.terminate(secs(60)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "SIGTERM exits 0:\n{}", worker.log_text());
    let st = settled(&state);
    assert_eq!(st.submissions.len(), 1, "the stopped run is handed in");
    let t = &st.submissions[0];
    assert!(!t.complete, "and flagged incomplete");
    let config = staged_smoke();
    let whole = (n_epochs * config.mbpo.epoch_length / config.hyper.hyper_step) as usize;
    assert!(!t.steps.is_empty() && t.steps.len() < whole);
}
