//! The learner's typed errors.

use std::path::{Path, PathBuf};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    #[error(transparent)]
    Config(#[from] autombpo_proto::ConfigError),
    #[error(transparent)]
    Key(#[from] autombpo_proto::keys::KeyError),
    #[error(transparent)]
    Decode(#[from] autombpo_proto::DecodeError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("corrupt run dir: {0}")]
    Corrupt(String),
    #[error("bad hyper-state: {0}")]
    BadState(String),
    #[error(
        "no baseline curve at {path}: make one with `autombpo-learner baseline --preset {preset} --run-dir {dir}` \
         (or pass --baseline FILE)"
    )]
    MissingBaseline { path: PathBuf, preset: String, dir: PathBuf },
    #[error(
        "{dir} already holds a run (state.json): continue it with --resume, or start over in it with --force \
         (its trajectories, stages and checkpoints are overwritten), or choose a new --run-dir"
    )]
    RunExists { dir: PathBuf },
    #[error("could not serialise {what}: {message}")]
    Serialize { what: &'static str, message: String },
    #[error("the run stopped: {0}")]
    RunFailed(crate::failure::RunFailure),
    #[error("{0}")]
    Usage(String),
}

impl Error {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io { path: path.to_path_buf(), source }
    }

    pub fn serialize(what: &'static str, err: impl std::fmt::Display) -> Self {
        Error::Serialize { what, message: err.to_string() }
    }

    pub fn zenoh(err: impl std::fmt::Display) -> Self {
        Error::Zenoh(err.to_string())
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
