//! `autombpo-bench`: the MBPO hot loops, env stepping, the action server; one JSON line a figure.

use std::time::Duration;

use autombpo_proto::logs::{self, LogTo};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "AutoMBPO benchmarks; each prints one JSON line per figure")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Time the MBPO hot loops (SAC update, ensemble training step, rollouts).
    Mbpo(autombpo_bench::mbpo::BenchArgs),
    /// Env steps per second through an env server against an in-process Python loop.
    Env(autombpo_bench::env::BenchEnvArgs),
    /// Latency of the action server under many concurrent simulated workers.
    Act {
        #[arg(long, default_value_t = 256)]
        workers: usize,
        #[arg(long, default_value_t = 50)]
        requests: usize,
        /// Milliseconds between one worker's requests (0: back to back, saturation).
        #[arg(long, default_value_t = 100)]
        interval_ms: u64,
        #[arg(long, default_value = "paper-hopper")]
        preset: String,
        #[arg(long, default_value_t = 17447)]
        port: u16,
        /// MiB of each snapshot one more simulated worker uploads, back to back, during the
        /// measurement (0: no upload).
        #[arg(long, default_value_t = 0)]
        upload_mib: usize,
    },
}

fn main() -> anyhow::Result<()> {
    logs::init(LogTo::Stdout, "warn");
    match Cli::parse().command {
        Command::Mbpo(args) => autombpo_bench::mbpo::run(&args),
        Command::Env(args) => autombpo_bench::env::run(&args),
        Command::Act { workers, requests, interval_ms, preset, port, upload_mib } => {
            let runtime = tokio::runtime::Runtime::new()?;
            let interval = Duration::from_millis(interval_ms);
            let report = runtime
                .block_on(autombpo_bench::act::bench_act(&preset, workers, requests, interval, port, upload_mib))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
    }
}
