//! The cluster path across hosts: router + learner, a worker and an env server
//! each in its own network namespace, joined by a bridge, run a short smoke
//! run. Skips (saying so) where namespaces cannot be made.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use autombpo_tests::*;

/// Namespaces and links made by this test, removed on drop.
struct Hosts {
    names: Vec<String>,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip").args(args).status().is_ok_and(|s| s.success())
}

impl Hosts {
    /// A bridge namespace and one namespace per host at 10.77.<subnet>.<i+1>/24.
    fn make(tag: &str, hosts: &[&str], subnet: u8) -> Option<Self> {
        let bridge = format!("{tag}-br");
        let mut made = Hosts { names: vec![] };
        if !ip(&["netns", "add", &bridge]) {
            return None;
        }
        made.names.push(bridge.clone());
        let ok = ip(&["-n", &bridge, "link", "add", "br0", "type", "bridge"])
            && ip(&["-n", &bridge, "link", "set", "br0", "up"]);
        if !ok {
            return None;
        }
        for (i, host) in hosts.iter().enumerate() {
            let ns = format!("{tag}-{host}");
            let (inner, outer) = (format!("v{i}"), format!("b{i}"));
            let addr = format!("10.77.{subnet}.{}/24", i + 1);
            let ok = ip(&["netns", "add", &ns]) && {
                made.names.push(ns.clone());
                ip(&["link", "add", &inner, "netns", &ns, "type", "veth", "peer", "name", &outer, "netns", &bridge])
                    && ip(&["-n", &bridge, "link", "set", &outer, "master", "br0"])
                    && ip(&["-n", &bridge, "link", "set", &outer, "up"])
                    && ip(&["-n", &ns, "addr", "add", &addr, "dev", &inner])
                    && ip(&["-n", &ns, "link", "set", &inner, "up"])
                    && ip(&["-n", &ns, "link", "set", "lo", "up"])
            };
            if !ok {
                return None;
            }
        }
        Some(made)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in self.names.iter().rev() {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

fn in_ns(name: &str, ns: &str, program: &Path, args: &[String], logs: &Path) -> Proc {
    let mut full = vec!["netns".to_string(), "exec".into(), ns.into(), program.display().to_string()];
    full.extend(args.iter().cloned());
    Proc::spawn(name, Path::new("ip"), &full, logs)
}

#[test]
fn a_smoke_run_completes_across_network_namespaces() {
    let tag = format!("am{}", std::process::id() % 100_000);
    let subnet = (std::process::id() % 200) as u8 + 20;
    let Some(_hosts) = Hosts::make(&tag, &["router", "worker", "env"], subnet) else {
        missing_capability("network namespaces cannot be made here (needs root and iproute2)");
        return;
    };
    let router_ip = format!("10.77.{subnet}.1");
    let endpoint = format!("tcp/{router_ip}:7447");
    let logs = TempDir::new("hosts");
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let s = |items: &[&str]| items.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let dir = run_dir.display().to_string();
    let mut learner = in_ns(
        "learner",
        &format!("{tag}-router"),
        &bin("autombpo-learner"),
        &s(&[
            "train",
            "--preset",
            "smoke",
            "--set",
            "learner.total_episodes=2",
            "--run-dir",
            &dir,
            "--run",
            "hosts",
            "--zenoh-mode",
            "router",
            "--listen",
            &format!("tcp/{router_ip}:7447"),
            "--linger-secs",
            "2",
        ]),
        logs.path(),
    );
    wait_until(Duration::from_secs(30), "the learner's state file", || run_dir.join("state.json").exists());
    std::thread::sleep(Duration::from_secs(1));
    let _env = in_ns(
        "env",
        &format!("{tag}-env"),
        &env_server_bin(),
        &s(&["--connect", &endpoint, "--mode", "client", "--id", "envH"]),
        logs.path(),
    );
    let mut worker = in_ns(
        "worker",
        &format!("{tag}-worker"),
        &bin("autombpo-worker"),
        &s(&["--run", "hosts", "--id", "wh", "--connect", &endpoint, "--zenoh-mode", "client", "--slots", "2"]),
        logs.path(),
    );
    let status = worker.wait(Duration::from_secs(400)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    let status = learner.wait(Duration::from_secs(60)).expect("learner exits");
    assert!(status.success(), "learner failed:\n{}", learner.log_text());
    let stages = std::fs::read_to_string(run_dir.join("stages.jsonl")).unwrap();
    assert!(stages.contains("\"episodes\":[0,1]"), "{stages}");
}
