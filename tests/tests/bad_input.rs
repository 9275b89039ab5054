//! Bad input to every queryable of the learner and the env server — random and
//! truncated bytes, wrong versions, oversized payloads, out-of-range values —
//! while a normal run goes on beside it: every query gets an error reply (or
//! is dropped), no process dies, and the run finishes with its episodes counted.

use std::time::Duration;

use autombpo_proto::codec::{self, Message};
use autombpo_proto::connect::ZenohMode;
use autombpo_proto::keys::{env as env_keys, RunKeys};
use autombpo_proto::*;
use autombpo_tests::*;
use zenoh::Wait;

/// A small deterministic generator (xorshift64*), so failures replay.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// What came back for one bad payload.
#[derive(Debug, PartialEq)]
enum Outcome {
    ErrorReply(ErrorCode),
    Dropped,
    Accepted,
}

fn send(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Outcome {
    let replies = session.get(key).payload(payload).timeout(Duration::from_secs(5)).wait().expect("query");
    let Ok(reply) = replies.recv() else { return Outcome::Dropped };
    let Ok(sample) = reply.result() else { return Outcome::Dropped };
    match codec::decode::<ErrorReply>(&sample.payload().to_bytes()) {
        Ok(e) => Outcome::ErrorReply(e.code),
        Err(_) => Outcome::Accepted,
    }
}

fn variants<M: Message>(message: &M, rng: &mut Rng) -> Vec<Vec<u8>> {
    let frame = codec::encode(message);
    let mut out = Vec::new();
    for cut in [0, 1, 3, 4, frame.len() / 2, frame.len().saturating_sub(1)] {
        out.push(frame[..cut.min(frame.len())].to_vec());
    }
    let mut version = frame.clone();
    version[0] = 0xee;
    out.push(version);
    let mut kind = frame.clone();
    kind[2] = 0x7f;
    out.push(kind);
    let mut tail = frame.clone();
    tail.extend(rng.bytes(9));
    out.push(tail);
    for _ in 0..20 {
        let mut flipped = frame.clone();
        let at = 4 + (rng.next() as usize) % frame.len().saturating_sub(4).max(1);
        if at < flipped.len() {
            flipped[at] ^= (rng.next() as u8) | 1;
        }
        out.push(flipped);
    }
    for n in [0, 2, 5, 17, 64, 300] {
        out.push(rng.bytes(n));
    }
    out
}

#[test]
fn every_queryable_refuses_bad_input_and_a_run_beside_it_finishes() {
    let logs = TempDir::new("bad-input");
    let port = free_port();
    let _hub = router(port);
    let hub = endpoint(port);
    let env_args: Vec<String> = ["--connect", &hub, "--mode", "client", "--id", "envF", "--max-payload-bytes", "65536"]
        .map(String::from)
        .to_vec();
    let mut env_server = Proc::spawn("envF", &env_server_bin(), &env_args, logs.path());
    let fuzzer = session(ZenohMode::Client, std::slice::from_ref(&hub), &[]);
    wait_for_env_server(&fuzzer, "envF", Duration::from_secs(60));
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();
    let learner_args = [
        "train",
        "--preset",
        "smoke",
        "--set",
        "learner.total_episodes=2",
        "--run-dir",
        &dir,
        "--run",
        "fz",
        "--connect",
        &hub,
        "--zenoh-mode",
        "client",
        "--linger-secs",
        "2",
        "--max-payload",
        "65536",
    ]
    .map(String::from);
    let mut learner = Proc::spawn("learner", &bin("autombpo-learner"), &learner_args, logs.path());
    let worker_args =
        ["--run", "fz", "--id", "wfz", "--connect", &hub, "--zenoh-mode", "client", "--threads", "1"].map(String::from);
    let mut worker = Proc::spawn("worker", &bin("autombpo-worker"), &worker_args, logs.path());

    let keys = RunKeys::new("fz").unwrap();
    wait_until(Duration::from_secs(60), "the learner", || {
        matches!(send(&fuzzer, &keys.assign(), vec![1, 0, 99, 0]), Outcome::ErrorReply(_))
    });
    let mut rng = Rng(0x5eed_cafe);
    let mut tried = 0usize;
    let mut check = |key: &str, payloads: Vec<Vec<u8>>, allow_accept: bool| {
        for payload in payloads {
            tried += 1;
            let outcome = send(&fuzzer, key, payload.clone());
            assert!(
                allow_accept || outcome != Outcome::Accepted,
                "{key} accepted a bad payload {:?}",
                &payload[..payload.len().min(32)]
            );
        }
    };

    // Learner queryables.
    let act = ActRequest { episode: 999, attempt: 1, hyper_step: 0, states: vec![F32s(vec![f32::NAN; 8]); 3] };
    check(&keys.act(), variants(&act, &mut rng), false);
    check(&keys.act(), vec![codec::encode(&act)], false);
    let traj = Trajectory {
        run: "fz".into(),
        episode: 0,
        attempt: 12345,
        worker: "forger".into(),
        mode: RunMode::Train,
        env: "InvertedPendulum-v5".into(),
        seed: 0,
        complete: true,
        steps: vec![],
        epoch_returns: F32s(vec![1e9]),
        env_failovers: 0,
        model_errors: F32s::default(),
    };
    check(&keys.submit(), variants(&SubmitRequest { trajectory: traj.clone() }, &mut rng), false);
    check(&keys.submit(), vec![codec::encode(&SubmitRequest { trajectory: traj })], false);
    check(&keys.assign(), variants(&AssignRequest { worker: "bad/id*".into(), slot: 0 }, &mut rng), false);
    check(&keys.assign(), vec![vec![0u8; 100_000]], false);

    // Env server queryables.
    let made: EnvMakeReply = match codec::decode_reply::<EnvMakeReply>(&{
        let replies = fuzzer
            .get(env_keys::make("envF"))
            .payload(codec::encode(&EnvMakeRequest { client: "fuzz".into(), env: "Hopper".into(), seed: Some(1) }))
            .timeout(Duration::from_secs(30))
            .wait()
            .unwrap();
        replies.recv().unwrap().into_result().unwrap().payload().to_bytes().into_owned()
    }) {
        Ok(Ok(reply)) => reply,
        other => panic!("make failed: {other:?}"),
    };
    let h = made.handle;
    check(
        &env_keys::make("envF"),
        variants(&EnvMakeRequest { client: "f".into(), env: "NoSuchEnv-v9".into(), seed: None }, &mut rng),
        false,
    );
    check(&env_keys::reset("envF"), variants(&EnvResetRequest { handle: h ^ 0xffff, seed: Some(1) }, &mut rng), false);
    for action in [vec![f32::NAN; 3], vec![f32::INFINITY; 3], vec![0.0; 2], vec![0.0; 300]] {
        check(&env_keys::step("envF"), variants(&EnvStepRequest { handle: h, action: F32s(action) }, &mut rng), false);
    }
    let many = EnvStepManyRequest { steps: vec![EnvStepRequest { handle: h ^ 1, action: F32s(vec![0.0; 3]) }] };
    check(&env_keys::step_many("envF"), variants(&many, &mut rng), true);
    check(&env_keys::close("envF"), variants(&EnvCloseRequest { handle: h ^ 7 }, &mut rng), true);
    let other_version = [(codec::FORMAT_VERSION + 1).to_le_bytes().as_slice(), &[30, 0]].concat();
    check(&env_keys::status("envF"), vec![rng.bytes(3), vec![0u8; 70_000], other_version], false);

    assert!(env_server.child.try_wait().unwrap().is_none(), "env server died:\n{}", env_server.log_text());
    assert!(learner.child.try_wait().unwrap().is_none() || learner.log_text().contains("stage done"));
    println!("{tried} bad inputs tried");
    assert!(tried > 300);

    let status = worker.wait(Duration::from_secs(300)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    let status = learner.wait(Duration::from_secs(60)).expect("learner exits");
    assert!(status.success(), "learner failed:\n{}", learner.log_text());
    let stages = std::fs::read_to_string(run_dir.join("stages.jsonl")).unwrap();
    assert_eq!(stages.lines().count(), 1, "the normal run finished its stage");
    assert!(stages.contains("\"episodes\":[0,1]"));
    assert!(env_server.child.try_wait().unwrap().is_none(), "env server died:\n{}", env_server.log_text());
}
