//! Reply helpers: answering a query with a frame or an error, and reading its payload within
//! the size limit.

use autombpo_proto::codec::{self, decode_with_limit, error_for};
use autombpo_proto::*;
use tracing::warn;
use zenoh::query::Query;
use zenoh::Wait;

pub(super) fn reply_frame(query: &Query, frame: Vec<u8>) {
    if let Err(e) = query.reply(query.key_expr().clone(), frame).wait() {
        warn!(error = %e, "reply failed");
    }
}

pub(super) fn reply_error(query: &Query, code: ErrorCode, message: String) {
    warn!(key = %query.key_expr(), ?code, %message, "request refused");
    reply_frame(query, codec::encode(&ErrorReply { code, message }));
}

/// The query's payload, or `None` (the query answered `TooLarge`) when it is over `max_payload`
/// bytes.
pub(super) fn payload_of(max_payload: usize, query: &Query) -> Option<Vec<u8>> {
    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    if bytes.len() > max_payload {
        reply_error(query, ErrorCode::TooLarge, format!("{} bytes over the {max_payload} limit", bytes.len()));
        return None;
    }
    Some(bytes)
}

pub(super) fn decode_query<M: Message>(max_payload: usize, query: &Query) -> Option<M> {
    decode_payload(max_payload, query, &payload_of(max_payload, query)?)
}

/// Decodes `bytes`, answering the query with the decode error when it fails.
pub(super) fn decode_payload<M: Message>(max_payload: usize, query: &Query, bytes: &[u8]) -> Option<M> {
    match decode_with_limit::<M>(bytes, max_payload) {
        Ok(message) => Some(message),
        Err(e) => {
            let reply = error_for(&e);
            reply_error(query, reply.code, reply.message);
            None
        }
    }
}
