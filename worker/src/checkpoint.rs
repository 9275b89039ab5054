//! Checkpoints of a run (plain MBPO and PBT members alike): snapshots of the agent travel to
//! and from the learner in checksummed chunks ([`SnapshotLink`]); the learner keeps them in the
//! run directory, so a re-assigned run resumes from its newest one ([`resume`]) instead of from
//! scratch. Plain MBPO stores one every `mbpo.checkpoint_every` epochs, a PBT member when the
//! population tells it to ([`Checkpoints`]). Not in the paper: it keeps long runs alive across
//! lost workers (docs/FAITHFULNESS.md).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use autombpo_proto::{snapshot_checksum, Bytes, SnapshotChunk, SnapshotId, SnapshotReply, SnapshotRequest};
use tracing::{info, warn};

use crate::mbpo::{self, Agent, AgentState, EpochStats};
use crate::net::{query, QueryError};

/// Tries per chunk before a transfer fails.
const CHUNK_TRIES: u32 = 8;
/// Whole downloads tried when the checksum does not match.
const DOWNLOAD_TRIES: u32 = 3;

/// Why a snapshot transfer failed.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    #[error("snapshot {id:?}: {reason}")]
    Corrupt { id: SnapshotId, reason: String },
    #[error("snapshot {id:?} chunk {index}: {source}")]
    Query {
        id: SnapshotId,
        index: u32,
        #[source]
        source: QueryError,
    },
    #[error("snapshot {0:?} did not appear in time")]
    NotStored(SnapshotId),
    #[error("stopped")]
    Stopped,
    #[error("unexpected reply {0}")]
    Unexpected(String),
}

/// The learner's snapshot store, seen from a worker.
pub struct SnapshotLink {
    pub session: zenoh::Session,
    pub key: String,
    pub timeout: Duration,
    pub chunk_bytes: usize,
    pub stop: Arc<AtomicBool>,
}

impl SnapshotLink {
    fn ask(&self, request: &SnapshotRequest, id: SnapshotId, index: u32) -> Result<SnapshotReply, TransferError> {
        let mut wait = Duration::from_millis(100);
        let mut last = None;
        for _ in 0..CHUNK_TRIES {
            if self.stop.load(Ordering::Relaxed) {
                return Err(TransferError::Stopped);
            }
            match query::<_, SnapshotReply>(&self.session, &self.key, request, self.timeout) {
                Ok(reply) => return Ok(reply),
                // A refusal is an answer: retrying the same request gets the same one.
                Err(e @ QueryError::Refused { .. }) => return Err(TransferError::Query { id, index, source: e }),
                Err(e) => {
                    warn!(?id, index, error = %e, "snapshot query failed; retrying");
                    last = Some(e);
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(3));
                }
            }
        }
        Err(TransferError::Query { id, index, source: last.expect("at least one try") })
    }

    /// Stores `bytes` as snapshot `id`, chunk by chunk.
    pub fn upload(&self, id: SnapshotId, attempt: u64, bytes: &[u8]) -> Result<(), TransferError> {
        let crc32 = snapshot_checksum(bytes);
        let pieces: Vec<&[u8]> =
            if bytes.is_empty() { vec![&[]] } else { bytes.chunks(self.chunk_bytes.max(1)).collect() };
        let chunks = pieces.len() as u32;
        for (index, piece) in pieces.into_iter().enumerate() {
            let index = index as u32;
            let chunk =
                SnapshotChunk { id, index, chunks, size: bytes.len() as u64, crc32, data: Bytes(piece.to_vec()) };
            match self.ask(&SnapshotRequest::Put { attempt, chunk }, id, index)? {
                SnapshotReply::Stored { complete } => {
                    if index + 1 == chunks && !complete {
                        return Err(TransferError::Corrupt {
                            id,
                            reason: "the learner did not accept the whole".into(),
                        });
                    }
                }
                other => return Err(TransferError::Unexpected(format!("{other:?}"))),
            }
        }
        Ok(())
    }

    /// Fetches snapshot `id`, waiting up to `wait` for it to be stored; checks size and checksum.
    pub fn download(&self, id: SnapshotId, wait: Duration) -> Result<Vec<u8>, TransferError> {
        let deadline = Instant::now() + wait;
        let mut tries = 0;
        loop {
            let first = match self.ask(&SnapshotRequest::Get { id, index: 0 }, id, 0)? {
                SnapshotReply::Chunk(chunk) => chunk,
                SnapshotReply::Missing if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(250));
                    continue;
                }
                SnapshotReply::Missing => return Err(TransferError::NotStored(id)),
                other => return Err(TransferError::Unexpected(format!("{other:?}"))),
            };
            match self.fetch_rest(first) {
                Ok(bytes) => return Ok(bytes),
                Err(e @ TransferError::Corrupt { .. }) if tries + 1 < DOWNLOAD_TRIES => {
                    tries += 1;
                    warn!(error = %e, tries, "snapshot download corrupt; fetching again");
                }
                Err(e) => return Err(e),
            }
        }
    }

    fn fetch_rest(&self, first: SnapshotChunk) -> Result<Vec<u8>, TransferError> {
        let id = first.id;
        let corrupt = |reason: String| TransferError::Corrupt { id, reason };
        let (chunks, size, crc32) = (first.chunks, first.size, first.crc32);
        if chunks == 0 || first.index != 0 || size > usize::MAX as u64 {
            return Err(corrupt(format!("chunk header: index {} of {chunks}, {size} bytes", first.index)));
        }
        // The announced size is the peer's word: grow towards it rather than trusting it.
        let mut bytes = Vec::with_capacity(size.min(64 << 20) as usize);
        bytes.extend_from_slice(&first.data.0);
        for index in 1..chunks {
            match self.ask(&SnapshotRequest::Get { id, index }, id, index)? {
                SnapshotReply::Chunk(c)
                    if c.index == index && c.chunks == chunks && c.crc32 == crc32 && c.size == size =>
                {
                    bytes.extend_from_slice(&c.data.0)
                }
                SnapshotReply::Chunk(c) => {
                    return Err(corrupt(format!("chunk {index} answered as {} of {}", c.index, c.chunks)))
                }
                SnapshotReply::Missing => return Err(corrupt(format!("chunk {index} vanished"))),
                other => return Err(TransferError::Unexpected(format!("{other:?}"))),
            }
        }
        if bytes.len() as u64 != size {
            return Err(corrupt(format!("{} bytes received, {size} announced", bytes.len())));
        }
        if snapshot_checksum(&bytes) != crc32 {
            return Err(corrupt("checksum mismatch".into()));
        }
        Ok(bytes)
    }

    /// The member's newest stored snapshot, if any.
    pub fn latest(&self, episode: u64) -> Result<Option<SnapshotId>, TransferError> {
        let id = SnapshotId { episode, epoch: 0 };
        match self.ask(&SnapshotRequest::Latest { episode }, id, 0)? {
            SnapshotReply::Found { id, .. } => Ok(Some(id)),
            SnapshotReply::Missing => Ok(None),
            other => Err(TransferError::Unexpected(format!("{other:?}"))),
        }
    }
}

/// Epoch returns so far, kept in a snapshot so that a resumed run hands in its whole curve.
pub fn put_history(state: &mut AgentState, epoch_returns: &[f32]) {
    state.put_words("run.epoch_returns".into(), epoch_returns.iter().map(|r| u64::from(r.to_bits())).collect());
}

pub fn history_of(state: &AgentState) -> Vec<f32> {
    state.words("run.epoch_returns").map(|w| w.iter().map(|&b| f32::from_bits(b as u32)).collect()).unwrap_or_default()
}

/// A run taken up from its snapshot.
pub struct Resumed {
    pub state: AgentState,
    /// Where the run goes on.
    pub start: mbpo::RunStart,
    pub epoch_returns: Vec<f32>,
}

/// Restores `agent` from the newest snapshot the learner keeps of `episode`, if any.
pub fn resume(link: &SnapshotLink, agent: &mut Agent, episode: u64) -> anyhow::Result<Option<Resumed>> {
    let Some(id) = link.latest(episode)? else { return Ok(None) };
    let state = AgentState::from_bytes(&link.download(id, Duration::ZERO)?)?;
    // A snapshot of another run left in the run dir (another seed, another env) is not ours.
    if state.int("agent.seed").ok() != Some(agent.seed() as i64) {
        warn!(?id, "the stored snapshot is of another seed; starting afresh");
        return Ok(None);
    }
    if let Err(e) = agent.restore(&state) {
        warn!(?id, error = %e, "the stored snapshot does not fit this run; starting afresh");
        return Ok(None);
    }
    let epoch_returns = history_of(&state);
    anyhow::ensure!(
        epoch_returns.len() == id.epoch as usize + 1,
        "snapshot {id:?} holds {} epoch returns",
        epoch_returns.len()
    );
    let epoch = id.epoch + 1;
    let env_steps = match state.int("run.env_steps") {
        Ok(steps) => u64::try_from(steps).map_err(|_| anyhow::anyhow!("snapshot {id:?} holds {steps} env steps"))?,
        // Snapshots written before the exploration ended at a path end: exactly the target.
        Err(_) => {
            let m = &agent.config().mbpo;
            m.init_exploration_steps as u64 + epoch as u64 * m.epoch_length as u64
        }
    };
    info!(episode, epoch, env_steps, "resumed from the run's snapshot");
    Ok(Some(Resumed { state, start: mbpo::RunStart { epoch, env_steps }, epoch_returns }))
}

/// Stores a run's snapshots: every `every` epochs (plain MBPO), or when told (PBT).
pub struct Checkpoints {
    link: SnapshotLink,
    episode: u64,
    attempt: u64,
    every: u32,
    history: Vec<f32>,
}

impl Checkpoints {
    /// `history`: the returns of the epochs before this attempt took over.
    pub fn new(link: SnapshotLink, episode: u64, attempt: u64, every: u32, history: Vec<f32>) -> Self {
        Checkpoints { link, episode, attempt, every, history }
    }

    pub fn link(&self) -> &SnapshotLink {
        &self.link
    }

    /// Notes an epoch's return (call once per epoch, before [`Checkpoints::store`]).
    pub fn record(&mut self, eval_return: f64) {
        self.history.push(eval_return as f32);
    }

    /// Whether the periodic snapshot falls after `epoch`.
    pub fn due(&self, epoch: u32) -> bool {
        self.every > 0 && (epoch + 1).is_multiple_of(self.every)
    }

    /// Uploads the agent's state after the epoch of `stats`, with what `put` adds (a PBT
    /// member's knobs). The transitions of the unfinished path are not in it: a resumed run
    /// starts a new path, as it cannot have the env's state either.
    pub fn store(&self, stats: &EpochStats, agent: &Agent, put: impl FnOnce(&mut AgentState)) -> mbpo::Result<()> {
        let epoch = stats.epoch;
        let mut state = agent.snapshot()?;
        put(&mut state);
        put_history(&mut state, &self.history);
        state.put_int("run.env_steps".into(), stats.env_steps as i64);
        let bytes = state.to_bytes();
        let started = Instant::now();
        let id = SnapshotId { episode: self.episode, epoch };
        self.link.upload(id, self.attempt, &bytes).map_err(|e| mbpo::Error::Scheduler(Box::new(e)))?;
        info!(epoch, bytes = bytes.len(), secs = started.elapsed().as_secs_f64(), "snapshot stored");
        Ok(())
    }
}
