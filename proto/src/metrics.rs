//! Telemetry records: JSON, so any Zenoh subscriber can read them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The version of [`MetricsRecord`]'s JSON form; it goes up when a field changes meaning or
/// goes away (new optional fields and new metric names keep it). Records without the field
/// come from before it existed and read as 0.
pub const SCHEMA_VERSION: u32 = 1;

/// One telemetry record on `autombpo/<run>/metrics/<role>/<id>`.
///
/// `values` uses namespaced names (`charts/eval_return`, `losses/q`, ...);
/// `tags` carries strings (env, mode, episode id).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    #[serde(default)]
    pub schema: u32,
    pub run: String,
    pub role: String,
    pub source: String,
    /// What happened: `hyper_step`, `epoch`, `episode`, `stage`, `status`, ...
    pub event: String,
    /// Milliseconds since the Unix epoch.
    pub time_ms: u64,
    #[serde(default)]
    pub values: BTreeMap<String, f64>,
    #[serde(default)]
    pub tags: BTreeMap<String, String>,
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

impl MetricsRecord {
    pub fn new(run: &str, role: &str, source: &str, event: &str) -> Self {
        let time_ms = now_ms();
        Self {
            schema: SCHEMA_VERSION,
            run: run.into(),
            role: role.into(),
            source: source.into(),
            event: event.into(),
            time_ms,
            values: BTreeMap::new(),
            tags: BTreeMap::new(),
        }
    }

    /// Adds a value; non-finite values become absent, since JSON has no NaN.
    pub fn value(mut self, name: &str, value: f64) -> Self {
        if value.is_finite() {
            self.values.insert(name.into(), value);
        }
        self
    }

    pub fn tag(mut self, name: &str, value: impl Into<String>) -> Self {
        self.tags.insert(name.into(), value.into());
        self
    }

    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }

    pub fn from_json(bytes: &[u8]) -> Result<Self, serde_json::Error> {
        serde_json::from_slice(bytes)
    }
}
