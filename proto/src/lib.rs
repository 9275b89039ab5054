//! AutoMBPO wire protocol: messages, key expressions, codec and run configuration.
//!
//! No Zenoh runtime and no tensors here, so every process (and the Python env
//! server, through `WIRE.md` and the golden vectors) agrees on one definition.

pub mod codec;
pub mod config;
pub mod connect;
pub mod error;
pub mod keys;
pub mod logs;
pub mod messages;
pub mod metrics;
pub mod usage;

pub use codec::{decode, decode_reply, encode, Message, ENV_FORMAT_VERSION, RUN_FORMAT_VERSION};
pub use config::{Knob, Knobs, RunConfig};
pub use error::{ConfigError, DecodeError};
pub use messages::*;
pub use metrics::MetricsRecord;
