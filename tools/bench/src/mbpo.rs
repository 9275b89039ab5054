//! Timings of the MBPO core's hot loops (docs/ARCHITECTURE.md §8): one SAC update, one ensemble training
//! step, one model rollout. Each figure warms up, then times `iters` operations and prints one
//! JSON line `{"figure", "ms_per_op", "ops_per_sec", <shapes>, "threads", "device", "own_kernels_isa"}`.
//! Defaults are the Hopper shapes; `tools/bench/peer/mbrl_peer.py` times mbrl-lib at the
//! same shapes. The SAC and ensemble figures time each choice of `--kernels` (libtorch's, the
//! worker's own) in alternating rounds, and give each as a share of a 1-thread-per-`--threads`
//! SGEMM ceiling measured in the same run.

use std::time::Instant;

use anyhow::Context;
use autombpo_proto::config::{ModelConfig, SacConfig};
use clap::{Args, ValueEnum};
use serde_json::{json, Value};
use tch::{Device, Tensor};

use autombpo_worker::mbpo::buffer::{sample_mixed, Layout, ReplayBuffer};
use autombpo_worker::mbpo::compute::{own_kernels_isa, Kernels};
use autombpo_worker::mbpo::model::TransitionModel;
use autombpo_worker::mbpo::rng::Rng;
use autombpo_worker::mbpo::sac::Sac;
use autombpo_worker::mbpo::termination::Termination;
use autombpo_worker::mbpo::{model_env, Compute};

/// A timed hot loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Figure {
    /// One SAC update (batch drawn at β = 0.05 from real buffer and model pool).
    SacUpdate,
    /// One ensemble training step (bootstrap minibatch per member, forward, NLL, Adam).
    EnsembleTrain,
    /// One model rollout of `rollout_states` start states, `rollout_length` steps, into the pool.
    Rollout,
}

impl Figure {
    fn name(self) -> &'static str {
        match self {
            Figure::SacUpdate => "sac-update",
            Figure::EnsembleTrain => "ensemble-train",
            Figure::Rollout => "rollout",
        }
    }
}

/// `bench` arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Figures to time, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "sac-update,ensemble-train,rollout")]
    pub figures: Vec<Figure>,
    #[arg(long, default_value_t = 11)]
    pub obs_dim: usize,
    #[arg(long, default_value_t = 3)]
    pub act_dim: usize,
    /// SAC batch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// SAC hidden width (two hidden layers).
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    #[arg(long, default_value_t = 7)]
    pub ensemble: usize,
    #[arg(long, default_value_t = 5)]
    pub elites: usize,
    #[arg(long, default_value_t = 200)]
    pub model_hidden: usize,
    #[arg(long, default_value_t = 4)]
    pub model_layers: usize,
    /// Ensemble training minibatch per member.
    #[arg(long, default_value_t = 256)]
    pub model_batch: usize,
    /// Rollout start states N.
    #[arg(long, default_value_t = 100_000)]
    pub rollout_states: usize,
    /// Rollout length k.
    #[arg(long, default_value_t = 1)]
    pub rollout_length: u32,
    /// Timed operations per SAC / ensemble figure.
    #[arg(long, default_value_t = 200)]
    pub iters: usize,
    /// Timed rollouts.
    #[arg(long, default_value_t = 5)]
    pub rollout_iters: usize,
    /// Untimed operations before timing (rollouts: one).
    #[arg(long, default_value_t = 20)]
    pub warmup: usize,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Keep IEEE subnormals in Adam's CPU pass (torch.optim.Adam's arithmetic exactly).
    #[arg(long)]
    pub exact_subnormals: bool,
    /// Environment whose termination function the rollout applies.
    #[arg(long, default_value = "Hopper")]
    pub env: String,
    /// Transitions in the real buffer and the model pool the SAC batches are drawn from.
    #[arg(long, default_value_t = 100_000)]
    pub buffer: usize,
    /// Kernels to time side by side in the SAC and ensemble figures (libtorch, own), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "libtorch")]
    pub kernels: Vec<Kernels>,
    /// Rounds the kernels alternate in (each times `iters / rounds` operations a round).
    #[arg(long, default_value_t = 4)]
    pub rounds: usize,
}

/// Runs the requested figures, printing one JSON line each.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let compute = Compute::new(&args.device, args.threads)?;
    compute.apply();
    let mut rng = Rng::new(0);
    for &figure in &args.figures {
        let timed = match figure {
            Figure::SacUpdate => sac_update(args, compute.device, &mut rng)?,
            Figure::EnsembleTrain => ensemble_train(args, compute.device, &mut rng)?,
            Figure::Rollout => vec![rollout(args, compute.device, &mut rng)?],
        };
        for (secs, ops, shapes) in timed {
            print_line(args, figure, secs, ops, shapes);
        }
    }
    Ok(())
}

fn print_line(args: &BenchArgs, figure: Figure, secs: f64, ops: usize, shapes: Value) {
    let mut line = json!({
        "figure": figure.name(),
        "ms_per_op": secs * 1e3 / ops as f64,
        "ops_per_sec": ops as f64 / secs,
        "iters": ops,
        "threads": args.threads,
        "device": args.device,
        "own_kernels_isa": own_kernels_isa(),
    });
    if let (Value::Object(line), Value::Object(shapes)) = (&mut line, shapes) {
        line.extend(shapes);
    }
    println!("{line}");
}

/// Times `iters` calls of `op` after `warmup` untimed ones; synchronises CUDA around the timing.
fn time(
    device: Device,
    warmup: usize,
    iters: usize,
    mut op: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    for _ in 0..warmup {
        op()?;
    }
    sync(device);
    let start = Instant::now();
    for _ in 0..iters {
        op()?;
    }
    sync(device);
    Ok(start.elapsed().as_secs_f64())
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// A buffer of `n` random transitions.
fn random_buffer(
    n: usize,
    layout: Layout,
    with_logp: bool,
    rng: &mut Rng,
    device: Device,
) -> anyhow::Result<ReplayBuffer> {
    let mut buf = ReplayBuffer::new(n, layout, with_logp, device)?;
    let width = layout.width() as usize + usize::from(with_logp);
    let rows = Tensor::from_slice(&rng.normal(n * width)).view([n as i64, width as i64]).to_device(device);
    let act = rows.narrow(1, layout.obs_dim as i64, layout.act_dim as i64).tanh();
    let rows = rows.copy();
    rows.narrow(1, layout.obs_dim as i64, layout.act_dim as i64).copy_(&act);
    let _ = rows.narrow(1, layout.width() - 1, 1).fill_(0.0);
    buf.push_rows(&rows)?;
    Ok(buf)
}

/// One line per choice of `--kernels`, each with its share of the run's SGEMM ceiling.
fn sac_update(args: &BenchArgs, device: Device, rng: &mut Rng) -> anyhow::Result<Vec<(f64, usize, Value)>> {
    let config =
        SacConfig { hidden: vec![args.hidden as u32; 2], batch_size: args.batch as u32, ..SacConfig::default() };
    let layout = Layout { obs_dim: args.obs_dim, act_dim: args.act_dim };
    let real = random_buffer(args.buffer, layout, true, rng, device)?;
    let pool = random_buffer(args.buffer, layout, false, rng, device)?;
    let mut agents = Vec::new();
    for &kernels in &args.kernels {
        // Every choice starts from the same networks.
        let mut sac = Sac::new(&config, args.obs_dim, args.act_dim, &mut Rng::new(1), device)?;
        sac.set_flush_subnormals(!args.exact_subnormals);
        sac.set_kernel(kernels.sac())?;
        agents.push(sac);
    }
    let shapes = json!({
        "obs_dim": args.obs_dim, "act_dim": args.act_dim, "batch": args.batch, "hidden": [args.hidden, args.hidden],
    });
    alternate(
        args,
        device,
        &mut agents,
        sac_update_flop(args),
        shapes,
        |sac, rng| {
            let batch = sample_mixed(&real, &pool, args.batch, 0.05, rng)?;
            sac.update(&batch, rng)?;
            Ok(())
        },
        rng,
    )
}

/// Times `op` on each of `subjects` (one per choice of `--kernels`) in alternating rounds; one
/// line each, with its rate of `flop` per operation as a share of the run's SGEMM ceiling.
fn alternate<T>(
    args: &BenchArgs,
    device: Device,
    subjects: &mut [T],
    flop: f64,
    shapes: Value,
    mut op: impl FnMut(&mut T, &mut Rng) -> anyhow::Result<()>,
    rng: &mut Rng,
) -> anyhow::Result<Vec<(f64, usize, Value)>> {
    let rounds = args.rounds.max(1);
    let per_round = args.iters.div_ceil(rounds);
    let mut secs = vec![0.0; subjects.len()];
    let ceiling_before = sgemm_ceiling(device)?;
    for round in 0..rounds {
        for (subject, secs) in subjects.iter_mut().zip(&mut secs) {
            let warmup = if round == 0 { args.warmup } else { 0 };
            *secs += time(device, warmup, per_round, || op(subject, rng))?;
        }
    }
    let ceiling = (ceiling_before + sgemm_ceiling(device)?) / 2.0;
    let ops = per_round * rounds;
    Ok(args
        .kernels
        .iter()
        .zip(secs)
        .map(|(kernels, secs)| {
            let rate = flop * ops as f64 / secs;
            let mut line = shapes.clone();
            line["kernels"] = json!(kernels.to_string());
            line["mflop_per_op"] = json!(flop / 1e6);
            line["gflop_per_sec"] = json!(rate / 1e9);
            line["sgemm_ceiling_gflop_per_sec"] = json!(ceiling / 1e9);
            line["share_of_ceiling"] = json!(rate / ceiling);
            line["rounds"] = json!(rounds);
            (secs, ops, line)
        })
        .collect())
}

/// The multiply-adds of one SAC update (2 FLOP each): the policy forward on `s′` and `s`, the
/// twin target critics on `s′`, the twin critics on `(s, a)` and `(s, ã)`, and their backward
/// passes: the critics' weight gradients and input gradients (down to the actions for the actor
/// rows), the policy's weight and input gradients.
fn sac_update_flop(args: &BenchArgs) -> f64 {
    let (o, a, h, b) = (args.obs_dim as f64, args.act_dim as f64, args.hidden as f64, args.batch as f64);
    let (first_p, first_c) = (o * h, (o + a) * h);
    let policy = first_p + h * h + h * 2.0 * a;
    let critic = first_c + h * h + h;
    let forward = 2.0 * b * policy + 2.0 * b * critic + 2.0 * 2.0 * b * critic;
    let critic_back = 2.0 * b * critic + 2.0 * 2.0 * b * (critic - first_c) + 2.0 * b * first_c;
    let policy_back = b * policy + b * (policy - first_p);
    2.0 * (forward + critic_back + policy_back)
}

/// FLOP/s of a 1024×1024 by 1024×1024 `f32` matrix product on `device` (best of five).
fn sgemm_ceiling(device: Device) -> anyhow::Result<f64> {
    let n = 1024;
    let x = Tensor::randn([n, n], (tch::Kind::Float, device));
    let out = x.zeros_like();
    let mut best = f64::INFINITY;
    for _ in 0..6 {
        sync(device);
        let start = Instant::now();
        let _ = x.f_mm_out(&out, &x)?;
        sync(device);
        best = best.min(start.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n * n * n) as f64 / best)
}

fn model(args: &BenchArgs, device: Device, rng: &mut Rng) -> anyhow::Result<TransitionModel> {
    let mut decay = vec![5e-5; args.model_layers + 1];
    decay[0] = 2.5e-5;
    decay[args.model_layers] = 1e-4;
    let config = ModelConfig {
        ensemble_size: args.ensemble as u32,
        elites: args.elites as u32,
        hidden: args.model_hidden as u32,
        hidden_layers: args.model_layers as u32,
        weight_decay: decay,
        batch_size: args.model_batch as u32,
        ..ModelConfig::default()
    };
    let mut model = TransitionModel::new(args.obs_dim, args.act_dim, &config, rng, device)?;
    model.ensemble_mut().set_flush_subnormals(!args.exact_subnormals);
    Ok(model)
}

/// One line per choice of `--kernels`, every ensemble starting from the same weights.
fn ensemble_train(args: &BenchArgs, device: Device, rng: &mut Rng) -> anyhow::Result<Vec<(f64, usize, Value)>> {
    let mut models = Vec::new();
    for &kernels in &args.kernels {
        let mut model = model(args, device, &mut Rng::new(2))?;
        model.ensemble_mut().set_own_products(kernels == Kernels::Own);
        models.push(model);
    }
    let (in_dim, out_dim) = (args.obs_dim + args.act_dim, args.obs_dim + 1);
    let n = args.buffer;
    let x = Tensor::from_slice(&rng.normal(n * in_dim)).view([n as i64, in_dim as i64]).to_device(device);
    let y = Tensor::from_slice(&rng.normal(n * out_dim)).view([n as i64, out_dim as i64]).to_device(device);
    for model in &mut models {
        model.fit_normalizer(&x);
    }
    let e = args.ensemble as i64;
    let b = args.model_batch as i64;
    let shapes = json!({
        "obs_dim": args.obs_dim, "act_dim": args.act_dim, "ensemble": args.ensemble,
        "hidden_layers": args.model_layers, "hidden": args.model_hidden, "batch": args.model_batch,
    });
    alternate(
        args,
        device,
        &mut models,
        ensemble_step_flop(args),
        shapes,
        |model, rng| {
            let idx = rng.index_tensor(args.ensemble * args.model_batch, n, device);
            let xb = model.normalize(&x.index_select(0, &idx)).view([e, b, in_dim as i64]);
            let yb = y.index_select(0, &idx).view([e, b, out_dim as i64]);
            model.ensemble_mut().train_step(&xb, &yb)?;
            Ok(())
        },
        rng,
    )
}

/// The multiply-adds of one ensemble training step (2 FLOP each): per member the forward pass,
/// the weight gradients and the input gradients of every layer but the first.
fn ensemble_step_flop(args: &BenchArgs) -> f64 {
    let (i, o, h) = ((args.obs_dim + args.act_dim) as f64, 2.0 * (args.obs_dim + 1) as f64, args.model_hidden as f64);
    let hidden = (args.model_layers - 1) as f64 * h * h;
    let (all, first) = (i * h + hidden + h * o, i * h);
    2.0 * args.ensemble as f64 * args.model_batch as f64 * (2.0 * all + (all - first))
}

fn rollout(args: &BenchArgs, device: Device, rng: &mut Rng) -> anyhow::Result<(f64, usize, Value)> {
    let terminal =
        Termination::builtin(&args.env, args.obs_dim).with_context(|| format!("termination for {}", args.env))?;
    let mut model = model(args, device, rng)?;
    model.set_elites((0..args.elites).collect());
    let config = SacConfig { hidden: vec![args.hidden as u32; 2], ..SacConfig::default() };
    let sac = Sac::new(&config, args.obs_dim, args.act_dim, rng, device)?;
    let layout = Layout { obs_dim: args.obs_dim, act_dim: args.act_dim };
    let real = random_buffer(args.buffer, layout, true, rng, device)?;
    let mut pool = ReplayBuffer::new(args.rollout_states * args.rollout_length as usize, layout, false, device)?;
    let warmup = args.warmup.min(1);
    let secs = time(device, warmup, args.rollout_iters, || {
        let starts = real.sample(args.rollout_states, rng)?;
        model_env::rollout(&model, &sac, &terminal, &starts.obs(), args.rollout_length, rng, &mut pool)?;
        Ok(())
    })?;
    let shapes = json!({
        "obs_dim": args.obs_dim, "act_dim": args.act_dim, "states": args.rollout_states, "k": args.rollout_length,
        "ensemble": args.ensemble, "elites": args.elites, "hidden_layers": args.model_layers, "hidden": args.model_hidden,
        "policy_hidden": [args.hidden, args.hidden], "env": args.env,
    });
    Ok((secs, args.rollout_iters, shapes))
}
