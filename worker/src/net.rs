//! Blocking query/reply over Zenoh with typed outcomes.
//!
//! The MBPO loop is synchronous (libtorch on the calling thread), so the
//! worker talks to Zenoh through its blocking API.

use std::time::Duration;

use autombpo_proto::codec::{self, Message};
use autombpo_proto::connect::ZenohArgs;
use autombpo_proto::ErrorReply;
use zenoh::Wait;

/// Why a query produced no usable reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    #[error("no reply on {key} within {timeout:?}")]
    NoReply { key: String, timeout: Duration },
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

/// Sends `request` to `key` and decodes the first reply as `R` (or its error reply).
pub fn query<Q: Message, R: Message>(
    session: &zenoh::Session,
    key: &str,
    request: &Q,
    timeout: Duration,
) -> Result<R, QueryError> {
    let replies = session
        .get(key)
        .payload(codec::encode(request))
        .timeout(timeout)
        .wait()
        .map_err(|e| QueryError::Zenoh { key: key.into(), message: e.to_string() })?;
    let reply = replies.recv().map_err(|_| QueryError::NoReply { key: key.into(), timeout })?;
    let sample = reply.result().map_err(|e| QueryError::Zenoh { key: key.into(), message: format!("{e:?}") })?;
    match codec::decode_reply::<R>(&sample.payload().to_bytes()) {
        Ok(Ok(message)) => Ok(message),
        Ok(Err(reply)) => Err(QueryError::Refused { key: key.into(), reply }),
        Err(e) => Err(QueryError::Decode { key: key.into(), message: e.to_string() }),
    }
}

/// Opens a session from the shared connection arguments.
pub fn open_session(args: &ZenohArgs) -> Result<zenoh::Session, QueryError> {
    let fail = |message: String| QueryError::Zenoh { key: "session".into(), message };
    let mut config = match &args.config_file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| fail(e.to_string()))?,
        None => zenoh::Config::default(),
    };
    for (key, value) in args.config_entries() {
        config.insert_json5(key, &value).map_err(|e| fail(format!("{key}: {e}")))?;
    }
    zenoh::open(config).wait().map_err(|e| fail(e.to_string()))
}
