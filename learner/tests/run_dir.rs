//! A run dir that already holds a run is never silently started over: train, baseline and pbt
//! refuse it without --resume or --force, and resuming a finished run does nothing.

use std::path::Path;
use std::time::Duration;

use autombpo_learner::coordinator::Plan;
use autombpo_learner::store::{Baseline, RunDir, RunState};
use autombpo_learner::{run, Error, LearnerSettings};
use autombpo_proto::connect::{ZenohArgs, ZenohMode};
use autombpo_proto::{codec, RunConfig};
use tokio_util::sync::CancellationToken;

fn settings(dir: &Path, plan: Plan) -> LearnerSettings {
    LearnerSettings {
        run: "refuse".into(),
        id: "learner".into(),
        run_dir: dir.to_path_buf(),
        config: RunConfig::preset("smoke").unwrap(),
        plan,
        // Nothing listens: the refusal comes before any session is opened.
        zenoh: ZenohArgs::loopback(ZenohMode::Client, &["tcp/127.0.0.1:9".into()], &[]),
        baseline: None,
        controller: None,
        pretrained: None,
        resume: false,
        force: false,
        seed: 0,
        max_payload: codec::DEFAULT_MAX_PAYLOAD,
        linger: Duration::from_secs(0),
        threads: 1,
        record: false,
        next_phase: false,
        drain_file: None,
    }
}

/// A finished run: its state, stages and baseline on disk.
fn finished_run(dir: &Path) -> RunDir {
    let run = RunDir::open(dir).unwrap();
    let config = RunConfig::preset("smoke").unwrap();
    run.write_baseline(&Baseline {
        preset: "smoke".into(),
        env: config.env.name.clone(),
        curve: vec![0.0; config.mbpo.n_epochs as usize],
        runs: vec![],
        seeds: vec![],
    })
    .unwrap();
    run.write_state(&RunState { run: "refuse".into(), stage: 4, finished: true, ..RunState::default() }).unwrap();
    run
}

#[tokio::test]
async fn a_run_dir_holding_a_run_is_refused_and_a_finished_run_is_not_restarted() {
    let root = std::env::temp_dir().join(format!("autombpo-refuse-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let dir = root.join("run");
    let stored = finished_run(&dir);
    let before = std::fs::read(dir.join("state.json")).unwrap();
    for plan in [Plan::Train, Plan::Baseline { runs: 1 }, Plan::Pbt { initial: vec![] }] {
        let name = format!("{plan:?}");
        let refused = run(settings(&dir, plan), CancellationToken::new()).await;
        match refused {
            Err(e @ Error::RunExists { .. }) => {
                let message = e.to_string();
                assert!(message.contains("--resume") && message.contains("--force"), "{message}");
            }
            other => panic!("{name}: {other:?}"),
        }
    }
    let mut resumed = settings(&dir, Plan::Train);
    resumed.resume = true;
    tokio::time::timeout(Duration::from_secs(30), run(resumed, CancellationToken::new()))
        .await
        .expect("a finished run resumed returns at once")
        .unwrap();
    assert_eq!(std::fs::read(dir.join("state.json")).unwrap(), before, "state.json untouched");
    assert_eq!(stored.read_state().unwrap().map(|s| s.stage), Some(4));
    std::fs::remove_dir_all(root).unwrap();
}
