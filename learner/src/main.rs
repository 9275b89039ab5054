//! `autombpo-learner`: train, launch, baseline, calibrate, eval, pbt, config and router.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use autombpo_learner::calibrate::Calibration;
use autombpo_learner::controller::Acting;
use autombpo_learner::coordinator::Plan;
use autombpo_learner::server::{resolve_controller, Pretrained};
use autombpo_learner::store::RunDir;
use autombpo_learner::LearnerSettings;
use autombpo_proto::codec::DEFAULT_MAX_PAYLOAD;
use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::logs::{self, LogTo};
use autombpo_proto::usage::Usage;
use autombpo_proto::RunConfig;
use clap::{Args, Parser, Subcommand};
use tokio_util::sync::CancellationToken;
use tracing::info;

#[derive(Parser)]
#[command(version, about = "AutoMBPO learner: PPO hyper-controller, action server and run coordinator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train the hyper-controller (needs a baseline curve).
    Train {
        #[command(flatten)]
        run: RunArgs,
        /// Continue the run in this directory from its last stage.
        #[arg(long, conflicts_with = "run_dir")]
        resume: Option<PathBuf>,
        /// Reward baseline file (default: <run-dir>/baseline.json).
        #[arg(long)]
        baseline: Option<PathBuf>,
        /// Start from this controller checkpoint (transfer).
        #[arg(long)]
        controller: Option<PathBuf>,
        /// The authors' staged scheme: the controllers of this earlier run, from its `best`,
        /// lead this run's list; they act as trained there and are not trained further.
        #[arg(long, conflicts_with_all = ["resume", "controller"])]
        pretrained: Option<PathBuf>,
    },
    /// Start or continue a run end to end, as the deploy recipes do: the plain-MBPO baseline
    /// into <run-dir>/baseline (unless <run-dir>/baseline.json exists), then training in
    /// <run-dir>, each resumed where its state.json is, on one Zenoh session (workers stay
    /// between the two). A finished run exits at once with success.
    Launch {
        #[command(flatten)]
        run: RunArgs,
        /// Plain-MBPO runs the baseline averages (default: the preset's).
        #[arg(long)]
        baseline_runs: Option<u32>,
    },
    /// Print the resolved config (preset, then --config, then --set) as TOML, as `train`
    /// writes it into the run directory.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Run K plain-MBPO episodes and store their mean per-epoch curve.
    Baseline {
        #[command(flatten)]
        run: RunArgs,
        /// Number of plain-MBPO runs to average (default: the preset's).
        #[arg(long)]
        runs: Option<u32>,
        /// Continue the baseline of --run-dir: finished runs count, unfinished ones go on from
        /// their snapshots (with mbpo.checkpoint_every set).
        #[arg(long)]
        resume: bool,
    },
    /// Measure the hyper-MDP's feature ranges (return, model loss, value loss, policy shift) and
    /// the reward scale of an env on plain-MBPO runs, and write them with the run config into a
    /// preset file for `train --preset-file`. The runs are the baseline of --run-dir (made first
    /// unless <run-dir>/baseline.json exists), so the same dir then serves `train` as its baseline.
    Calibrate {
        #[command(flatten)]
        run: RunArgs,
        /// The env to calibrate (the same as --set env.name=NAME).
        #[arg(long)]
        env: Option<String>,
        /// Plain-MBPO runs (seeds) to measure (default: the preset's learner.baseline_runs).
        #[arg(long)]
        runs: Option<u32>,
        /// The preset file to write (default: <run-dir>/preset.toml).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run MBPO with a trained controller and with the fixed schedule on the same seeds.
    Eval {
        #[command(flatten)]
        run: RunArgs,
        /// Controller: D/best, D/current, D (its best) or a checkpoint file.
        #[arg(long)]
        controller: PathBuf,
        /// Comma-separated seeds.
        #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
        seeds: Vec<u64>,
        /// Reward baseline file (default: <run-dir>/baseline.json).
        #[arg(long)]
        baseline: Option<PathBuf>,
        /// Only the controller's runs, not the fixed schedule's on the same seeds (a study
        /// runs each fixed schedule once, as its own arm).
        #[arg(long)]
        controller_only: bool,
        /// How the controller picks its actions: sample them, as the authors evaluate, or take
        /// each head's most probable one (an ablation).
        #[arg(long, value_enum, default_value_t = Acting::Sample)]
        act: Acting,
    },
    /// Population-based training, the paper's PBT baseline: members with randomly drawn
    /// hyperparameters; after each epoch the bottom ones copy the top ones or re-draw.
    Pbt {
        #[command(flatten)]
        run: RunArgs,
        /// Members of the population (default: the preset's, 10).
        #[arg(long)]
        population: Option<u32>,
        /// Continue the PBT run in this directory.
        #[arg(long, conflicts_with = "run_dir")]
        resume: Option<PathBuf>,
    },
    /// Be the Zenoh router only, for learners that connect as clients (the `learner` line of
    /// make-bundles.sh): several runs behind one router with TLS, credentials and the ACL, as
    /// the study's units on Slurm (deploy/README.md, "The study on Slurm").
    Router {
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

#[derive(Args)]
struct ConfigArgs {
    /// Preset: paper-hopper, paper-ant, paper-humanoid, paper-hopperbullet, paper-walker2dbullet,
    /// paper-halfcheetahbullet, study-pendulum or smoke.
    #[arg(long, default_value = "smoke")]
    preset: String,
    /// A whole run config to start from instead of --preset: what `calibrate` writes (or
    /// `config` prints); --config and --set apply over it.
    #[arg(long, conflicts_with = "preset")]
    preset_file: Option<PathBuf>,
    /// TOML file of config overrides.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Config override section.field=value (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
}

impl ConfigArgs {
    fn resolve(&self) -> anyhow::Result<RunConfig> {
        let toml_text = match &self.config {
            Some(path) => Some(std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?),
            None => None,
        };
        let base = match &self.preset_file {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                RunConfig::resolve("paper-hopper", Some(&text), &[])
                    .with_context(|| format!("--preset-file {}", path.display()))?
            }
            None => RunConfig::preset(&self.preset)?,
        };
        Ok(RunConfig::resolve_over(base, toml_text.as_deref(), &self.set)?)
    }
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run directory (default: runs/<run>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Run name (key expressions).
    #[arg(long, default_value = "autombpo")]
    run: String,
    /// Learner id (liveliness, metrics).
    #[arg(long, default_value = "learner")]
    id: String,
    /// Seed base: episode i runs with seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest accepted request payload in bytes.
    #[arg(long, default_value_t = DEFAULT_MAX_PAYLOAD)]
    max_payload: usize,
    /// Seconds to keep answering "finished" after the run ends.
    #[arg(long, default_value_t = 5)]
    linger_secs: u64,
    /// Start over in a run dir that already holds a run, overwriting it (without it, such a
    /// dir is refused: continue it with --resume).
    #[arg(long)]
    force: bool,
    /// libtorch threads for the hyper-controller (one is enough for its small networks).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Do not record the run's metrics into <run-dir>/tensorboard and <run-dir>/csv.
    #[arg(long)]
    no_record: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

impl RunArgs {
    fn settings(&self, plan: Plan) -> anyhow::Result<LearnerSettings> {
        let config = self.config.resolve()?;
        Ok(LearnerSettings {
            run: self.run.clone(),
            id: self.id.clone(),
            run_dir: self.run_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&self.run)),
            config,
            plan,
            zenoh: self.zenoh.clone(),
            baseline: None,
            controller: None,
            pretrained: None,
            resume: false,
            force: self.force,
            seed: self.seed,
            max_payload: self.max_payload,
            linger: Duration::from_secs(self.linger_secs),
            threads: self.threads,
            record: !self.no_record,
            next_phase: false,
            drain_file: None,
        })
    }
}

/// The plain-MBPO baseline of `--run-dir`: its own episodes in `<run-dir>/baseline`, apart from
/// the training run's, and its curve into `<run-dir>/baseline.json` (`baseline` and `launch`).
fn baseline_settings(run: &RunArgs, runs: Option<u32>, resume: bool) -> anyhow::Result<LearnerSettings> {
    let mut settings = run.settings(Plan::Baseline { runs: 1 })?;
    let runs = runs.unwrap_or(settings.config.learner.baseline_runs);
    if runs == 0 {
        bail!("the baseline needs at least 1 run (--runs, or launch's --baseline-runs)");
    }
    settings.plan = Plan::Baseline { runs };
    settings.baseline = Some(settings.run_dir.join("baseline.json"));
    settings.run_dir = settings.run_dir.join("baseline");
    settings.resume = resume;
    Ok(settings)
}

fn resume_settings(run: &RunArgs, dir: PathBuf) -> anyhow::Result<LearnerSettings> {
    let store = RunDir::open(&dir)?;
    let text = store.read_config()?;
    let config = RunConfig::resolve("paper-hopper", Some(&text), &run.config.set)?;
    let state = store.read_state()?.with_context(|| format!("{} has no state.json to resume from", dir.display()))?;
    let mut settings = run.settings(Plan::Train)?;
    settings.config = config;
    settings.run_dir = dir;
    settings.resume = true;
    if !state.run.is_empty() {
        settings.run = state.run;
    }
    settings.seed = state.seed;
    Ok(settings)
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    logs::init(LogTo::Stdout, logs::PROCESS_FILTER);
    let cli = Cli::parse();
    // `config`'s stdout is its TOML; every other command serves.
    let serves = !matches!(cli.command, Command::Config { .. });
    let outcome = dispatch(cli).await;
    // The learner is also the router of a recipe's run: this line is both roles' footprint.
    if let (true, Some(usage)) = (serves, Usage::of_self()) {
        info!(cpu_secs = usage.cpu_secs_rounded(), peak_rss_mib = usage.peak_rss_mib_rounded(), "learner done");
    }
    outcome
}

async fn dispatch(cli: Cli) -> anyhow::Result<()> {
    let settings = match cli.command {
        Command::Train { run, resume, baseline, controller, pretrained } => {
            train_settings(&run, resume, baseline, controller, pretrained)?
        }
        Command::Launch { run, baseline_runs } => {
            return launch(&run, baseline_runs).await;
        }
        Command::Router { zenoh } => {
            return Ok(autombpo_learner::router::serve(&zenoh, shutdown_on_signal()).await?);
        }
        Command::Config { config } => {
            print!("{}", config.resolve()?.to_toml());
            return Ok(());
        }
        Command::Baseline { run, runs, resume } => baseline_settings(&run, runs, resume)?,
        Command::Calibrate { mut run, env, runs, out } => {
            return calibrate(&mut run, env, runs, out).await;
        }
        Command::Eval { run, controller, seeds, baseline, controller_only, act } => {
            if seeds.is_empty() {
                bail!("--seeds needs at least one seed");
            }
            let mut settings = run.settings(Plan::Eval { seeds, fixed: !controller_only, acting: act })?;
            if run.run_dir.is_none() {
                settings.run_dir = PathBuf::from("runs").join(format!("{}-eval", run.run));
            }
            let controller = resolve_controller(&controller);
            if !controller.exists() {
                bail!("controller checkpoint {} does not exist", controller.display());
            }
            settings.controller = Some(controller);
            settings.baseline = baseline;
            settings
        }
        Command::Pbt { mut run, population, resume } => {
            if let Some(n) = population {
                run.config.set.push(format!("pbt.population={n}"));
            }
            // The population draws the members' knobs (or reloads them when resuming).
            let plan = Plan::Pbt { initial: Vec::new() };
            let mut settings = match resume {
                Some(dir) => resume_settings(&run, dir)?,
                None => run.settings(plan.clone())?,
            };
            settings.plan = plan;
            settings
        }
    };
    autombpo_learner::run(settings, shutdown_on_signal()).await?;
    Ok(())
}

/// `train`: a fresh run, a resumed one, or the staged scheme on an earlier run's controllers.
fn train_settings(
    run: &RunArgs,
    resume: Option<PathBuf>,
    baseline: Option<PathBuf>,
    controller: Option<PathBuf>,
    pretrained: Option<PathBuf>,
) -> anyhow::Result<LearnerSettings> {
    let mut settings = match resume {
        Some(dir) => resume_settings(run, dir)?,
        None => run.settings(Plan::Train)?,
    };
    settings.baseline = baseline;
    settings.controller = controller.map(|p| resolve_controller(&p));
    if let Some(dir) = pretrained {
        let earlier = RunConfig::resolve("paper-hopper", Some(&RunDir::open(&dir)?.read_config()?), &[])
            .with_context(|| format!("reading the config of {}", dir.display()))?;
        let leading = earlier.hyper.controllers.len();
        settings.config.learner.frozen_controllers = leading as u32;
        settings.config.validate().with_context(|| {
            format!("--pretrained {}: its {leading} controllers leave none of this run's to train", dir.display())
        })?;
        let checkpoint = resolve_controller(&dir);
        if !checkpoint.exists() {
            bail!("--pretrained {}: no checkpoint {}", dir.display(), checkpoint.display());
        }
        settings.pretrained = Some(Pretrained { config: earlier, checkpoint });
    }
    Ok(settings)
}

/// The file in a launched run's dir that asks its learner to drain and stop (the Slurm recipe's
/// time-limit path, deploy/README.md).
const DRAIN_FILE: &str = "drain";

/// `launch`: the baseline (unless done), then training, each resumed where it stopped; either
/// drains and stops when `<run-dir>/drain` appears.
async fn launch(run: &RunArgs, baseline_runs: Option<u32>) -> anyhow::Result<()> {
    if run.force {
        bail!("launch never starts over: remove the run dir, or use train/baseline with --force");
    }
    let train = run.settings(Plan::Train)?;
    let dir = train.run_dir.clone();
    let mut phases = Vec::new();
    if !dir.join("baseline.json").exists() {
        let started = dir.join("baseline/state.json").exists();
        phases.push(baseline_settings(run, baseline_runs, started)?);
    }
    let drain = dir.join(DRAIN_FILE);
    phases.push(if dir.join("state.json").exists() { resume_settings(run, dir)? } else { train });
    for phase in &mut phases {
        phase.drain_file = Some(drain.clone());
    }
    autombpo_learner::server::run_phases(phases, shutdown_on_signal()).await?;
    Ok(())
}

/// `calibrate`: a baseline in the run dir (unless done), then the feature ranges measured on it,
/// written as a preset file.
async fn calibrate(
    run: &mut RunArgs,
    env: Option<String>,
    runs: Option<u32>,
    out: Option<PathBuf>,
) -> anyhow::Result<()> {
    if let Some(env) = env {
        run.config.set.push(format!("env.name={env}"));
    }
    let config = run.config.resolve()?;
    let dir = run.settings(Plan::Train)?.run_dir;
    if !dir.join("baseline.json").exists() {
        let started = dir.join("baseline/state.json").exists();
        autombpo_learner::run(baseline_settings(run, runs, started)?, shutdown_on_signal()).await?;
    }
    let calibration = Calibration::measure(&dir)?;
    if calibration.env != config.env.name {
        bail!(
            "{}'s baseline ran {}, not {}: calibrate in another --run-dir",
            dir.display(),
            calibration.env,
            config.env.name
        );
    }
    let out = out.unwrap_or_else(|| dir.join("preset.toml"));
    std::fs::write(&out, calibration.preset_file(&config, &dir)?)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("{}", serde_json::to_string(&calibration)?);
    println!("preset file: {}", out.display());
    Ok(())
}

/// A token cancelled by SIGINT or SIGTERM.
fn shutdown_on_signal() -> CancellationToken {
    let shutdown = CancellationToken::new();
    let signal = shutdown.clone();
    tokio::spawn(async move {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
        }
        signal.cancel();
    });
    shutdown
}
