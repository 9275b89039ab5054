//! What every binary's log lines look like: ANSI colours only where a person reads them, one
//! filter rule, one subscriber set up the same way in each `main`.

use std::ffi::OsStr;
use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// The filter of the long-running processes (learner, worker): their own lines at info, Zenoh's
/// only from warnings up.
pub const PROCESS_FILTER: &str = "info,zenoh=warn,zenoh_transport=warn";

/// Where a binary writes its log lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogTo {
    Stdout,
    /// For a binary whose stdout is its output (the monitor's view, `--json` lines).
    Stderr,
}

/// Starts the binary's tracing subscriber: lines to `to`, coloured as [`ansi`] says, filtered
/// by `RUST_LOG` when it parses, else by `default_filter`.
pub fn init(to: LogTo, default_filter: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| default_filter.into());
    let logs = tracing_subscriber::fmt().with_env_filter(filter);
    match to {
        LogTo::Stdout => logs.with_ansi(ansi(&std::io::stdout())).init(),
        LogTo::Stderr => logs.with_writer(std::io::stderr).with_ansi(ansi(&std::io::stderr())).init(),
    }
}

/// Whether logs written to `stream` may carry ANSI colour codes: only on a terminal, and never
/// while `NO_COLOR` is set to a non-empty value (no-color.org). The recipes send logs to files,
/// which then stay plain text.
pub fn ansi(stream: &impl IsTerminal) -> bool {
    ansi_for(stream.is_terminal(), std::env::var_os("NO_COLOR").as_deref())
}

fn ansi_for(terminal: bool, no_color: Option<&OsStr>) -> bool {
    terminal && no_color.is_none_or(OsStr::is_empty)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_only_on_a_terminal_without_no_color() {
        assert!(ansi_for(true, None));
        assert!(ansi_for(true, Some(OsStr::new(""))), "an empty NO_COLOR is unset");
        assert!(!ansi_for(true, Some(OsStr::new("1"))));
        assert!(!ansi_for(false, None), "a log file");
    }
}
