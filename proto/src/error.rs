//! The crate's typed errors.

use thiserror::Error;

/// A frame that could not be decoded. Never a panic: every byte string maps
/// to a value or to one of these.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("frame of {len} bytes is shorter than the 4-byte header")]
    Truncated { len: usize },
    #[error("format version {found} is not supported (this peer speaks {expected})")]
    VersionMismatch { found: u16, expected: u16 },
    #[error("expected a {expected} message, got kind {found}")]
    WrongKind { expected: &'static str, found: u16 },
    #[error("payload of {len} bytes exceeds the limit of {limit} bytes")]
    TooLarge { len: usize, limit: usize },
    #[error("malformed {kind} body: {reason}")]
    Malformed { kind: &'static str, reason: String },
}

/// A configuration that cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// `known` lists the presets there are, as `config::PRESETS` names them.
    #[error("unknown preset `{name}` (known: {known})")]
    UnknownPreset { name: String, known: String },
    #[error("invalid config field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    #[error("config override: {0}")]
    Override(String),
    #[error("config TOML: {0}")]
    Toml(String),
    /// A Zenoh config file or flag that Zenoh refuses.
    #[error("zenoh config {0}")]
    Zenoh(String),
}

/// Result of config operations.
pub type Result<T, E = ConfigError> = std::result::Result<T, E>;
