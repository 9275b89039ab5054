//! The deploy router config (TLS, user/password, access control) on loopback:
//! a session without credentials cannot reach the learner's or env servers'
//! queryables, one with them can, and a worker's credentials cannot serve
//! learner keys (each refusal beside the same query answered with the right credentials); the
//! monitor role reads metrics and reaches no queryable, and can neither put a record nor
//! declare a liveliness token.

use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

use autombpo_proto::keys::{env as env_keys, Role, RunKeys};
use autombpo_tests::*;
use zenoh::Wait;

struct Cluster {
    dir: TempDir,
    port: u16,
    creds: HashMap<String, String>,
    _router: zenoh::Session,
}

fn cluster() -> Cluster {
    let dir = TempDir::new("security");
    let status = Command::new(root().join("deploy/zenohd/make-test-certs.sh")).arg(dir.path()).status().unwrap();
    assert!(status.success(), "make-test-certs.sh failed");
    let creds = std::fs::read_to_string(dir.path().join("credentials.txt"))
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once(':').map(|(u, p)| (u.to_string(), p.to_string())))
        .collect();
    let port = free_port();
    let text = std::fs::read_to_string(root().join("deploy/zenohd/router.json5"))
        .unwrap()
        .replace("/etc/autombpo/", &format!("{}/", dir.path().display()))
        .replace("quic/0.0.0.0:7447", &format!("quic/127.0.0.1:{port}"));
    let config = zenoh::Config::from_json5(&text).expect("router.json5 parses");
    let router = zenoh::open(config).wait().expect("the deploy router starts");
    Cluster { dir, port, creds, _router: router }
}

impl Cluster {
    /// A client session; `user` None means no credentials at all.
    fn client(&self, user: Option<&str>) -> zenoh::Result<zenoh::Session> {
        self.client_with(user.map(|u| (u, self.creds[u].as_str())))
    }

    fn client_with(&self, login: Option<(&str, &str)>) -> zenoh::Result<zenoh::Session> {
        let mut config = zenoh::Config::default();
        config.insert_json5("mode", "\"client\"").unwrap();
        config.insert_json5("connect/endpoints", &format!("[\"quic/127.0.0.1:{}\"]", self.port)).unwrap();
        config.insert_json5("scouting/multicast/enabled", "false").unwrap();
        let ca = self.dir.path().join("tls/ca.crt");
        config.insert_json5("transport/link/tls/root_ca_certificate", &format!("\"{}\"", ca.display())).unwrap();
        if let Some((user, password)) = login {
            config.insert_json5("transport/auth/usrpwd/user", &format!("\"{user}\"")).unwrap();
            config.insert_json5("transport/auth/usrpwd/password", &format!("\"{password}\"")).unwrap();
        }
        zenoh::open(config).wait()
    }
}

/// Whether a query on `key` from `session` gets the queryable's answer.
fn answered(session: &zenoh::Session, key: &str) -> bool {
    let Ok(replies) = session.get(key).payload(vec![1u8, 0, 0, 0]).timeout(Duration::from_secs(3)).wait() else {
        return false;
    };
    matches!(replies.recv(), Ok(reply) if reply.result().is_ok_and(|s| s.payload().to_bytes().as_ref() == b"pong"))
}

/// A subscriber on `key` whose payloads arrive on the returned channel.
fn payloads(
    session: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, std::sync::mpsc::Receiver<Vec<u8>>) {
    let (tx, rx) = std::sync::mpsc::channel();
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let _ = tx.send(sample.payload().to_bytes().into_owned());
        })
        .wait()
        .expect("declare subscriber");
    (subscriber, rx)
}

fn serve(session: &zenoh::Session, key: &str) -> zenoh::query::Queryable<()> {
    session
        .declare_queryable(key)
        .callback(|query| {
            let _ = query.reply(query.key_expr().clone(), b"pong".to_vec()).wait();
        })
        .wait()
        .expect("declare queryable")
}

#[test]
fn credentials_gate_every_queryable_and_roles_are_kept_apart() {
    let c = cluster();
    let keys = RunKeys::new("sec").unwrap();
    let learner = c.client(Some("learner")).expect("the learner's credentials are accepted");
    let env = c.client(Some("envserver")).expect("the env server's credentials are accepted");
    let worker = c.client(Some("worker")).expect("a worker's credentials are accepted");
    let _act = serve(&learner, &keys.act());
    let _step = serve(&env, &env_keys::step("e1"));
    std::thread::sleep(Duration::from_millis(500));

    assert!(answered(&worker, &keys.act()), "a worker with credentials reaches the learner");
    assert!(answered(&worker, &env_keys::step("e1")), "a worker with credentials reaches env servers");

    match c.client(None) {
        Err(_) => {}
        Ok(anonymous) => {
            assert!(!answered(&anonymous, &keys.act()), "no credentials: the learner is out of reach");
            assert!(!answered(&anonymous, &env_keys::step("e1")), "no credentials: env servers are out of reach");
        }
    }
    match c.client_with(Some(("worker", "not-the-password"))) {
        Err(_) => {}
        Ok(s) => assert!(!answered(&s, &keys.act()), "a wrong password is refused"),
    }

    // A worker's credentials cannot serve learner keys: its queryable is never reached.
    let rogue_keys = RunKeys::new("rogue").unwrap();
    let _rogue = serve(&worker, &rogue_keys.act());
    std::thread::sleep(Duration::from_millis(500));
    let other_worker = c.client(Some("worker")).unwrap();
    assert!(!answered(&other_worker, &rogue_keys.act()), "a worker must not serve learner keys");
    // Positive control: the same query is answered once the learner serves that key.
    let _served = serve(&learner, &rogue_keys.act());
    std::thread::sleep(Duration::from_millis(500));
    assert!(answered(&other_worker, &rogue_keys.act()), "the learner's credentials serve learner keys");
    // And an env server's credentials cannot reach the learner (a worker's can, above).
    assert!(!answered(&env, &keys.act()), "env servers have no business with the learner");
}

#[test]
fn the_monitor_role_reads_metrics_and_can_neither_query_put_nor_declare() {
    let c = cluster();
    let keys = RunKeys::new("mon").unwrap();
    let learner = c.client(Some("learner")).expect("the learner's credentials are accepted");
    let monitor = c.client(Some("monitor")).expect("the monitor's credentials are accepted");
    let worker = c.client(Some("worker")).expect("a worker's credentials are accepted");
    let _act = serve(&learner, &keys.act());
    let (_metrics, rx) = payloads(&monitor, &keys.metrics_all());
    std::thread::sleep(Duration::from_millis(500));
    let record = b"{\"event\": \"status\"}".to_vec();
    learner.put(keys.metrics(Role::Learner, "l1"), record.clone()).wait().unwrap();
    assert_eq!(rx.recv_timeout(Duration::from_secs(5)).ok(), Some(record), "the monitor sees the learner's metrics");
    assert!(!answered(&monitor, &keys.act()), "the monitor cannot query the learner");
    assert!(answered(&worker, &keys.act()), "positive control: a worker's query is answered");

    // Read-only: a record put with the monitor's credentials reaches no other session (the
    // learner's subscriber here), a worker's does.
    let (_seen, seen_rx) = payloads(&learner, &keys.metrics_all());
    std::thread::sleep(Duration::from_millis(500));
    let forged = b"{\"event\": \"epoch\", \"forged\": true}".to_vec();
    monitor.put(keys.metrics(Role::Worker, "w1"), forged.clone()).wait().unwrap();
    assert_eq!(seen_rx.recv_timeout(Duration::from_secs(2)).ok(), None, "the monitor cannot put metrics");
    worker.put(keys.metrics(Role::Worker, "w1"), forged.clone()).wait().unwrap();
    assert_eq!(
        seen_rx.recv_timeout(Duration::from_secs(5)).ok(),
        Some(forged),
        "positive control: a worker puts metrics"
    );

    // Nor can it declare a live worker: the learner sees the worker's token, not the monitor's.
    let (alive_tx, alive_rx) = std::sync::mpsc::channel();
    let _alive = learner
        .liveliness()
        .declare_subscriber(keys.alive_all(Role::Worker))
        .callback(move |sample| {
            let _ = alive_tx.send(sample.key_expr().as_str().to_string());
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let _fake = monitor.liveliness().declare_token(keys.alive(Role::Worker, "fake")).wait();
    assert_eq!(alive_rx.recv_timeout(Duration::from_secs(2)).ok(), None, "the monitor cannot fake a live worker");
    let _real = worker.liveliness().declare_token(keys.alive(Role::Worker, "real")).wait().unwrap();
    assert_eq!(
        alive_rx.recv_timeout(Duration::from_secs(5)).ok(),
        Some(keys.alive(Role::Worker, "real")),
        "positive control: a worker's token is seen"
    );
}
