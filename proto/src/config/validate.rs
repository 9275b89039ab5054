//! The range helpers every section's `check` uses. A leaf: it knows no section, so the
//! sections (`env.rs`, `mbpo.rs`, ...) and `RunConfig`'s checks across them (`run.rs`) all
//! build on it.

use crate::error::{ConfigError, Result};

pub(super) fn require(ok: bool, field: &str, reason: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid { field: field.to_string(), reason: reason.to_string() })
    }
}

pub(super) fn in_ratio(x: f32) -> bool {
    x > 0.0 && x <= 1.0
}

pub(super) fn positive(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}
