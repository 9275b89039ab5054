//! Helpers shared by the cross-process tests: the real binaries, real env
//! servers, real Zenoh sessions on loopback with multicast scouting off, and a
//! deadline on every wait.
//!
//! Deadlines are given in seconds of the machine they were set on and stretched by
//! `AUTOMBPO_TEST_SLOWDOWN` ([`secs`]); every wait reports on stderr how much of its deadline it
//! used (`cargo test -- --nocapture` shows it), so a margin that shrinks is seen before it breaks.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use autombpo_proto::connect::{ZenohArgs, ZenohMode};
use autombpo_proto::keys;
use zenoh::Wait;

/// The workspace root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root").to_path_buf()
}

/// A workspace binary (`make test` builds them before the tests run).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(Path::parent).expect("target profile dir");
    let path = dir.join(name);
    assert!(path.exists(), "{} is missing: run `cargo build --workspace --bins` first", path.display());
    path
}

/// The env server console script in the project's venv.
pub fn env_server_bin() -> PathBuf {
    let path = root().join(".venv/bin/autombpo-env-server");
    assert!(path.exists(), "{} is missing: run scripts/setup.sh first", path.display());
    path
}

/// How many times slower than the machine the deadlines were set on this one may be:
/// `AUTOMBPO_TEST_SLOWDOWN`, a factor of at least 1 (default 1).
pub fn slowdown() -> f64 {
    match std::env::var("AUTOMBPO_TEST_SLOWDOWN") {
        Err(_) => 1.0,
        Ok(text) => match text.trim().parse::<f64>() {
            Ok(factor) if factor >= 1.0 && factor.is_finite() => factor,
            _ => panic!("AUTOMBPO_TEST_SLOWDOWN={text:?}: expected a number >= 1"),
        },
    }
}

/// A deadline of `n` seconds on the machine the deadlines were set on, times [`slowdown`].
pub fn secs(n: u64) -> Duration {
    Duration::from_secs(n).mul_f64(slowdown())
}

/// Says on stderr how long a wait took against its deadline.
fn report_wait(what: &str, started: Instant, deadline: Duration) {
    let took = started.elapsed();
    eprintln!("waited {:.1} s of {:.0} s for {what}", took.as_secs_f64(), deadline.as_secs_f64());
}

/// A loopback port for a listener to try: one this test binary has not handed out before,
/// below the kernel's ephemeral range (outgoing connections take their local ports from that
/// range, so none of them can be holding it), and bindable right now. The listener may still
/// lose it to another process before it binds: [`open_listening`] then tries another.
pub fn candidate_port() -> u16 {
    static GIVEN: Mutex<Option<HashSet<u16>>> = Mutex::new(None);
    let ephemeral_low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|t| t.split_whitespace().next().and_then(|w| w.parse::<u16>().ok()))
        .unwrap_or(32768);
    let (low, high) = (10_000u16, ephemeral_low.max(10_100));
    let mut given = GIVEN.lock().unwrap_or_else(|e| e.into_inner());
    let given = given.get_or_insert_with(HashSet::new);
    let span = u32::from(high - low);
    let mut next = (std::process::id().wrapping_mul(7919) ^ nanos_now() as u32) % span;
    for _ in 0..span {
        let port = low + next as u16;
        next = (next + 1) % span;
        if given.insert(port) && std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in {low}..{high}");
}

/// Nanoseconds since the Unix epoch (0 if the clock is before it).
fn nanos_now() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

/// Opens the session `config(port)` describes, listening on a loopback port: the session binds
/// the port itself, and when another process took the candidate first, the next candidate is
/// tried (never a port that was merely found free earlier).
pub fn open_listening(config: impl Fn(u16) -> zenoh::Config) -> (zenoh::Session, u16) {
    for _ in 0..20 {
        let port = candidate_port();
        match zenoh::open(config(port)).wait() {
            Ok(session) => return (session, port),
            Err(e) if e.to_string().contains("Address already in use") => continue,
            Err(e) => panic!("opening a session listening on port {port}: {e}"),
        }
    }
    panic!("20 loopback ports in a row were taken before a session could bind them");
}

pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A scratch directory removed on drop; when a test fails, the tails of its process logs are
/// printed first (CI shows only the test's output, and the logs go with the directory).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let path = std::env::temp_dir().join(format!("autombpo-{tag}-{}-{}", std::process::id(), nanos_now()));
        std::fs::create_dir_all(&path).expect("temp dir");
        Self(path)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

/// How many of a log's last lines a failing test prints.
const FAILED_LOG_TAIL: usize = 30;

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            print_log_tails(&self.0);
        }
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn print_log_tails(dir: &Path) {
    let mut logs: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|entry| entry.path())
        .filter(|path| path.extension().is_some_and(|ext| ext == "log"))
        .collect();
    logs.sort();
    for log in logs {
        let text = plain(&std::fs::read_to_string(&log).unwrap_or_default());
        let lines: Vec<&str> = text.lines().collect();
        let tail = &lines[lines.len().saturating_sub(FAILED_LOG_TAIL)..];
        eprintln!("==== {} (last {} of {} lines)", log.display(), tail.len(), lines.len());
        for line in tail {
            eprintln!("{line}");
        }
    }
}

/// A child process killed on drop; its output goes to a log file.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, program: &Path, args: &[String], log_dir: &Path) -> Self {
        Self::spawn_with_env(name, program, args, &[], log_dir)
    }

    /// As [`Proc::spawn`], with `env` added to the child's environment.
    pub fn spawn_with_env(name: &str, program: &Path, args: &[String], env: &[(&str, &str)], log_dir: &Path) -> Self {
        let log = log_dir.join(format!("{name}.log"));
        let out = std::fs::File::create(&log).expect("log file");
        let err = out.try_clone().expect("log file");
        let child = Command::new(program)
            .args(args)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()))
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", program.display()));
        Self { name: name.into(), child, log }
    }

    /// kill -9.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then the exit status within `timeout`.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        self.signal("TERM");
        self.wait(timeout)
    }

    /// SIGCONT after [`freeze_when`].
    pub fn thaw(&self) {
        assert!(self.signal("CONT"), "SIGCONT to {} failed", self.name);
    }

    /// Sends signal `name` (TERM, STOP, ...); whether `kill` could.
    fn signal(&self, name: &str) -> bool {
        Command::new("kill")
            .args([&format!("-{name}"), &self.child.id().to_string()])
            .status()
            .is_ok_and(|s| s.success())
    }

    /// The exit status if the process has exited, without waiting.
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    pub fn wait(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let started = Instant::now();
        while started.elapsed() < timeout {
            if let Ok(Some(status)) = self.child.try_wait() {
                report_wait(&format!("{} to exit", self.name), started, timeout);
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// The states of the threads of process `pid` (`/proc/<pid>/task/*/stat`): `T` is stopped by a
/// signal, `Z` exited.
fn thread_states(pid: u32) -> Vec<char> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return vec![] };
    tasks
        .flatten()
        .filter_map(|task| {
            let stat = std::fs::read_to_string(task.path().join("stat")).ok()?;
            // The state follows the command name, which is in parentheses and may hold any byte.
            stat.rsplit_once(')')?.1.trim_start().chars().next()
        })
        .collect()
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Starts an env server that connects to `connect`.
pub fn spawn_env_server(id: &str, connect: &str, log_dir: &Path) -> Proc {
    let args = vec!["--connect".into(), connect.into(), "--mode".into(), "client".into(), "--id".into(), id.into()];
    Proc::spawn(id, &env_server_bin(), &args, log_dir)
}

/// The config of a Zenoh session of the given mode on loopback, scouting off.
pub fn loopback_config(mode: ZenohMode, connect: &[String], listen: &[String]) -> zenoh::Config {
    ZenohArgs::loopback(mode, connect, listen).zenoh_config().expect("zenoh config")
}

/// A Zenoh session of the given mode on loopback, scouting off.
pub fn session(mode: ZenohMode, connect: &[String], listen: &[String]) -> zenoh::Session {
    zenoh::open(loopback_config(mode, connect, listen)).wait().expect("zenoh session")
}

/// A test's hub: a router on a loopback port it bound itself.
pub struct Hub {
    pub session: zenoh::Session,
    pub port: u16,
    /// The endpoint its clients connect to.
    pub endpoint: String,
}

/// A router on a loopback port ([`open_listening`]), the hub of a test.
pub fn router() -> Hub {
    let (session, port) = open_listening(|port| loopback_config(ZenohMode::Router, &[], &[endpoint(port)]));
    Hub { session, port, endpoint: endpoint(port) }
}

/// One test's hub: a scratch dir, a router on a free loopback port and an env server connected
/// to it as a client. Fields drop in this order: the env server, the router, the scratch dir.
pub struct Rig {
    pub env: Proc,
    pub router: zenoh::Session,
    pub port: u16,
    pub hub: String,
    pub logs: TempDir,
}

impl Rig {
    pub fn new(tag: &str, env_id: &str) -> Self {
        let logs = TempDir::new(tag);
        let Hub { session: router, port, endpoint: hub } = router();
        let env = spawn_env_server(env_id, &hub, logs.path());
        Self { env, router, port, hub, logs }
    }
}

/// Waits until `check` holds, panicking with `what` after `timeout`.
pub fn wait_until(timeout: Duration, what: &str, check: impl FnMut() -> bool) {
    let started = Instant::now();
    poll_until(timeout, what, Duration::from_millis(100), check);
    report_wait(what, started, timeout);
}

fn poll_until(timeout: Duration, what: &str, every: Duration, mut check: impl FnMut() -> bool) {
    let started = Instant::now();
    while !check() {
        assert!(started.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(every);
    }
}

/// Waits until `check` holds, then holds `procs` with SIGSTOP, returning once every thread of
/// each has stopped. Until [`Proc::thaw`] their logs and what they have sent stay as they are,
/// so the test reads the state they are in and puts its fault there, instead of hoping the
/// state it saw lasts until the fault lands. It looks every 10 ms (its checks read a log or a
/// small file), so what the test reads is the state waited for or a few milliseconds past it.
/// Thaw them well within the Zenoh lease (10 s), or their sessions are dropped.
pub fn freeze_when(timeout: Duration, what: &str, procs: &[&Proc], check: impl FnMut() -> bool) {
    let started = Instant::now();
    poll_until(timeout, what, Duration::from_millis(10), check);
    for p in procs {
        assert!(p.signal("STOP"), "SIGSTOP to {} failed", p.name);
    }
    report_wait(what, started, timeout);
    for p in procs {
        poll_until(secs(10), &format!("{} stopped", p.name), Duration::from_millis(1), || {
            let states = thread_states(p.child.id());
            assert!(!states.contains(&'Z'), "{} exited before it was held:\n{}", p.name, p.log_text());
            !states.is_empty() && states.iter().all(|&state| state == 'T')
        });
    }
}

/// Ids of live env servers seen by `session`.
pub fn env_servers(session: &zenoh::Session) -> Vec<String> {
    let Ok(replies) = session.liveliness().get(keys::env::alive_all()).timeout(secs(2)).wait() else {
        return vec![];
    };
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            if let Some(id) = keys::env::server_from_alive(sample.key_expr().as_str()) {
                out.push(id.to_string());
            }
        }
    }
    out
}

/// Waits for env server `id` to declare its liveliness token.
pub fn wait_for_env_server(session: &zenoh::Session, id: &str, timeout: Duration) {
    wait_until(timeout, &format!("env server {id}"), || env_servers(session).iter().any(|s| s == id));
}

/// A test that cannot get what it needs from this machine (a tmpfs mount, network namespaces):
/// under `CI=true` that is a failure, since CI's machine has them; elsewhere the test returns
/// after saying so on stdout and stderr (`cargo test -- --nocapture` shows it).
pub fn missing_capability(what: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true and {what}: this test must run in CI");
    }
    println!("SKIPPED: {what}");
    eprintln!("SKIPPED: {what}");
}

/// A run dir at `dir` holding a made-up smoke baseline, so `train` can start
/// without first running `baseline` (the pipeline test covers that command).
pub fn smoke_run_dir(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).expect("run dir");
    let baseline = r#"{"preset": "smoke", "env": "InvertedPendulum-v5", "curve": [20.0, 30.0], "runs": []}"#;
    std::fs::write(dir.join("baseline.json"), baseline).expect("baseline.json");
    dir.to_path_buf()
}

pub fn args(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// The learner running `command` (train, baseline, pbt, ...) as a client of the test's router.
pub fn learner(logs: &Path, name: &str, command: &[&str], hub: &str, run: &str) -> Proc {
    let mut a = args(command);
    let linger = secs(2).as_secs_f64().ceil().to_string();
    a.extend(args(&["--run", run, "--connect", hub, "--zenoh-mode", "client", "--linger-secs", &linger]));
    Proc::spawn(name, &bin("autombpo-learner"), &a, logs)
}

/// `train` on the smoke preset for two hyper-episodes in `run_dir` (given a made-up baseline).
pub fn smoke_learner(logs: &Path, run_dir: &Path, hub: &str, run: &str) -> Proc {
    smoke_run_dir(run_dir);
    let dir = run_dir.to_string_lossy().into_owned();
    learner(
        logs,
        "learner",
        &["train", "--preset", "smoke", "--set", "learner.total_episodes=2", "--run-dir", &dir],
        hub,
        run,
    )
}

/// A worker with `slots` MBPO instances, one libtorch thread each.
pub fn worker(logs: &Path, name: &str, hub: &str, run: &str, slots: u32) -> Proc {
    let slots = slots.to_string();
    let a = args(&[
        "--run",
        run,
        "--id",
        name,
        "--connect",
        hub,
        "--zenoh-mode",
        "client",
        "--threads",
        &slots,
        "--slots",
        &slots,
    ]);
    Proc::spawn(name, &bin("autombpo-worker"), &a, logs)
}

/// Waits for `proc` to exit successfully, showing its log otherwise.
pub fn finish(proc: &mut Proc, timeout: Duration) {
    let status = proc.wait(timeout).unwrap_or_else(|| panic!("{} hung:\n{}", proc.name, proc.log_text()));
    assert!(status.success(), "{} failed:\n{}", proc.name, proc.log_text());
}

/// The trajectories a learner persisted in `dir`, with their file names.
pub fn trajectories(dir: &Path) -> Vec<(String, autombpo_proto::Trajectory)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir.join("trajectories")).expect("trajectories dir") {
        let path = entry.expect("dir entry").path();
        let bytes = std::fs::read(&path).expect("trajectory file");
        let request: autombpo_proto::SubmitRequest =
            autombpo_proto::codec::decode_with_limit(&bytes, 1 << 30).expect("a persisted trajectory decodes");
        out.push((path.file_name().unwrap_or_default().to_string_lossy().into_owned(), request.trajectory));
    }
    out
}

/// Log text without terminal colour codes.
pub fn plain(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Lines a worker logs when an episode of one of its slots ends without being handed in.
const EPISODE_ENDS_UNSUBMITTED: [&str; 3] = ["episode failed", "episode abandoned", "stopped mid-episode"];

/// The episode a one-slot worker holds according to its log, with the log since it was
/// assigned: its last assignment, unless the episode has ended since (handed in: `episode done`
/// is logged just before the submission; failed; superseded).
pub fn episode_in_hand(log: &str) -> Option<(u64, String)> {
    let log = plain(log);
    let since = &log[log.rfind("assignment episode=")?..];
    if since.contains("episode done") || EPISODE_ENDS_UNSUBMITTED.iter().any(|end| since.contains(end)) {
        return None;
    }
    let episode = log_field(since, "episode")?.parse().ok()?;
    Some((episode, since.to_string()))
}

/// Whether a worker's log shows `episode` finished and about to be handed in (`episode done`
/// comes just before the submission): until it does, the learner cannot count the episode.
pub fn handed_in(log: &str, episode: u64) -> bool {
    plain(log).contains(&format!("episode done episode={episode} "))
}

/// The value of `field=` on a log line.
pub fn log_field<'a>(line: &'a str, field: &str) -> Option<&'a str> {
    let start = line.find(&format!(" {field}="))? + field.len() + 2;
    line[start..].split_whitespace().next()
}

/// The deploy recipe's secure router on loopback: test certificates (`make-test-certs.sh`), the
/// bundles `make-bundles.sh` writes from them, and the router's own bundle config opened in this
/// process, as the learner runs it. Its session is the learner's: what it declares is not
/// filtered by the ACL, what it sends to clients is.
pub struct SecureRouter {
    pub dir: TempDir,
    pub port: u16,
    pub session: zenoh::Session,
}

/// The endpoint the bundles are made for; each client config is pointed at the bound port.
const BUNDLE_ENDPOINT: &str = "quic/127.0.0.1:7447";

impl SecureRouter {
    /// `learner_client`: the credentials also hold a `learner` line, for a second learner
    /// process connecting as a client.
    pub fn new(tag: &str, learner_client: bool) -> Self {
        Self::with_credentials(tag, |creds| {
            if learner_client {
                creds.push_str(&format!("learner:learner-{}\n", nanos_now()));
            }
        })
    }

    /// Per-run workers: a `worker@RUN` line for each of `runs` in place of the plain `worker`.
    pub fn with_run_workers(tag: &str, runs: &[&str]) -> Self {
        Self::with_credentials(tag, |creds| {
            *creds = creds.lines().filter(|l| !l.starts_with("worker:")).map(|l| format!("{l}\n")).collect();
            for run in runs {
                creds.push_str(&format!("worker@{run}:worker-{run}-{}\n", nanos_now()));
            }
        })
    }

    /// The test secrets, with `edit` applied to credentials.txt before the bundles are made.
    fn with_credentials(tag: &str, edit: impl FnOnce(&mut String)) -> Self {
        let dir = TempDir::new(tag);
        let secrets = dir.path().join("secrets");
        let status = Command::new(root().join("deploy/zenohd/make-test-certs.sh"))
            .arg(&secrets)
            .stdout(Stdio::null())
            .status()
            .expect("make-test-certs.sh runs");
        assert!(status.success(), "make-test-certs.sh failed");
        let mut creds = std::fs::read_to_string(secrets.join("credentials.txt")).expect("credentials.txt");
        edit(&mut creds);
        std::fs::write(secrets.join("credentials.txt"), creds).expect("credentials.txt");
        let status = Command::new(root().join("deploy/zenohd/make-bundles.sh"))
            .arg(&secrets)
            .arg(BUNDLE_ENDPOINT)
            .arg(dir.path().join("bundles"))
            .stdout(Stdio::null())
            .status()
            .expect("make-bundles.sh runs");
        assert!(status.success(), "make-bundles.sh failed");
        let text = std::fs::read_to_string(dir.path().join("bundles/router/router.json5")).expect("router.json5");
        let (session, port) = open_listening(|port| {
            let text = text.replace("quic/0.0.0.0:7447", &format!("quic/127.0.0.1:{port}"));
            zenoh::Config::from_json5(&text).expect("the router bundle's router.json5 parses")
        });
        Self { dir, port, session }
    }

    /// The path of `file` in `role`'s bundle.
    pub fn bundle_file(&self, role: &str, file: &str) -> PathBuf {
        self.dir.path().join("bundles").join(role).join(file)
    }

    /// A client session with `role`'s bundle config (worker, worker@RUN, envserver, monitor,
    /// learner; a worker@RUN bundle's config is worker.json5).
    pub fn client(&self, role: &str) -> zenoh::Result<zenoh::Session> {
        let file = format!("{}.json5", role.split('@').next().unwrap_or(role));
        let text =
            std::fs::read_to_string(self.bundle_file(role, &file)).unwrap_or_else(|e| panic!("{role}'s bundle: {e}"));
        let text = text.replace(BUNDLE_ENDPOINT, &format!("quic/127.0.0.1:{}", self.port));
        zenoh::open(zenoh::Config::from_json5(&text)?).wait()
    }

    /// A client session presenting `login` (None: no credentials), with the CA of the bundles.
    pub fn client_with(&self, login: Option<(&str, &str)>) -> zenoh::Result<zenoh::Session> {
        let mut config = zenoh::Config::default();
        config.insert_json5("mode", "\"client\"").expect("mode");
        config.insert_json5("connect/endpoints", &format!("[\"quic/127.0.0.1:{}\"]", self.port)).expect("endpoint");
        config.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
        let ca = self.bundle_file("worker", "ca.crt");
        config.insert_json5("transport/link/tls/root_ca_certificate", &format!("\"{}\"", ca.display())).expect("ca");
        if let Some((user, password)) = login {
            config.insert_json5("transport/auth/usrpwd/user", &format!("\"{user}\"")).expect("user");
            config.insert_json5("transport/auth/usrpwd/password", &format!("\"{password}\"")).expect("password");
        }
        zenoh::open(config).wait()
    }
}

/// Whether a query on `key` from `session` gets the answer of a [`serve`] queryable within 3 s.
pub fn answered(session: &zenoh::Session, key: &str) -> bool {
    let Ok(replies) = session.get(key).payload(vec![1u8, 0, 0, 0]).timeout(secs(3)).wait() else {
        return false;
    };
    matches!(replies.recv(), Ok(reply) if reply.result().is_ok_and(|s| s.payload().to_bytes().as_ref() == b"pong"))
}

/// A queryable on `key` that answers every query with `pong`.
pub fn serve(session: &zenoh::Session, key: &str) -> zenoh::query::Queryable<()> {
    session
        .declare_queryable(key)
        .callback(|query| {
            let _ = query.reply(query.key_expr().clone(), b"pong".to_vec()).wait();
        })
        .wait()
        .expect("declare queryable")
}

/// Whether a liveliness query on `key` from `session` sees a token within 2 s.
pub fn token_seen(session: &zenoh::Session, key: &str) -> bool {
    session
        .liveliness()
        .get(key)
        .timeout(secs(2))
        .wait()
        .is_ok_and(|replies| replies.recv().is_ok_and(|r| r.result().is_ok()))
}

/// A subscriber on `key` whose samples arrive on the returned channel as (key, payload).
pub fn samples(
    session: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, std::sync::mpsc::Receiver<(String, Vec<u8>)>) {
    let (tx, rx) = std::sync::mpsc::channel();
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let _ = tx.send((sample.key_expr().as_str().to_string(), sample.payload().to_bytes().into_owned()));
        })
        .wait()
        .expect("declare subscriber");
    (subscriber, rx)
}

/// Waits for a value on `rx` that `wanted` accepts, the positive control of a path, and returns
/// what arrived before it.
pub fn arrives<T: std::fmt::Debug>(
    rx: &std::sync::mpsc::Receiver<T>,
    wanted: impl Fn(&T) -> bool,
    what: &str,
) -> Vec<T> {
    let deadline = secs(10);
    let started = Instant::now();
    let mut before = Vec::new();
    while let Some(left) = deadline.checked_sub(started.elapsed()) {
        match rx.recv_timeout(left) {
            Ok(v) if wanted(&v) => {
                report_wait(what, started, deadline);
                return before;
            }
            Ok(v) => before.push(v),
            Err(_) => break,
        }
    }
    panic!("positive control: {what} did not arrive within {deadline:?}");
}

/// That nothing `forbidden` accepts arrives on `rx` for a quiet period of 2 s (the path itself
/// shown working by a positive control).
pub fn stays_quiet<T: std::fmt::Debug>(rx: &std::sync::mpsc::Receiver<T>, forbidden: impl Fn(&T) -> bool, what: &str) {
    let quiet = secs(2);
    let started = Instant::now();
    while let Some(left) = quiet.checked_sub(started.elapsed()) {
        match rx.recv_timeout(left) {
            Ok(v) => assert!(!forbidden(&v), "{what}: {v:?} arrived"),
            Err(_) => return,
        }
    }
}
