//! `autombpo-bench act`: latency of the action server under many concurrent workers.
//!
//! Starts a real learner on a loopback endpoint, then `workers` simulated
//! workers (spread over a few client sessions) each take an assignment and
//! send hyper-states back to back, timing every query/reply; optionally one more uploads worker
//! snapshots the whole time, as a PBT member or a long plain-MBPO run does.

use std::time::{Duration, Instant};

use autombpo_proto::connect::{ZenohArgs, ZenohMode};
use autombpo_proto::keys::RunKeys;
use autombpo_proto::*;
use serde::Serialize;
use tokio_util::sync::CancellationToken;

use anyhow::{anyhow, Result};
use autombpo_learner::coordinator::Plan;
use autombpo_learner::server::{open_session, run, LearnerSettings};
use autombpo_learner::store::{Baseline, RunDir};

const WARMUP: usize = 3;

#[derive(Debug, Clone, Serialize)]
pub struct ActBenchReport {
    pub figure: &'static str,
    pub workers: usize,
    pub interval_ms: f64,
    pub requests: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub answers_per_sec: f64,
    pub errors: usize,
    /// MiB of each snapshot uploaded during the measurement (0: none), and how many were stored.
    pub upload_mib: usize,
    pub snapshots_stored: usize,
}

/// Runs the benchmark on `preset`'s controller shapes; `port` must be free.
///
/// Each simulated worker sends one hyper-state every `interval` (a real worker
/// sends one every τ real steps, seconds apart); `Duration::ZERO` sends back to
/// back, which measures saturation throughput rather than latency. With `upload_mib` > 0 one
/// more simulated worker uploads snapshots of that size, chunk by chunk, back to back until the
/// measurement ends.
pub async fn bench_act(
    preset: &str,
    workers: usize,
    requests_per_worker: usize,
    interval: Duration,
    port: u16,
    upload_mib: usize,
) -> Result<ActBenchReport> {
    let mut config = RunConfig::preset(preset)?;
    let uploaders = usize::from(upload_mib > 0);
    config.learner.episodes_per_stage = (workers + uploaders) as u32;
    config.learner.total_episodes = (workers + uploaders) as u32;
    let run_dir = std::env::temp_dir().join(format!("autombpo-bench-act-{}", std::process::id()));
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let settings = learner_settings(&config, &run_dir, &endpoint)?;
    let shutdown = CancellationToken::new();
    let learner = tokio::spawn(run(settings, shutdown.clone()));
    let keys = RunKeys::new("bench")?;
    let client_args = ZenohArgs::loopback(ZenohMode::Client, &[endpoint], &[]);
    let mut sessions = Vec::new();
    for _ in 0..4 {
        sessions.push(open_with_retry(&client_args).await?);
    }
    let mut assignments = wait_for_assignments(&sessions[0], &keys, workers + uploaders).await?;
    let state_dims: Vec<usize> = (0..config.hyper.controllers.len()).map(|c| config.hyper.state_dim(c)).collect();
    let measuring = CancellationToken::new();
    // The uploader stands for a worker process of its own: its own session, so its chunks do not
    // queue on the simulated workers' links, and its own thread and runtime, so its copies and
    // encoding of multi-MiB chunks do not hold up the runtime the learner and the simulated
    // workers share (the two cores stay shared, as they would be with a worker beside the learner).
    let upload_session = match uploaders {
        0 => None,
        _ => Some(open_with_retry(&client_args).await?),
    };
    let uploader = match upload_session.clone() {
        None => None,
        Some(session) => {
            let assignment = assignments.remove(workers);
            let key = keys.snapshot();
            let chunk_bytes = config.pbt.chunk_bytes as usize;
            let stop = measuring.clone();
            let upload = upload_snapshots(session, key, assignment, upload_mib << 20, chunk_bytes, stop);
            let thread = std::thread::Builder::new().name("uploader".into()).spawn(move || {
                tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| anyhow!("the uploader's runtime: {e}"))?
                    .block_on(upload)
            });
            Some(thread.map_err(|e| anyhow!("cannot start the uploader: {e}"))?)
        }
    };
    let started = Instant::now();
    let mut tasks = Vec::new();
    for (i, assignment) in assignments.into_iter().enumerate() {
        let session = sessions[i % sessions.len()].clone();
        let key = keys.act();
        let state_dims = state_dims.clone();
        // Spread the workers' phases over one interval, as independent workers are.
        let phase = interval.mul_f64(i as f64 / workers as f64);
        tasks.push(tokio::spawn(simulated_worker(
            session,
            key,
            assignment,
            state_dims,
            phase,
            interval,
            requests_per_worker,
        )));
    }
    let mut latencies = Vec::new();
    let mut errors = 0;
    for task in tasks {
        let (l, e) = task.await.map_err(|e| anyhow!("{e}"))?;
        latencies.extend(l);
        errors += e;
    }
    let elapsed = started.elapsed().as_secs_f64();
    measuring.cancel();
    let snapshots_stored = match uploader {
        Some(thread) => tokio::task::spawn_blocking(move || thread.join())
            .await
            .map_err(|e| anyhow!("{e}"))?
            .map_err(|_| anyhow!("the uploader panicked"))??,
        None => 0,
    };
    shutdown.cancel();
    let _ = learner.await;
    for session in sessions.into_iter().chain(upload_session) {
        let _ = session.close().await;
    }
    let _ = std::fs::remove_dir_all(&run_dir);
    latencies.sort_by(|a, b| a.total_cmp(b));
    let pct = |p: f64| latencies.get(((latencies.len() as f64 * p) as usize).min(latencies.len().saturating_sub(1)));
    Ok(ActBenchReport {
        figure: "learner_act_latency",
        workers,
        interval_ms: interval.as_secs_f64() * 1e3,
        requests: latencies.len(),
        p50_ms: pct(0.5).copied().unwrap_or(f64::NAN),
        p99_ms: pct(0.99).copied().unwrap_or(f64::NAN),
        mean_ms: latencies.iter().sum::<f64>() / latencies.len().max(1) as f64,
        answers_per_sec: latencies.len() as f64 / elapsed,
        errors,
        upload_mib,
        snapshots_stored,
    })
}

/// A learner training on `config` in `run_dir` (with a flat reward baseline), serving as the
/// router on `endpoint`.
fn learner_settings(config: &RunConfig, run_dir: &std::path::Path, endpoint: &str) -> Result<LearnerSettings> {
    let dir = RunDir::open(run_dir)?;
    dir.write_baseline(&Baseline {
        preset: config.preset.clone(),
        env: config.env.name.clone(),
        curve: vec![0.0; config.mbpo.n_epochs as usize],
        runs: vec![],
        seeds: vec![],
    })?;
    Ok(LearnerSettings {
        run: "bench".into(),
        id: "bench-learner".into(),
        run_dir: run_dir.to_path_buf(),
        config: config.clone(),
        plan: Plan::Train,
        zenoh: ZenohArgs::loopback(ZenohMode::Router, &[], &[endpoint.to_string()]),
        baseline: None,
        controller: None,
        pretrained: None,
        resume: false,
        // A fresh temporary dir per process.
        force: true,
        seed: 0,
        max_payload: codec::DEFAULT_MAX_PAYLOAD,
        linger: Duration::from_secs(1),
        threads: 1,
        record: false,
        next_phase: false,
        drain_file: None,
    })
}

/// One simulated worker: `requests` hyper-states of `state_dims`, one every `interval` after
/// `phase`; the latencies after the warm-up, and the errors.
async fn simulated_worker(
    session: zenoh::Session,
    key: String,
    assignment: Assignment,
    state_dims: Vec<usize>,
    phase: Duration,
    interval: Duration,
    requests: usize,
) -> (Vec<f64>, usize) {
    let mut latencies = Vec::with_capacity(requests);
    let mut errors = 0usize;
    let mut next = tokio::time::Instant::now() + phase;
    for step in 0..requests {
        tokio::time::sleep_until(next).await;
        next += interval;
        let states = state_dims.iter().enumerate().map(|(c, &dim)| F32s(vec![(c + step) as f32 * 0.01; dim])).collect();
        let request =
            ActRequest { episode: assignment.episode, attempt: assignment.attempt, hyper_step: step as u32, states };
        let sent = Instant::now();
        match query_once::<ActReply>(&session, &key, codec::encode(&request)).await {
            // The first queries of a worker set up Zenoh routes; they are warm-up.
            Ok(_) if step < WARMUP => {}
            Ok(_) => latencies.push(sent.elapsed().as_secs_f64() * 1e3),
            Err(_) => errors += 1,
        }
    }
    (latencies, errors)
}

/// Uploads `size`-byte snapshots of `assignment`'s member in `chunk_bytes` pieces until `stop`;
/// returns how many were stored whole.
async fn upload_snapshots(
    session: zenoh::Session,
    key: String,
    assignment: Assignment,
    size: usize,
    chunk_bytes: usize,
    stop: CancellationToken,
) -> Result<usize> {
    let data: Vec<u8> = (0..size).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    let crc32 = autombpo_proto::snapshot_checksum(&data);
    let chunks = data.len().div_ceil(chunk_bytes.max(1)) as u32;
    let mut stored = 0;
    for epoch in 0.. {
        for (index, piece) in data.chunks(chunk_bytes.max(1)).enumerate() {
            if stop.is_cancelled() {
                return Ok(stored);
            }
            let chunk = SnapshotChunk {
                id: SnapshotId { episode: assignment.episode, epoch },
                index: index as u32,
                chunks,
                size: data.len() as u64,
                crc32,
                data: Bytes(piece.to_vec()),
            };
            let request = SnapshotRequest::Put { attempt: assignment.attempt, chunk };
            if let SnapshotReply::Stored { complete: true } =
                query_once::<SnapshotReply>(&session, &key, codec::encode(&request)).await?
            {
                stored += 1;
            }
        }
    }
    Ok(stored)
}

/// Client sessions fail to open until the learner listens: retry for a while.
async fn open_with_retry(args: &ZenohArgs) -> Result<zenoh::Session> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match open_session(args).await {
            Ok(session) => return Ok(session),
            Err(e) if Instant::now() > deadline => return Err(e.into()),
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

async fn wait_for_assignments(session: &zenoh::Session, keys: &RunKeys, n: usize) -> Result<Vec<Assignment>> {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        if Instant::now() > deadline {
            return Err(anyhow!("only {} of {n} assignments within 30 s", out.len()));
        }
        let request = AssignRequest { worker: format!("bench{}", out.len()), slot: 0 };
        match query_once::<AssignReply>(session, &keys.assign(), codec::encode(&request)).await {
            Ok(AssignReply::Assigned(a)) => out.push(*a),
            _ => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
    Ok(out)
}

async fn query_once<M: Message>(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Result<M> {
    let replies =
        session.get(key).payload(payload).timeout(Duration::from_secs(5)).await.map_err(|e| anyhow!("zenoh: {e}"))?;
    let reply = replies.recv_async().await.map_err(|_| anyhow!("no reply on {key}"))?;
    let sample = reply.result().map_err(|e| anyhow!("error reply on {key}: {e:?}"))?;
    match decode_reply::<M>(&sample.payload().to_bytes())? {
        Ok(message) => Ok(message),
        Err(e) => Err(anyhow!("{e}")),
    }
}
