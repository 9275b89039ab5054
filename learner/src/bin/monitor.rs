//! `autombpo-monitor`: watch a run live, from any machine that reaches its Zenoh router.

use autombpo_learner::monitor::{probe, run, MonitorSettings, ProbeTarget};
use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::logs::{self, LogTo};
use clap::Parser;
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
#[command(version, about = "Live view of an AutoMBPO run: the learner's stage and one line per worker")]
struct Cli {
    /// Run name, as the learner's --run.
    #[arg(long, default_value = "autombpo")]
    run: String,
    /// Print one JSON line per metric record ({"kind":"metrics",...}) and per liveliness
    /// change ({"kind":"liveliness",...}), for scripts.
    #[arg(long)]
    json: bool,
    /// Record the run's metrics under DIR: TensorBoard event files (DIR/tensorboard) and one CSV
    /// per hyper-episode (DIR/csv), as the learner does into its run dir.
    #[arg(long, value_name = "DIR")]
    record: Option<std::path::PathBuf>,
    /// Exit when the learner's liveliness token goes away.
    #[arg(long)]
    until_learner_exits: bool,
    /// Check once that a process is up (its liveliness token is seen through the router) and
    /// exit 0 if it is, 1 if not: learner/ID, worker/ID or env/ID. For readiness and liveness
    /// probes; connect with the process's own role.
    #[arg(long, value_name = "ROLE/ID", conflicts_with_all = ["json", "record", "until_learner_exits"])]
    probe: Option<String>,
    /// Seconds a probe may take, the session's opening included.
    #[arg(long, default_value_t = 5)]
    probe_timeout_secs: u64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    logs::init(LogTo::Stderr, "warn");
    let cli = Cli::parse();
    if let Some(target) = &cli.probe {
        let target: ProbeTarget = target.parse()?;
        let timeout = std::time::Duration::from_secs(cli.probe_timeout_secs);
        if probe(&cli.zenoh, &cli.run, &target, timeout).await? {
            println!("up: {}", target.key(&cli.run)?);
            return Ok(());
        }
        eprintln!("down: no liveliness token {} within {timeout:?}", target.key(&cli.run)?);
        std::process::exit(1);
    }
    let shutdown = CancellationToken::new();
    let signal = shutdown.clone();
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        signal.cancel();
    });
    let settings = MonitorSettings {
        run: cli.run,
        zenoh: cli.zenoh,
        json: cli.json,
        record: cli.record,
        until_learner_exits: cli.until_learner_exits,
    };
    run(settings, shutdown).await?;
    Ok(())
}
