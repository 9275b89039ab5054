//! Bad input to every queryable of the learner and the env server — random and
//! truncated bytes, wrong versions, oversized payloads, out-of-range values —
//! the env server's while a normal run goes on beside it, the learner's before that run starts
//! (so the learner cannot have finished it and left): every query gets the error reply the
//! wire rules name for its case (the decoder's code for a frame that does not decode, the
//! handler's for one that does; no query goes unanswered), no process dies, and the run
//! finishes with its episodes counted.
//!
//! Checked by hand that it fails when a defect is put back: the env server answering an unknown
//! handle with `Internal` (server.py's `_lookup`) fails 45 of the 391 cases.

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

/// A flip inside the floats of a step's action of the right length (Hopper's 3) can make a
/// bad action a valid one.
fn flip_can_heal(payload: &[u8], step: &EnvStepRequest) -> bool {
    if step.action.0.len() != 3 {
        return false;
    }
    let frame = codec::encode(step);
    let floats_from = frame.len() - 4 * step.action.0.len();
    payload.len() == frame.len()
        && payload.iter().zip(&frame).position(|(a, b)| a != b).is_some_and(|at| at >= floats_from)
}

/// Flipped-body cases of a request whose decoded forms are all served.
fn accepting_decoded(mut cases: Vec<Case>) -> Vec<Case> {
    for case in cases.iter_mut().filter(|c| c.what.starts_with("body bits flipped")) {
        case.expect.push(Outcome::Accepted);
    }
    cases
}

fn send(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Outcome {
    let replies = session.get(key).payload(payload).timeout(secs(5)).wait().expect("query");
    let Ok(reply) = replies.recv() else { return Outcome::Dropped };
    let Ok(sample) = reply.result() else { return Outcome::Dropped };
    match codec::decode::<ErrorReply>(&sample.payload().to_bytes()) {
        Ok(e) => Outcome::ErrorReply(e.code),
        Err(_) => Outcome::Accepted,
    }
}

/// One bad payload and the replies the wire rules allow for it (docs/ARCHITECTURE.md §3: every
/// query is answered; a frame that does not decode gets the decoder's code, one that decodes
/// gets the handler's).
struct Case {
    what: String,
    payload: Vec<u8>,
    expect: Vec<Outcome>,
}

fn case(what: impl Into<String>, payload: Vec<u8>, expect: &[ErrorCode]) -> Case {
    Case { what: what.into(), payload, expect: expect.iter().map(|c| Outcome::ErrorReply(*c)).collect() }
}

/// Damaged copies of `message`'s frame. `refused` is what the handler answers to `message`
/// itself (it is bad already: unknown ids, NaN, out of range); a frame with flipped body bits
/// may decode to another such message or fail to decode.
fn variants<M: Message>(message: &M, refused: &[ErrorCode], rng: &mut Rng) -> Vec<Case> {
    use ErrorCode::*;
    let frame = codec::encode(message);
    let mut out = Vec::new();
    for cut in [0, 1, 3, 4, frame.len() / 2, frame.len().saturating_sub(1)] {
        out.push(case(format!("first {cut} bytes"), frame[..cut.min(frame.len())].to_vec(), &[Malformed]));
    }
    let mut version = frame.clone();
    version[0] = 0xee;
    out.push(case("another format version", version, &[VersionMismatch]));
    let mut kind = frame.clone();
    kind[2] = 0x7f;
    out.push(case("an unknown kind", kind, &[WrongKind]));
    let mut tail = frame.clone();
    tail.extend(rng.bytes(9));
    out.push(case("9 bytes after the body", tail, &[Malformed]));
    let flipped_codes: Vec<ErrorCode> = [Malformed].into_iter().chain(refused.iter().copied()).collect();
    for i in 0..20 {
        let mut flipped = frame.clone();
        let at = 4 + (rng.next() as usize) % frame.len().saturating_sub(4).max(1);
        if at < flipped.len() {
            flipped[at] ^= (rng.next() as u8) | 1;
        }
        out.push(case(format!("body bits flipped ({i})"), flipped, &flipped_codes));
    }
    for n in [0, 2, 5, 17, 64, 300] {
        // Under 4 bytes there is no header; past it, random version bytes.
        let expect = if n < 4 { Malformed } else { VersionMismatch };
        out.push(case(format!("{n} random bytes"), rng.bytes(n), &[expect]));
    }
    out
}

#[test]
fn every_queryable_refuses_bad_input_and_a_run_beside_it_finishes() {
    let logs = TempDir::new("bad-input");
    let Hub { session: _hub, endpoint: hub, .. } = router();
    let env_args: Vec<String> = ["--connect", &hub, "--mode", "client", "--id", "envF", "--max-payload-bytes", "65536"]
        .map(String::from)
        .to_vec();
    let mut env_server = Proc::spawn("envF", &env_server_bin(), &env_args, logs.path());
    let fuzzer = session(ZenohMode::Client, std::slice::from_ref(&hub), &[]);
    wait_for_env_server(&fuzzer, "envF", secs(60));
    let run_dir = smoke_run_dir(&logs.path().join("run"));
    let dir = run_dir.to_string_lossy().into_owned();
    let train = ["train", "--preset", "smoke", "--set", "learner.total_episodes=2", "--run-dir", &dir];
    let mut learner = learner(logs.path(), "learner", &[&train[..], &["--max-payload", "65536"]].concat(), &hub, "fz");

    let keys = RunKeys::new("fz").unwrap();
    wait_until(secs(60), "the learner", || {
        matches!(send(&fuzzer, &keys.assign(), vec![1, 0, 99, 0]), Outcome::ErrorReply(_))
    });
    let mut rng = Rng(0x5eed_cafe);
    let mut tried = 0usize;
    let mut wrong = Vec::new();
    let mut check = |key: &str, cases: Vec<Case>| {
        for case in cases {
            tried += 1;
            let outcome = send(&fuzzer, key, case.payload.clone());
            if !case.expect.contains(&outcome) {
                wrong.push(format!("{key}, {}: {outcome:?}, expected one of {:?}", case.what, case.expect));
            }
        }
    };
    use ErrorCode::*;

    // Learner queryables.
    let act = ActRequest { episode: 999, attempt: 1, hyper_step: 0, states: vec![F32s(vec![f32::NAN; 8]); 3] };
    // Episode 999 was never assigned.
    check(&keys.act(), variants(&act, &[NotAssigned, InvalidArgument], &mut rng));
    check(&keys.act(), vec![case("an unassigned episode", codec::encode(&act), &[NotAssigned])]);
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
    // An attempt the learner never issued, from a worker it never assigned.
    let forged = SubmitRequest { trajectory: traj };
    check(&keys.submit(), variants(&forged, &[NotAssigned, InvalidArgument], &mut rng));
    check(&keys.submit(), vec![case("a forged attempt", codec::encode(&forged), &[NotAssigned])]);
    // A failure of an attempt the learner never issued stops nothing.
    let failure = FailureReport {
        episode: 0,
        attempt: 12345,
        worker: "forger".into(),
        slot: 0,
        fatal: true,
        message: "forged".into(),
    };
    check(&keys.failure(), variants(&failure, &[NotAssigned, InvalidArgument], &mut rng));
    check(&keys.failure(), vec![case("a forged attempt", codec::encode(&failure), &[NotAssigned])]);
    let bad_id = FailureReport { worker: "bad/id*".into(), ..failure };
    check(&keys.failure(), vec![case("a bad worker id", codec::encode(&bad_id), &[InvalidArgument])]);
    check(&keys.assign(), variants(&AssignRequest { worker: "bad/id*".into(), slot: 0 }, &[InvalidArgument], &mut rng));
    check(&keys.assign(), vec![case("100 000 bytes over a 65 536 limit", vec![0u8; 100_000], &[TooLarge])]);

    // The run starts only now: a learner whose run is over exits, and its keys would go unanswered.
    let worker_args =
        ["--run", "fz", "--id", "wfz", "--connect", &hub, "--zenoh-mode", "client", "--threads", "1"].map(String::from);
    let mut worker = Proc::spawn("worker", &bin("autombpo-worker"), &worker_args, logs.path());

    // Env server queryables, beside the run.
    let made: EnvMakeReply = match codec::decode_reply::<EnvMakeReply>(&{
        let replies = fuzzer
            .get(env_keys::make("envF"))
            .payload(codec::encode(&EnvMakeRequest { client: "fuzz".into(), env: "Hopper".into(), seed: Some(1) }))
            .timeout(secs(30))
            .wait()
            .unwrap();
        replies.recv().unwrap().into_result().unwrap().payload().to_bytes().into_owned()
    }) {
        Ok(Ok(reply)) => reply,
        other => panic!("make failed: {other:?}"),
    };
    let h = made.handle;
    let unknown_env = EnvMakeRequest { client: "f".into(), env: "NoSuchEnv-v9".into(), seed: None };
    check(&env_keys::make("envF"), variants(&unknown_env, &[UnknownEnv, InvalidArgument], &mut rng));
    let reset = EnvResetRequest { handle: h ^ 0xffff, seed: Some(1) };
    check(&env_keys::reset("envF"), variants(&reset, &[UnknownHandle], &mut rng));
    for action in [vec![f32::NAN; 3], vec![f32::INFINITY; 3], vec![0.0; 2], vec![0.0; 300]] {
        // A flipped handle is unknown; a flipped NaN or infinity of Hopper's 3 floats may become
        // a good action, which is served.
        let step = EnvStepRequest { handle: h, action: F32s(action) };
        let mut cases = variants(&step, &[BadAction, UnknownHandle, NeedsReset], &mut rng);
        for case in cases.iter_mut().filter(|c| flip_can_heal(&c.payload, &step)) {
            case.expect.push(Outcome::Accepted);
        }
        check(&env_keys::step("envF"), cases);
    }
    // step_many answers each step on its own inside one reply (an unknown handle is an error
    // entry of a served reply): a frame that still decodes is accepted.
    let many = EnvStepManyRequest { steps: vec![EnvStepRequest { handle: h ^ 1, action: F32s(vec![0.0; 3]) }] };
    check(&env_keys::step_many("envF"), accepting_decoded(variants(&many, &[], &mut rng)));
    check(&env_keys::close("envF"), variants(&EnvCloseRequest { handle: h ^ 7 }, &[UnknownHandle], &mut rng));
    let other_version = [(codec::ENV_FORMAT_VERSION + 1).to_le_bytes().as_slice(), &[30, 0]].concat();
    check(
        &env_keys::status("envF"),
        vec![
            case("3 random bytes", rng.bytes(3), &[Malformed]),
            case("70 000 bytes over a 65 536 limit", vec![0u8; 70_000], &[TooLarge]),
            case("the next format version", other_version, &[VersionMismatch]),
        ],
    );
    assert!(
        wrong.is_empty(),
        "{} of {tried} bad inputs got another reply than the wire rules say:\n{}",
        wrong.len(),
        wrong.join("\n")
    );

    assert!(env_server.child.try_wait().unwrap().is_none(), "env server died:\n{}", env_server.log_text());
    assert!(learner.child.try_wait().unwrap().is_none() || learner.log_text().contains("stage done"));
    println!("{tried} bad inputs tried");
    assert!(tried > 300);

    let status = worker.wait(secs(300)).unwrap_or_else(|| panic!("worker hung:\n{}", worker.log_text()));
    assert!(status.success(), "worker failed:\n{}", worker.log_text());
    let status = learner.wait(secs(60)).expect("learner exits");
    assert!(status.success(), "learner failed:\n{}", learner.log_text());
    let stages = std::fs::read_to_string(run_dir.join("stages.jsonl")).unwrap();
    assert_eq!(stages.lines().count(), 1, "the normal run finished its stage");
    assert!(stages.contains("\"episodes\":[0,1]"));
    assert!(env_server.child.try_wait().unwrap().is_none(), "env server died:\n{}", env_server.log_text());
}
