//! `autombpo-monitor --json` watching a live smoke run sees learner and worker records.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use autombpo_tests::*;

#[test]
fn monitor_json_sees_learner_and_worker_records() {
    let logs = TempDir::new("monitor");
    let port = free_port();
    let _hub = router(port);
    let hub = endpoint(port);
    let _env = spawn_env_server("envM", &hub, logs.path());
    let run_dir = smoke_run_dir(&logs.path().join("run"));

    let mut monitor = Command::new(bin("autombpo-monitor"))
        .args(["--json", "--run", "mon", "--connect", &hub, "--zenoh-mode", "client"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lines = Arc::new(Mutex::new(Vec::<String>::new()));
    let sink = lines.clone();
    let stdout = monitor.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });

    let dir = run_dir.to_string_lossy().into_owned();
    let learner_args = ["train", "--preset", "smoke", "--set", "learner.total_episodes=2", "--run-dir", &dir];
    let mut args: Vec<String> = learner_args.iter().map(|s| s.to_string()).collect();
    args.extend(["--run", "mon", "--connect", &hub, "--zenoh-mode", "client", "--linger-secs", "1"].map(String::from));
    let mut learner = Proc::spawn("learner", &bin("autombpo-learner"), &args, logs.path());
    let worker_args = ["--run", "mon", "--id", "wmon", "--connect", &hub, "--zenoh-mode", "client", "--threads", "1"];
    let _worker = Proc::spawn("worker", &bin("autombpo-worker"), &worker_args.map(String::from), logs.path());

    let seen = |role: &str, event: &str| {
        lines.lock().unwrap().iter().any(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .is_ok_and(|v| v["role"] == role && v["event"] == event && v["run"] == "mon")
        })
    };
    wait_until(Duration::from_secs(300), "learner and worker records", || {
        seen("learner", "status") && seen("worker", "hyper_step") && seen("worker", "epoch")
    });
    let alive_seen = lines.lock().unwrap().iter().any(|l| l.contains("\"alive\"") && l.contains("alive/worker/wmon"));
    assert!(alive_seen, "liveliness events are printed too");
    learner.wait(Duration::from_secs(300));
    let _ = monitor.kill();
    let _ = monitor.wait();
}
