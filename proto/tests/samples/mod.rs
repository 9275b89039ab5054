#![allow(dead_code)] // each test binary uses a different part of the samples
//! One representative value of every message type, shared by the golden and
//! property tests.

use autombpo_proto::codec::Message;
use autombpo_proto::*;

/// A message as its name, kind, frame and JSON value.
pub struct Sample {
    pub name: &'static str,
    pub kind: u16,
    pub frame: Vec<u8>,
    pub json: serde_json::Value,
    /// Decodes `frame` as this sample's type and re-encodes it.
    pub reencode: fn(&[u8]) -> Result<Vec<u8>, DecodeError>,
}

fn sample<M: Message + 'static>(name: &'static str, message: M) -> Sample {
    Sample {
        name,
        kind: M::KIND,
        frame: encode(&message),
        json: serde_json::to_value(&message).expect("samples serialise to JSON"),
        reencode: |bytes| decode::<M>(bytes).map(|m| encode(&m)),
    }
}

fn step_reply() -> EnvStepReply {
    EnvStepReply { handle: 3, obs: F32s(vec![0.25, -1.5, 3.0e-3]), reward: 1.125, terminated: false, truncated: true }
}

fn hyper_step(answered: bool) -> HyperStep {
    HyperStep {
        epoch: 1,
        env_steps: 5125,
        states: vec![F32s(vec![0.1, -0.5, 1.0]), F32s(vec![0.0, 0.25, -1.0])],
        actions: vec![
            ControllerAction { heads: vec![1, 2], logps: vec![-0.5, -1.0] },
            ControllerAction { heads: vec![0], logps: vec![-0.75] },
        ],
        answered,
        policy_version: 4,
        reward: 0.05,
        knobs: Knobs::with(&[(Knob::Ratio, 0.06), (Knob::Policy, 11.0), (Knob::Rollout, 2.0)]),
        model_trained: answered,
    }
}

/// Every message kind at least once; several variants where the type is an enum.
pub fn all() -> Vec<Sample> {
    let smoke = RunConfig::preset("smoke").expect("smoke preset");
    vec![
        sample(
            "error_reply",
            ErrorReply { code: ErrorCode::BadAction, message: "action has 2 values, env wants 3".into() },
        ),
        sample("assign_request", AssignRequest { worker: "node7-w0".into(), slot: 2 }),
        sample(
            "assign_reply_assigned",
            AssignReply::Assigned(Box::new(Assignment {
                run: "demo".into(),
                episode: 12,
                attempt: 0x5eed_0001,
                mode: RunMode::Train,
                seed: 42,
                epsilon: 0.8,
                n_epochs: 2,
                config: smoke,
                baseline: F32s(vec![10.0, 20.5]),
            })),
        ),
        sample("assign_reply_wait", AssignReply::Wait { retry_after_ms: 500 }),
        sample("assign_reply_finished", AssignReply::Finished),
        sample(
            "act_request",
            ActRequest {
                episode: 12,
                attempt: 7,
                hyper_step: 3,
                states: vec![F32s(vec![0.5, -0.25]), F32s(vec![1.0])],
            },
        ),
        sample(
            "act_reply",
            ActReply {
                actions: vec![ControllerAction { heads: vec![1, 0], logps: vec![-0.5, -0.75] }],
                policy_version: 9,
            },
        ),
        sample(
            "submit_request",
            SubmitRequest {
                trajectory: Trajectory {
                    run: "demo".into(),
                    episode: 12,
                    attempt: 7,
                    worker: "node7-w0".into(),
                    mode: RunMode::Eval,
                    env: "Hopper".into(),
                    seed: 42,
                    complete: true,
                    steps: vec![hyper_step(true), hyper_step(false)],
                    epoch_returns: F32s(vec![310.5, 402.25]),
                    env_failovers: 1,
                    model_errors: F32s(vec![0.01, 0.25]),
                },
            },
        ),
        sample("submit_ack", SubmitAck { episode: 12, attempt: 7, status: SubmitStatus::Duplicate }),
        sample(
            "failure_report",
            FailureReport {
                episode: 12,
                attempt: 7,
                worker: "node7-w0".into(),
                slot: 2,
                fatal: true,
                message: "env server env1 refused to make the env: InvalidArgument: env 'CartPole-v1': its action \
                          space is Discrete(2); AutoMBPO needs a flat (1-D) continuous Box"
                    .into(),
            },
        ),
        sample("failure_ack", FailureAck { episode: 12, attempt: 7, alike: 1, run_stopped: true }),
        sample("pbt_report", PbtReport { episode: 2, attempt: 9, epoch: 4, eval_return: 812.5 }),
        sample("pbt_reply_wait", PbtReply::Wait { retry_after_ms: 250 }),
        sample(
            "pbt_reply_go",
            PbtReply::Go {
                epoch: 4,
                action: PbtAction::Exploit { from: 1 },
                knobs: PbtKnobs {
                    knobs: Knobs::with(&[(Knob::Ratio, 0.1), (Knob::Policy, 12.0), (Knob::Rollout, 3.0)]),
                    model_train_every: 250,
                },
            },
        ),
        sample(
            "snapshot_request_put",
            SnapshotRequest::Put {
                attempt: 9,
                chunk: SnapshotChunk {
                    id: SnapshotId { episode: 1, epoch: 4 },
                    index: 1,
                    chunks: 3,
                    size: 9,
                    crc32: 0xdead_beef,
                    data: Bytes(vec![1, 2, 3]),
                },
            },
        ),
        sample("snapshot_request_get", SnapshotRequest::Get { id: SnapshotId { episode: 1, epoch: 4 }, index: 2 }),
        sample("snapshot_request_latest", SnapshotRequest::Latest { episode: 1 }),
        sample("snapshot_reply_stored", SnapshotReply::Stored { complete: true }),
        sample("snapshot_reply_missing", SnapshotReply::Missing),
        sample("snapshot_reply_found", SnapshotReply::Found { id: SnapshotId { episode: 1, epoch: 4 }, chunks: 3 }),
        sample(
            "env_make_request",
            EnvMakeRequest { client: "node7-w0".into(), env: "HopperBullet".into(), seed: Some(7) },
        ),
        sample("env_make_request_unseeded", EnvMakeRequest { client: "w".into(), env: "Hopper".into(), seed: None }),
        sample(
            "env_make_reply",
            EnvMakeReply {
                handle: 3,
                env: "Hopper".into(),
                obs_dim: 11,
                act_dim: 3,
                act_low: F32s(vec![-1.0; 3]),
                act_high: F32s(vec![1.0; 3]),
                max_episode_steps: 1000,
            },
        ),
        sample("env_reset_request", EnvResetRequest { handle: 3, seed: Some(123) }),
        sample("env_reset_reply", EnvResetReply { handle: 3, obs: F32s(vec![1.25, 0.0, -0.5]) }),
        sample("env_step_request", EnvStepRequest { handle: 3, action: F32s(vec![0.5, -1.0, 0.0]) }),
        sample("env_step_reply", step_reply()),
        sample(
            "env_step_many_request",
            EnvStepManyRequest {
                steps: vec![
                    EnvStepRequest { handle: 3, action: F32s(vec![0.5]) },
                    EnvStepRequest { handle: 4, action: F32s(vec![-0.5]) },
                ],
            },
        ),
        sample(
            "env_step_many_reply",
            EnvStepManyReply {
                results: vec![
                    StepResult::Ok(step_reply()),
                    StepResult::Err(ErrorReply { code: ErrorCode::UnknownHandle, message: "no env 4".into() }),
                ],
            },
        ),
        sample("env_close_request", EnvCloseRequest { handle: 3 }),
        sample("env_close_reply", EnvCloseReply { handle: 3 }),
        sample("env_status_request", EnvStatusRequest {}),
        sample(
            "env_status_reply",
            EnvStatusReply {
                server: "envs-a".into(),
                envs_open: 4,
                max_envs: 64,
                steps_network: 1 << 33,
                steps_local: 12_345,
            },
        ),
    ]
}
