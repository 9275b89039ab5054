//! Reply helpers: answering a query with a frame or an error, and reading its payload within
//! the size limit.

use autombpo_proto::codec::{self, decode_with_limit, error_for};
use autombpo_proto::*;
use tracing::warn;
use zenoh::query::Query;
use zenoh::Wait;

use super::Ctx;

pub(super) fn reply_frame(query: &Query, frame: Vec<u8>) {
    if let Err(e) = query.reply(query.key_expr().clone(), frame).wait() {
        warn!(error = %e, "reply failed");
    }
}

pub(super) fn reply_error(query: &Query, code: ErrorCode, message: String) {
    warn!(key = %query.key_expr(), ?code, %message, "request refused");
    reply_frame(query, codec::encode(&ErrorReply { code, message }));
}

pub(super) fn payload_of(ctx: &Ctx, query: &Query) -> Option<Vec<u8>> {
    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    if bytes.len() > ctx.settings.max_payload {
        reply_error(
            query,
            ErrorCode::TooLarge,
            format!("{} bytes over the {} limit", bytes.len(), ctx.settings.max_payload),
        );
        return None;
    }
    Some(bytes)
}

pub(super) fn decode_query<M: Message>(ctx: &Ctx, query: &Query) -> Option<M> {
    decode_payload(ctx, query, &payload_of(ctx, query)?)
}

/// Decodes `bytes`, answering the query with the decode error when it fails.
pub(super) fn decode_payload<M: Message>(ctx: &Ctx, query: &Query, bytes: &[u8]) -> Option<M> {
    match decode_with_limit::<M>(bytes, ctx.settings.max_payload) {
        Ok(message) => Some(message),
        Err(e) => {
            let reply = error_for(&e);
            reply_error(query, reply.code, reply.message);
            None
        }
    }
}
