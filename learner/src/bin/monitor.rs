//! `autombpo-monitor`: watch a run live, from any machine that reaches its Zenoh router.

use autombpo_learner::monitor::{run, MonitorSettings};
use autombpo_proto::connect::ZenohArgs;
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
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    let cli = Cli::parse();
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
