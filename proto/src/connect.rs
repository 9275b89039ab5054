//! Zenoh connection arguments shared by every binary (flattened into each CLI).
//!
//! Kept free of the Zenoh runtime: [`ZenohArgs::config_entries`] yields the
//! `(key, json5)` pairs that each binary inserts into its `zenoh::Config`.

use clap::{Args, ValueEnum};

/// How this process joins Zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ZenohMode {
    Peer,
    Client,
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct ZenohArgs {
    /// Zenoh mode of this process.
    #[arg(long = "zenoh-mode", value_enum, default_value_t = ZenohMode::Peer)]
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long = "connect", short = 'e')]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long = "listen", short = 'l')]
    pub listen: Vec<String>,
    /// A zenoh JSON5 config file, applied before the flags above.
    #[arg(long = "zenoh-config")]
    pub config_file: Option<std::path::PathBuf>,
    /// Enable multicast scouting (off by default: endpoints are explicit).
    #[arg(long)]
    pub scouting: bool,
}

impl ZenohArgs {
    /// Loopback-only arguments, for tests.
    pub fn loopback(mode: ZenohMode, connect: &[String], listen: &[String]) -> Self {
        Self { mode, connect: connect.to_vec(), listen: listen.to_vec(), config_file: None, scouting: false }
    }

    /// `(key, json5 value)` pairs to insert into a zenoh config.
    pub fn config_entries(&self) -> Vec<(&'static str, String)> {
        let list = |items: &[String]| serde_json::to_string(items).unwrap_or_else(|_| "[]".into());
        let mut entries = vec![
            ("mode", format!("\"{}\"", self.mode.as_str())),
            ("scouting/multicast/enabled", self.scouting.to_string()),
        ];
        if !self.connect.is_empty() {
            entries.push(("connect/endpoints", list(&self.connect)));
        }
        if !self.listen.is_empty() {
            entries.push(("listen/endpoints", list(&self.listen)));
        }
        entries
    }
}
