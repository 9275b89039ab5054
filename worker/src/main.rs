//! `autombpo-worker`: join a run and execute MBPO hyper-episodes.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::logs::{self, LogTo};
use autombpo_worker::mbpo::compute::Kernels;
use autombpo_worker::WorkerSettings;
use clap::Parser;

#[derive(Parser)]
#[command(version, about = "AutoMBPO worker: runs MBPO hyper-episodes handed out by the learner")]
struct Cli {
    /// Worker id (liveliness, metrics); default: host-pid.
    #[arg(long)]
    id: Option<String>,
    /// Run name, as the learner's --run.
    #[arg(long, default_value = "autombpo")]
    run: String,
    /// MBPO instances run at once in this process.
    #[arg(long, default_value_t = 1)]
    slots: u32,
    /// libtorch device: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// libtorch threads for the whole process, split between slots (0: libtorch's default).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Keep IEEE subnormals in Adam's CPU pass (torch.optim.Adam's arithmetic exactly) instead
    /// of treating them as zero, which is faster and moves the parameters the same.
    #[arg(long)]
    exact_subnormals: bool,
    /// Whose kernels run SAC and the dynamics model's training products: `libtorch` (the
    /// default; the committed study results' bits) or `own` (the fused SAC update and the
    /// worker's own GEMM, CPU only; the same updates to 1e-5, 3× faster at the study's shapes).
    #[arg(long, default_value = "libtorch")]
    kernels: Kernels,
    /// Timeout of one env-server query, in milliseconds.
    #[arg(long, default_value_t = 5000)]
    env_timeout_ms: u64,
    /// Seconds a lost env waits for a reachable env server before the episode fails.
    #[arg(long, default_value_t = 300)]
    reconnect_secs: u64,
    /// An env server on this host to link to directly, e.g. tcp/127.0.0.1:7450 (repeatable):
    /// the servers reached this way are chosen first and their steps never cross the router
    /// (deploy/README.md, "Env steps on their host").
    #[arg(long = "local-env", value_name = "ENDPOINT")]
    local_env: Vec<String>,
    /// Timeout of one learner query, in milliseconds.
    #[arg(long, default_value_t = 3000)]
    act_timeout_ms: u64,
    /// Hyper-action attempts per hyper-step before going on with the current values.
    #[arg(long, default_value_t = 3)]
    act_tries: u32,
    /// Stop after this many episodes per slot (0: until the run is over).
    #[arg(long, default_value_t = 0)]
    max_episodes: u32,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

fn main() -> anyhow::Result<()> {
    logs::init(LogTo::Stdout, logs::PROCESS_FILTER);
    let cli = Cli::parse();
    let id = cli.id.unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()));
    let settings = WorkerSettings {
        id,
        run: cli.run,
        zenoh: cli.zenoh,
        slots: cli.slots,
        device: cli.device,
        threads: cli.threads,
        exact_subnormals: cli.exact_subnormals,
        kernels: cli.kernels,
        env_timeout: Duration::from_millis(cli.env_timeout_ms),
        reconnect_window: Duration::from_secs(cli.reconnect_secs),
        local_env: cli.local_env,
        act_timeout: Duration::from_millis(cli.act_timeout_ms),
        act_tries: cli.act_tries,
        max_episodes: cli.max_episodes,
    };
    let stop = Arc::new(AtomicBool::new(false));
    // SIGTERM / SIGINT: stop at the next real step and hand in what was done.
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(signal, stop.clone())?;
    }
    autombpo_worker::run(settings, stop)
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().replace(|c: char| !c.is_ascii_alphanumeric() && c != '-', "-"))
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".into())
}
