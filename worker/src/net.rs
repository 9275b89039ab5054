//! Blocking query/reply over Zenoh with typed outcomes.
//!
//! The MBPO loop is synchronous (libtorch on the calling thread), so the
//! worker talks to Zenoh through its blocking API.

use std::marker::PhantomData;
use std::time::{Duration, Instant};

use autombpo_proto::codec::{self, Message};
use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::ErrorReply;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

/// Why a query produced no usable reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// The query ended without a reply: its timeout passed, or (`waited` well below `timeout`)
    /// no queryable answered it, as when the server behind the key has just gone.
    #[error("no reply on {key} after {waited:.1?} (timeout {timeout:?})")]
    NoReply { key: String, waited: Duration, timeout: Duration },
    #[error("zenoh on {key}: {message}")]
    Zenoh { key: String, message: String },
    #[error("undecodable reply on {key}: {message}")]
    Decode { key: String, message: String },
    #[error("{key} refused: {reply}")]
    Refused { key: String, reply: ErrorReply },
}

impl QueryError {
    /// An error reply (the peer is alive and answered).
    pub fn refusal(&self) -> Option<&ErrorReply> {
        match self {
            QueryError::Refused { reply, .. } => Some(reply),
            _ => None,
        }
    }
}

/// A query on the wire whose reply has not been read yet: several can be in
/// flight at once, so a caller with many envs on one server pays one round
/// trip instead of one per env.
pub struct Pending<R> {
    key: String,
    sent: Instant,
    timeout: Duration,
    replies: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    reply: PhantomData<fn() -> R>,
}

/// How long a wait polls for its reply before blocking. A blocked thread lets its CPU go idle,
/// and on a virtual machine an idle vCPU halts: waking it for the reply took 100–300 µs on the
/// development VM, more than an env step. Polling (yielding the CPU between polls) keeps the
/// vCPU running through the short waits of env steps: step-many of 10 Hopper envs went from
/// 0.48–0.61× to 0.79–0.80× of the in-process loop (`autombpo-bench env`). Longer
/// waits (a learner between stages, timeouts) block as before.
const POLL_BEFORE_BLOCKING: Duration = Duration::from_millis(2);

/// The next reply: polled for [`POLL_BEFORE_BLOCKING`], then waited for.
fn poll_then_block<T>(replies: &zenoh::handlers::FifoChannelHandler<T>) -> zenoh::Result<T> {
    let start = Instant::now();
    while start.elapsed() < POLL_BEFORE_BLOCKING {
        if let Some(reply) = replies.try_recv()? {
            return Ok(reply);
        }
        std::thread::yield_now();
    }
    replies.recv()
}

/// Sends `request` to `key` without waiting; [`Pending::wait`] reads the reply.
pub fn send<Q: Message, R: Message>(
    session: &zenoh::Session,
    key: &str,
    request: &Q,
    timeout: Duration,
) -> Result<Pending<R>, QueryError> {
    let sent = Instant::now();
    let replies = session
        .get(key)
        .payload(codec::encode(request))
        // Every key here has one queryable answering once. The default (`Latest`)
        // consolidation holds that reply back until the query is finalised, which
        // costs an extra message and wakeup per query; `None` hands it over as
        // soon as it arrives.
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .wait()
        .map_err(|e| QueryError::Zenoh { key: key.into(), message: e.to_string() })?;
    Ok(Pending { key: key.into(), sent, timeout, replies, reply: PhantomData })
}

impl<R: Message> Pending<R> {
    /// Blocks for the first reply and decodes it as `R` (or its error reply).
    pub fn wait(self) -> Result<R, QueryError> {
        let Pending { key, sent, timeout, replies, .. } = self;
        let reply = match poll_then_block(&replies) {
            Ok(reply) => reply,
            Err(_) => return Err(QueryError::NoReply { key, waited: sent.elapsed(), timeout }),
        };
        let sample = match reply.result() {
            Ok(sample) => sample,
            Err(e) => return Err(QueryError::Zenoh { key, message: format!("{e:?}") }),
        };
        match codec::decode_reply::<R>(&sample.payload().to_bytes()) {
            Ok(Ok(message)) => Ok(message),
            Ok(Err(reply)) => Err(QueryError::Refused { key, reply }),
            Err(e) => Err(QueryError::Decode { key, message: e.to_string() }),
        }
    }
}

/// Sends `request` to `key` and decodes the first reply as `R` (or its error reply).
pub fn query<Q: Message, R: Message>(
    session: &zenoh::Session,
    key: &str,
    request: &Q,
    timeout: Duration,
) -> Result<R, QueryError> {
    send(session, key, request, timeout)?.wait()
}

/// Opens a session from the shared connection arguments.
pub fn open_session(args: &ZenohArgs) -> Result<zenoh::Session, QueryError> {
    let fail = |message: String| QueryError::Zenoh { key: "session".into(), message };
    let config = args.zenoh_config().map_err(|e| fail(e.to_string()))?;
    zenoh::open(config).wait().map_err(|e| fail(e.to_string()))
}

/// A router-free peer session linked only to `endpoints`: env servers on this host, on their
/// `--local-listen` endpoints (loopback or a unix socket). No listener of its own, no scouting,
/// no gossip, so it sees exactly those servers. `None` when there are no endpoints.
pub fn open_local_session(endpoints: &[String]) -> Result<Option<zenoh::Session>, QueryError> {
    if endpoints.is_empty() {
        return Ok(None);
    }
    let fail = |message: String| QueryError::Zenoh { key: "local session".into(), message };
    let mut config = zenoh::Config::default();
    let list = serde_json::to_string(endpoints).map_err(|e| fail(e.to_string()))?;
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", list),
        ("listen/endpoints", "[]".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        config.insert_json5(key, &value).map_err(|e| fail(format!("{key}: {e}")))?;
    }
    zenoh::open(config).wait().map(Some).map_err(|e| fail(e.to_string()))
}
