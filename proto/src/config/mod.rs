//! Run configuration shared by learner and workers (docs/ARCHITECTURE.md §4–7).
//!
//! One serde struct per section, each in its own file with its fields' docs, its `Default`
//! (the `paper-hopper` numbers) and its range checks together: `env.rs`, `mbpo.rs`, `sac.rs`,
//! `model.rs`, `hyper.rs`, `learner.rs`, `pbt.rs`. `run.rs` is `RunConfig`, the sections
//! together, and its checks across sections; `knob.rs` the knob table (every fact of each scheduled
//! hyperparameter) and `Knobs`, their values;
//! `presets.rs` holds one constructor per published setting, `overrides.rs` the TOML and
//! `key=value` layering, `validate.rs` the range helpers every section's check uses (a leaf:
//! it knows no section), `termination.rs` the model rollouts' termination rules. The learner
//! resolves preset + TOML file + `key=value` overrides, validates the result and ships it to
//! workers inside every assignment.

mod env;
mod hyper;
pub(crate) mod knob;
mod learner;
mod mbpo;
mod model;
mod overrides;
mod pbt;
mod presets;
mod run;
mod sac;
pub mod termination;
mod validate;

pub use env::EnvConfig;
pub use hyper::{HyperConfig, Knob};
pub use knob::Knobs;
pub use learner::{Algorithm, ControllerInit, LearnerConfig};
pub use mbpo::{FixedSchedule, MbpoConfig};
pub use model::ModelConfig;
pub use pbt::PbtConfig;
pub use presets::PRESETS;
pub use run::RunConfig;
pub use sac::SacConfig;
pub use termination::{ObsBound, TerminationConfig, TerminationRule};
