//! Zenoh connection arguments shared by every binary (flattened into each CLI).
//!
//! Kept free of the Zenoh runtime: [`ZenohArgs::config_entries`] yields the
//! `(key, json5)` pairs of a `zenoh::Config`; with the `zenoh` feature (the worker's, the
//! learner's and the tests'), `ZenohArgs::zenoh_config` builds that config, so each process
//! only opens it, blocking or async as it runs.

use clap::{Args, ValueEnum};

#[cfg(feature = "zenoh")]
use crate::error::ConfigError;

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
    /// Zenoh mode of this process [default: the config file's `mode`, else peer].
    #[arg(long = "zenoh-mode", value_enum)]
    pub mode: Option<ZenohMode>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long = "connect", short = 'e')]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long = "listen", short = 'l')]
    pub listen: Vec<String>,
    /// A zenoh JSON5 config file, applied before the flags above (Zenoh's own `ZENOH_CONFIG`
    /// variable names one too).
    #[arg(long = "zenoh-config", env = "ZENOH_CONFIG")]
    pub config_file: Option<std::path::PathBuf>,
    /// Enable multicast scouting (off by default, endpoints being explicit; with a config file,
    /// its setting stands unless this flag is given).
    #[arg(long)]
    pub scouting: bool,
}

impl ZenohArgs {
    /// Loopback-only arguments, for tests.
    pub fn loopback(mode: ZenohMode, connect: &[String], listen: &[String]) -> Self {
        Self {
            mode: Some(mode),
            connect: connect.to_vec(),
            listen: listen.to_vec(),
            config_file: None,
            scouting: false,
        }
    }

    /// `(key, json5 value)` pairs to insert into a zenoh config, over the config file's: only
    /// what a flag gave, plus peer mode and no multicast scouting where there is no file.
    pub fn config_entries(&self) -> Vec<(&'static str, String)> {
        let list = |items: &[String]| serde_json::to_string(items).unwrap_or_else(|_| "[]".into());
        let from_file = self.config_file.is_some();
        let mut entries = Vec::new();
        match self.mode {
            Some(mode) => entries.push(("mode", format!("\"{}\"", mode.as_str()))),
            None if !from_file => entries.push(("mode", format!("\"{}\"", ZenohMode::Peer.as_str()))),
            None => {}
        }
        if self.scouting || !from_file {
            entries.push(("scouting/multicast/enabled", self.scouting.to_string()));
        }
        if !self.connect.is_empty() {
            entries.push(("connect/endpoints", list(&self.connect)));
        }
        if !self.listen.is_empty() {
            entries.push(("listen/endpoints", list(&self.listen)));
        }
        entries
    }
}

#[cfg(feature = "zenoh")]
impl ZenohArgs {
    /// The config these flags make: the config file's (else Zenoh's default) with
    /// [`config_entries`](Self::config_entries) inserted over it.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ConfigError> {
        let mut config = match &self.config_file {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|e| ConfigError::Zenoh(format!("{}: {e}", path.display())))?
            }
            None => zenoh::Config::default(),
        };
        for (key, value) in self.config_entries() {
            config.insert_json5(key, &value).map_err(|e| ConfigError::Zenoh(format!("{key}: {e}")))?;
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry<'a>(entries: &'a [(&'static str, String)], key: &str) -> Option<&'a str> {
        entries.iter().find(|(k, _)| *k == key).map(|(_, v)| v.as_str())
    }

    #[test]
    fn a_config_file_keeps_its_mode_and_scouting_unless_a_flag_says_otherwise() {
        let mut args = ZenohArgs::loopback(ZenohMode::Client, &[], &[]);
        args.mode = None;
        args.config_file = Some("router.json5".into());
        let entries = args.config_entries();
        assert_eq!(entry(&entries, "mode"), None);
        assert_eq!(entry(&entries, "scouting/multicast/enabled"), None);
        args.mode = Some(ZenohMode::Client);
        args.scouting = true;
        let entries = args.config_entries();
        assert_eq!(entry(&entries, "mode"), Some("\"client\""));
        assert_eq!(entry(&entries, "scouting/multicast/enabled"), Some("true"));
    }

    #[test]
    fn without_a_file_the_defaults_are_peer_and_no_multicast() {
        let mut args = ZenohArgs::loopback(ZenohMode::Client, &[], &[]);
        args.mode = None;
        let entries = args.config_entries();
        assert_eq!(entry(&entries, "mode"), Some("\"peer\""));
        assert_eq!(entry(&entries, "scouting/multicast/enabled"), Some("false"));
    }

    #[test]
    fn zenoh_config_names_the_file_when_the_flag_does_not() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            zenoh: ZenohArgs,
        }
        use clap::Parser;
        // SAFETY: this test is the only reader or writer of ZENOH_CONFIG in this test binary.
        unsafe { std::env::set_var("ZENOH_CONFIG", "/etc/zenoh/site.json5") };
        let from_env = Cli::parse_from(["x"]).zenoh.config_file;
        let from_flag = Cli::parse_from(["x", "--zenoh-config", "mine.json5"]).zenoh.config_file;
        unsafe { std::env::remove_var("ZENOH_CONFIG") };
        assert_eq!(from_env.as_deref(), Some(std::path::Path::new("/etc/zenoh/site.json5")));
        assert_eq!(from_flag.as_deref(), Some(std::path::Path::new("mine.json5")));
    }
}
