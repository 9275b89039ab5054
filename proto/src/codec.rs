//! The one place that knows how bodies become bytes (WIRE.md).
//!
//! A frame is `u16 version | u16 kind | bincode body` (fixed-width little-endian
//! integers). Moving to another bincode-compatible crate touches only this file.
//!
//! The version is its kind's family's: the env protocol's frames (the env server's messages and
//! `ErrorReply`), which the Python env server speaks too, or the run's (learner and workers),
//! which only the Rust processes decode. So a change to a run message (a knob added to the knob
//! table) moves the run frames' version and leaves every env server compatible.

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::DecodeError;
use crate::messages::*;

/// Version of the env protocol's frames, written into and required of each (`codec.py`'s
/// `FORMAT_VERSION`).
pub const ENV_FORMAT_VERSION: u16 = 2;
/// Version of the run's frames. Their bodies carry the knobs in the knob table's layout, so a
/// new layout there (`knob::inline::LAYOUTS`) moves it.
pub const RUN_FORMAT_VERSION: u16 = 2 + (crate::config::knob::inline::LAYOUTS.len() - 1) as u16;
/// Frames larger than this are refused unless a caller sets its own limit.
pub const DEFAULT_MAX_PAYLOAD: usize = 16 << 20;
const HEADER_LEN: usize = 4;

/// A type that travels as a frame.
pub trait Message: Serialize + DeserializeOwned {
    /// Wire kind (WIRE.md table).
    const KIND: u16;
    /// Name used in errors and the golden index.
    const NAME: &'static str;
    /// Its family's format version ([`ENV_FORMAT_VERSION`] or [`RUN_FORMAT_VERSION`]).
    const VERSION: u16;
}

macro_rules! messages {
    ($($ty:ty => $kind:literal, $name:literal, $version:ident;)*) => {
        $(impl Message for $ty {
            const KIND: u16 = $kind;
            const NAME: &'static str = $name;
            const VERSION: u16 = $version;
        })*
        /// `(kind, name)` of every message type.
        pub const KINDS: &[(u16, &str)] = &[$(($kind, $name)),*];

        /// The format version a frame of `kind` must carry; `None` for a kind no message has.
        pub fn version_of(kind: u16) -> Option<u16> {
            match kind {
                $($kind => Some($version),)*
                _ => None,
            }
        }
    };
}

messages! {
    ErrorReply => 1, "error_reply", ENV_FORMAT_VERSION;
    AssignRequest => 10, "assign_request", RUN_FORMAT_VERSION;
    AssignReply => 11, "assign_reply", RUN_FORMAT_VERSION;
    ActRequest => 12, "act_request", RUN_FORMAT_VERSION;
    ActReply => 13, "act_reply", RUN_FORMAT_VERSION;
    SubmitRequest => 14, "submit_request", RUN_FORMAT_VERSION;
    SubmitAck => 15, "submit_ack", RUN_FORMAT_VERSION;
    FailureReport => 16, "failure_report", RUN_FORMAT_VERSION;
    FailureAck => 17, "failure_ack", RUN_FORMAT_VERSION;
    EnvMakeRequest => 20, "env_make_request", ENV_FORMAT_VERSION;
    EnvMakeReply => 21, "env_make_reply", ENV_FORMAT_VERSION;
    EnvResetRequest => 22, "env_reset_request", ENV_FORMAT_VERSION;
    EnvResetReply => 23, "env_reset_reply", ENV_FORMAT_VERSION;
    EnvStepRequest => 24, "env_step_request", ENV_FORMAT_VERSION;
    EnvStepReply => 25, "env_step_reply", ENV_FORMAT_VERSION;
    EnvStepManyRequest => 26, "env_step_many_request", ENV_FORMAT_VERSION;
    EnvStepManyReply => 27, "env_step_many_reply", ENV_FORMAT_VERSION;
    EnvCloseRequest => 28, "env_close_request", ENV_FORMAT_VERSION;
    EnvCloseReply => 29, "env_close_reply", ENV_FORMAT_VERSION;
    EnvStatusRequest => 30, "env_status_request", ENV_FORMAT_VERSION;
    EnvStatusReply => 31, "env_status_reply", ENV_FORMAT_VERSION;
    PbtReport => 40, "pbt_report", RUN_FORMAT_VERSION;
    PbtReply => 41, "pbt_reply", RUN_FORMAT_VERSION;
    SnapshotRequest => 42, "snapshot_request", RUN_FORMAT_VERSION;
    SnapshotReply => 43, "snapshot_reply", RUN_FORMAT_VERSION;
}

fn body_config() -> bincode::config::Configuration<bincode::config::LittleEndian, bincode::config::Fixint> {
    bincode::config::standard().with_fixed_int_encoding().with_little_endian()
}

/// Encodes `message` as a frame.
pub fn encode<M: Message>(message: &M) -> Vec<u8> {
    let mut frame = Vec::with_capacity(64);
    frame.extend_from_slice(&M::VERSION.to_le_bytes());
    frame.extend_from_slice(&M::KIND.to_le_bytes());
    // Writing into a Vec cannot fail for these types: every sequence has a known
    // length and there are no maps.
    bincode::serde::encode_into_std_write(message, &mut frame, body_config()).expect("proto messages always serialise");
    frame
}

/// The kind of a frame read as an `M` (or an [`ErrorReply`]), after checking its version: its
/// kind's family's, or for a kind no message has, `M`'s (the version comes first, as ever).
fn peek_kind<M: Message>(bytes: &[u8]) -> Result<u16, DecodeError> {
    if bytes.len() < HEADER_LEN {
        return Err(DecodeError::Truncated { len: bytes.len() });
    }
    let version = u16::from_le_bytes([bytes[0], bytes[1]]);
    let kind = u16::from_le_bytes([bytes[2], bytes[3]]);
    let expected = version_of(kind).unwrap_or(M::VERSION);
    if version != expected {
        return Err(DecodeError::VersionMismatch { found: version, expected });
    }
    Ok(kind)
}

/// Decodes a frame of type `M` under [`DEFAULT_MAX_PAYLOAD`].
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    decode_with_limit(bytes, DEFAULT_MAX_PAYLOAD)
}

/// Decodes a frame of type `M`, refusing frames longer than `limit` bytes.
pub fn decode_with_limit<M: Message>(bytes: &[u8], limit: usize) -> Result<M, DecodeError> {
    if bytes.len() > limit {
        return Err(DecodeError::TooLarge { len: bytes.len(), limit });
    }
    let kind = peek_kind::<M>(bytes)?;
    if kind != M::KIND {
        return Err(DecodeError::WrongKind { expected: M::NAME, found: kind });
    }
    decode_body(&bytes[HEADER_LEN..])
}

/// Decodes a reply that is either `M` or an [`ErrorReply`].
pub fn decode_reply<M: Message>(bytes: &[u8]) -> Result<Result<M, ErrorReply>, DecodeError> {
    if bytes.len() > DEFAULT_MAX_PAYLOAD {
        return Err(DecodeError::TooLarge { len: bytes.len(), limit: DEFAULT_MAX_PAYLOAD });
    }
    match peek_kind::<M>(bytes)? {
        kind if kind == M::KIND => decode_body(&bytes[HEADER_LEN..]).map(Ok),
        kind if kind == ErrorReply::KIND => decode_body(&bytes[HEADER_LEN..]).map(Err),
        found => Err(DecodeError::WrongKind { expected: M::NAME, found }),
    }
}

/// Encodes a value carried inside messages as opaque bytes (a worker snapshot) the way frame
/// bodies are encoded, without a header.
pub fn encode_blob<T: Serialize>(value: &T) -> Vec<u8> {
    bincode::serde::encode_to_vec(value, body_config()).expect("blobs always serialise")
}

/// Decodes what [`encode_blob`] wrote; `name` names the type in errors.
pub fn decode_blob<T: DeserializeOwned>(bytes: &[u8], name: &'static str) -> Result<T, DecodeError> {
    decode_value(bytes, name)
}

fn decode_body<M: Message>(body: &[u8]) -> Result<M, DecodeError> {
    decode_value(body, M::NAME)
}

fn decode_value<M: DeserializeOwned>(body: &[u8], name: &'static str) -> Result<M, DecodeError> {
    let malformed = |reason: String| DecodeError::Malformed { kind: name, reason };
    // bincode allocates what a length prefix claims, bounded only by its limit,
    // which must be a constant: take the smallest class that fits the input so a
    // forged length can never claim more than 16× the bytes actually received.
    macro_rules! decode_limited {
        ($($limit:literal),*) => {{
            let len = body.len();
            $(if len <= $limit / 16 {
                bincode::serde::decode_from_slice::<M, _>(body, body_config().with_limit::<$limit>())
            } else)* {
                bincode::serde::decode_from_slice::<M, _>(body, body_config().with_limit::<{ 1 << 34 }>())
            }
        }};
    }
    let (message, used) =
        decode_limited!(65536, 1048576, 16777216, 268435456, 4294967296).map_err(|e| malformed(e.to_string()))?;
    if used != body.len() {
        return Err(malformed(format!("{} trailing bytes", body.len() - used)));
    }
    Ok(message)
}

/// An [`ErrorReply`] frame for a decode failure, for servers to send back.
pub fn error_for(err: &DecodeError) -> ErrorReply {
    let code = match err {
        DecodeError::Truncated { .. } | DecodeError::Malformed { .. } => ErrorCode::Malformed,
        DecodeError::VersionMismatch { .. } => ErrorCode::VersionMismatch,
        DecodeError::WrongKind { .. } => ErrorCode::WrongKind,
        DecodeError::TooLarge { .. } => ErrorCode::TooLarge,
    };
    ErrorReply { code, message: err.to_string() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_are_contiguous_little_endian() {
        let frame = encode(&EnvResetReply { handle: 7, obs: F32s(vec![1.0, -2.5]) });
        assert_eq!(&frame[..2], &ENV_FORMAT_VERSION.to_le_bytes());
        assert_eq!(&frame[2..4], &[23, 0]);
        assert_eq!(&frame[4..12], &7u64.to_le_bytes());
        assert_eq!(&frame[12..20], &8u64.to_le_bytes());
        assert_eq!(&frame[20..24], &1.0f32.to_le_bytes());
        assert_eq!(&frame[24..28], &(-2.5f32).to_le_bytes());
        assert_eq!(frame.len(), 28);
    }

    #[test]
    fn a_frame_carries_its_familys_version() {
        assert_eq!(&encode(&EnvCloseRequest { handle: 1 })[..2], &ENV_FORMAT_VERSION.to_le_bytes());
        assert_eq!(
            &encode(&ErrorReply { code: ErrorCode::Internal, message: String::new() })[..2],
            &ENV_FORMAT_VERSION.to_le_bytes()
        );
        assert_eq!(&encode(&AssignRequest { worker: "w".into(), slot: 0 })[..2], &RUN_FORMAT_VERSION.to_le_bytes());
        assert_eq!(version_of(PbtReply::KIND), Some(RUN_FORMAT_VERSION));
        assert_eq!(version_of(EnvStepManyReply::KIND), Some(ENV_FORMAT_VERSION));
        assert_eq!(version_of(99), None);
        // The run's version moves with the knobs' layout alone: 2 for the layout of β, G and k.
        assert_eq!(RUN_FORMAT_VERSION, 2 + (crate::config::knob::inline::LAYOUTS.len() as u16 - 1));
        let mut run = encode(&AssignRequest { worker: "w".into(), slot: 0 });
        run[..2].copy_from_slice(&(RUN_FORMAT_VERSION + 1).to_le_bytes());
        let refused = decode::<AssignRequest>(&run);
        assert!(
            matches!(refused, Err(DecodeError::VersionMismatch { expected, .. }) if expected == RUN_FORMAT_VERSION)
        );
    }

    #[test]
    fn wrong_version_and_kind_are_typed() {
        let mut frame = encode(&EnvCloseRequest { handle: 1 });
        assert!(matches!(decode::<EnvResetRequest>(&frame), Err(DecodeError::WrongKind { found: 28, .. })));
        frame[0] = 9;
        assert!(matches!(decode::<EnvCloseRequest>(&frame), Err(DecodeError::VersionMismatch { found: 9, .. })));
    }

    #[test]
    fn trailing_bytes_and_odd_array_lengths_are_malformed() {
        let mut frame = encode(&EnvCloseRequest { handle: 1 });
        frame.push(0);
        assert!(matches!(decode::<EnvCloseRequest>(&frame), Err(DecodeError::Malformed { .. })));
        let mut frame = encode(&EnvStepRequest { handle: 1, action: F32s(vec![0.5]) });
        frame[12] = 3;
        frame.truncate(frame.len() - 1);
        assert!(matches!(decode::<EnvStepRequest>(&frame), Err(DecodeError::Malformed { .. })));
    }

    #[test]
    fn oversized_frames_are_refused_before_decoding() {
        let frame = encode(&EnvStepRequest { handle: 1, action: F32s(vec![0.0; 64]) });
        assert!(matches!(
            decode_with_limit::<EnvStepRequest>(&frame, 100),
            Err(DecodeError::TooLarge { limit: 100, .. })
        ));
    }

    #[test]
    fn huge_claimed_lengths_do_not_allocate_or_panic() {
        let mut frame = encode(&EnvStepManyRequest { steps: vec![] });
        frame[4..12].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(decode::<EnvStepManyRequest>(&frame), Err(DecodeError::Malformed { .. })));
    }

    #[test]
    fn error_replies_decode_as_errors() {
        let frame = encode(&ErrorReply { code: ErrorCode::Full, message: "no room".into() });
        let reply = decode_reply::<EnvMakeReply>(&frame).unwrap();
        assert_eq!(reply.unwrap_err().code, ErrorCode::Full);
    }
}
