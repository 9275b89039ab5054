//! Every message of the data flow in docs/ARCHITECTURE.md §2, as serde types.
//!
//! The byte layout is specified in `proto/WIRE.md`; [`crate::codec`] frames
//! these bodies. Numeric arrays are [`F32s`]: contiguous little-endian `f32`.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::config::{Knobs, RunConfig};

mod inline_knobs;

/// A numeric array on the wire: `u64` byte length, then raw little-endian `f32`s.
///
/// In human-readable formats (the golden index, metrics) it is a plain number array.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct F32s(pub Vec<f32>);

impl F32s {
    pub fn as_slice(&self) -> &[f32] {
        &self.0
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl From<Vec<f32>> for F32s {
    fn from(values: Vec<f32>) -> Self {
        F32s(values)
    }
}

impl Serialize for F32s {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        if serializer.is_human_readable() {
            return self.0.serialize(serializer);
        }
        let mut bytes = Vec::with_capacity(self.0.len() * 4);
        for value in &self.0 {
            bytes.extend_from_slice(&value.to_le_bytes());
        }
        serializer.serialize_bytes(&bytes)
    }
}

impl<'de> Deserialize<'de> for F32s {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        if deserializer.is_human_readable() {
            return Vec::<f32>::deserialize(deserializer).map(F32s);
        }
        struct BytesVisitor;
        impl<'de> serde::de::Visitor<'de> for BytesVisitor {
            type Value = F32s;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("little-endian f32 bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, bytes: &[u8]) -> Result<F32s, E> {
                if !bytes.len().is_multiple_of(4) {
                    return Err(E::custom(format!("f32 array of {} bytes is not a multiple of 4", bytes.len())));
                }
                Ok(F32s(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, bytes: Vec<u8>) -> Result<F32s, E> {
                self.visit_bytes(&bytes)
            }
        }
        deserializer.deserialize_bytes(BytesVisitor)
    }
}

/// Opaque bytes on the wire: `u64` length, then the bytes (a snapshot chunk).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Bytes(pub Vec<u8>);

impl Serialize for Bytes {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        if serializer.is_human_readable() {
            return self.0.serialize(serializer);
        }
        serializer.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        if deserializer.is_human_readable() {
            return Vec::<u8>::deserialize(deserializer).map(Bytes);
        }
        struct BytesVisitor;
        impl<'de> serde::de::Visitor<'de> for BytesVisitor {
            type Value = Bytes;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, bytes: &[u8]) -> Result<Bytes, E> {
                Ok(Bytes(bytes.to_vec()))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, bytes: Vec<u8>) -> Result<Bytes, E> {
                Ok(Bytes(bytes))
            }
        }
        deserializer.deserialize_bytes(BytesVisitor)
    }
}

/// Why a request failed. The index is the wire value (WIRE.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ErrorCode {
    Malformed,
    VersionMismatch,
    WrongKind,
    TooLarge,
    UnknownEnv,
    UnknownHandle,
    BadAction,
    Full,
    Closed,
    NeedsReset,
    InvalidArgument,
    Internal,
    NotAssigned,
    Unavailable,
}

/// The reply to any request that could not be served.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub code: ErrorCode,
    pub message: String,
}

impl std::fmt::Display for ErrorReply {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}: {}", self.code, self.message)
    }
}

// ---- learner: assignments -------------------------------------------------

/// What a hyper-episode is run for (docs/ARCHITECTURE.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RunMode {
    /// Controller actions; the trajectory trains the controller.
    Train,
    /// Controller actions over the long evaluation run.
    Eval,
    /// Plain MBPO schedule of the preset (baseline curves, comparisons).
    Fixed,
    /// A member of a population-based training run: fixed knobs between epochs, exchanged
    /// with the learner after each.
    Pbt,
}

/// A worker slot asking for work.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AssignRequest {
    pub worker: String,
    pub slot: u32,
}

/// One hyper-episode to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    pub run: String,
    pub episode: u64,
    /// Nonce of this attempt: a re-assigned episode gets a new one.
    pub attempt: u64,
    pub mode: RunMode,
    pub seed: u64,
    /// ε-greedy exploration rate the learner applies to this episode's actions.
    pub epsilon: f32,
    /// Epochs to run (n_epochs for train/fixed, eval_epochs for eval).
    pub n_epochs: u32,
    pub config: RunConfig,
    /// Plain-MBPO mean return per epoch (empty in fixed mode).
    pub baseline: F32s,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum AssignReply {
    Assigned(Box<Assignment>),
    /// Nothing to hand out now (stage full, PPO update running).
    Wait {
        retry_after_ms: u32,
    },
    /// The run is over: the worker exits.
    Finished,
}

// ---- learner: hyper-actions -----------------------------------------------

/// Hyper-state of one hyper-step: one state vector per controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActRequest {
    pub episode: u64,
    pub attempt: u64,
    pub hyper_step: u32,
    pub states: Vec<F32s>,
}

/// One controller's decision: an action index per head and each head's log-prob of it (PPO
/// clips a ratio per head, as the authors' `controller.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerAction {
    pub heads: Vec<u32>,
    pub logps: Vec<f32>,
}

impl ControllerAction {
    /// The joint log-prob of the action (the heads are independent given the state).
    pub fn logp(&self) -> f32 {
        self.logps.iter().sum()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActReply {
    pub actions: Vec<ControllerAction>,
    pub policy_version: u64,
}

// ---- learner: trajectories ------------------------------------------------

/// One hyper-step as the worker lived it. On the wire the knobs' fields stand among its own,
/// after `reward` (`messages/inline_knobs.rs`).
#[derive(Debug, Clone, PartialEq)]
pub struct HyperStep {
    pub epoch: u32,
    /// Real environment steps taken when this hyper-step began.
    pub env_steps: u64,
    pub states: Vec<F32s>,
    pub actions: Vec<ControllerAction>,
    /// False when the learner did not answer and the previous values were kept.
    pub answered: bool,
    pub policy_version: u64,
    pub reward: f32,
    /// Hyperparameters in force after the action was applied.
    pub knobs: Knobs,
    pub model_trained: bool,
}

/// A finished (or, after SIGTERM, incomplete) hyper-episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub run: String,
    pub episode: u64,
    pub attempt: u64,
    pub worker: String,
    pub mode: RunMode,
    pub env: String,
    pub seed: u64,
    /// False when the run was stopped before its last epoch.
    pub complete: bool,
    pub steps: Vec<HyperStep>,
    /// Deterministic evaluation return at the end of each epoch.
    pub epoch_returns: F32s,
    /// Env-server failures survived (env re-made on another server).
    pub env_failovers: u32,
    /// Model error ‖ŝ′ − s′‖ on the freshest τ real transitions at each epoch's start
    /// (the paper's Appendix B histogram).
    pub model_errors: F32s,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubmitRequest {
    pub trajectory: Trajectory,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SubmitStatus {
    /// Persisted and counted.
    Accepted,
    /// Already counted earlier (a retried submit whose ack was lost).
    Duplicate,
    /// The attempt was superseded (re-assigned): acknowledged so the worker stops retrying, not
    /// counted, and not stored (unless it raced a counted submission of the same episode).
    Stale,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubmitAck {
    pub episode: u64,
    pub attempt: u64,
    pub status: SubmitStatus,
}

// ---- learner: failed episodes ---------------------------------------------

/// A worker slot's report that the episode it ran failed (docs/ARCHITECTURE.md §2): sent before
/// the slot asks for another, so the learner can tell a failure that repeats itself from one
/// that does not, and stop the run on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailureReport {
    pub episode: u64,
    pub attempt: u64,
    /// The worker and slot, as in the slot's `AssignRequest`.
    pub worker: String,
    pub slot: u32,
    /// No attempt can succeed: an env server refused to make the run's env (`UnknownEnv`,
    /// `InvalidArgument`), and every server of a run serves the same envs.
    pub fatal: bool,
    /// The error that ended the episode, the env server's own message included.
    pub message: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailureAck {
    pub episode: u64,
    pub attempt: u64,
    /// Failures of this episode with this very message so far, this one included.
    pub alike: u32,
    /// The failure stopped the run: the learner hands out nothing more.
    pub run_stopped: bool,
}

// ---- learner: population-based training ---------------------------------

/// The hyperparameters of one PBT member. On the wire, and in the population's state file, the
/// knobs' fields stand first, as its own (`messages/inline_knobs.rs`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PbtKnobs {
    pub knobs: Knobs,
    /// Real steps between model trainings.
    pub model_train_every: u32,
}

/// A member (its episode) at the end of an epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PbtReport {
    pub episode: u64,
    pub attempt: u64,
    pub epoch: u32,
    pub eval_return: f32,
}

/// What a member does after an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PbtAction {
    /// Go on unchanged.
    Continue,
    /// Store a snapshot of this epoch (a member copies it, or it is a checkpoint), then go on.
    Upload,
    /// Load member `from`'s snapshot of this epoch and take its knobs.
    Exploit { from: u64 },
    /// Keep the networks and buffers; the knobs were re-drawn.
    Explore,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum PbtReply {
    /// Not every member has finished this epoch yet.
    Wait { retry_after_ms: u32 },
    /// The decision for `epoch`, with the knobs for the next one.
    Go { epoch: u32, action: PbtAction, knobs: PbtKnobs },
}

/// A worker's full MBPO state after `epoch` of member `episode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct SnapshotId {
    pub episode: u64,
    pub epoch: u32,
}

/// The `crc32` of a [`SnapshotChunk`]: CRC-32 (IEEE) of the whole snapshot, computed by the
/// worker that uploads and checked by the learner that stores it (and the other way round).
pub fn snapshot_checksum(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// One piece of a snapshot; `crc32` covers the whole snapshot, `size` bytes in `chunks` pieces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnapshotChunk {
    pub id: SnapshotId,
    pub index: u32,
    pub chunks: u32,
    pub size: u64,
    pub crc32: u32,
    pub data: Bytes,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SnapshotRequest {
    /// Store a chunk (from the member's running attempt).
    Put { attempt: u64, chunk: SnapshotChunk },
    /// Fetch chunk `index` of a snapshot.
    Get { id: SnapshotId, index: u32 },
    /// The newest complete snapshot of a member, to resume a re-assigned episode from.
    Latest { episode: u64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SnapshotReply {
    /// A chunk was stored; `complete` once every chunk is in and the checksum matched.
    Stored {
        complete: bool,
    },
    Chunk(SnapshotChunk),
    /// No such (complete) snapshot yet.
    Missing,
    /// The newest complete snapshot of the member asked about.
    Found {
        id: SnapshotId,
        chunks: u32,
    },
}

// ---- env servers ----------------------------------------------------------

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvMakeRequest {
    pub client: String,
    pub env: String,
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvMakeReply {
    pub handle: u64,
    pub env: String,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub act_low: F32s,
    pub act_high: F32s,
    pub max_episode_steps: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvResetRequest {
    pub handle: u64,
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvResetReply {
    pub handle: u64,
    pub obs: F32s,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStepRequest {
    pub handle: u64,
    pub action: F32s,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStepReply {
    pub handle: u64,
    pub obs: F32s,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStepManyRequest {
    pub steps: Vec<EnvStepRequest>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum StepResult {
    Ok(EnvStepReply),
    Err(ErrorReply),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStepManyReply {
    pub results: Vec<StepResult>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvCloseRequest {
    pub handle: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvCloseReply {
    pub handle: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStatusRequest {}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStatusReply {
    pub server: String,
    pub envs_open: u32,
    pub max_envs: u32,
    /// Env steps served since the server started (a step-many counts its stepped items) that
    /// came in on its network session, through a router or from peers.
    pub steps_network: u64,
    /// Those that came in on its router-free `--local-listen` session.
    pub steps_local: u64,
}
