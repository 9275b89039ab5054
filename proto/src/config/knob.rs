//! The knob table: every fact of each hyperparameter the hyper-controller schedules in one
//! place (its name, its head's actions and how one moves the knob within its bounds, its value
//! at a run's start, plain MBPO's value for it, its state feature), and [`Knobs`], the values
//! MBPO reads. A knob's steps, bounds and starting value are fields of `[hyper]`, its
//! plain-MBPO value one of `[mbpo.fixed]`; the recipe for adding a knob is in
//! docs/ARCHITECTURE.md, "Where to change what".

use super::{FixedSchedule, HyperConfig, Knob};

/// The values of the knobs MBPO reads (the model decision has none): the driver's, a
/// hyper-step's, a PBT member's and an epoch's. Messages carry their fields as their own (`inline`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Knobs {
    /// β: share of real transitions in each SAC batch, in (0, 1].
    pub real_ratio: f32,
    /// G: SAC updates per real step, at least 1.
    pub policy_updates: u32,
    /// k: model rollout length, at least 1. MBPO reads it at each epoch's start and holds it
    /// for the epoch.
    pub rollout_length: u32,
}

impl Knob {
    /// Every knob, in the order the table lists them.
    pub const ALL: [Knob; 4] = [Knob::Model, Knob::Ratio, Knob::Policy, Knob::Rollout];

    /// The knob's name as the config writes it (its serde name), which also names its head's
    /// parameters in a controller checkpoint.
    pub fn name(self) -> &'static str {
        match self {
            Knob::Model => "model",
            Knob::Ratio => "ratio",
            Knob::Policy => "policy",
            Knob::Rollout => "rollout",
        }
    }

    /// Number of discrete actions of this knob's head (see [`Knob::apply`]).
    pub fn n_actions(self) -> usize {
        match self {
            Knob::Model => 2,
            Knob::Ratio | Knob::Policy | Knob::Rollout => 3,
        }
    }

    /// Whether the knob has a value in [`Knobs`], and so a state feature: the model decision is
    /// made afresh at each hyper-step.
    pub fn valued(self) -> bool {
        self != Knob::Model
    }

    /// The knob's field in [`Knobs`] (and on the wire, and in a PBT member's snapshot), for the
    /// knobs with a value.
    pub fn field(self) -> Option<&'static str> {
        match self {
            Knob::Model => None,
            Knob::Ratio => Some("real_ratio"),
            Knob::Policy => Some("policy_updates"),
            Knob::Rollout => Some("rollout_length"),
        }
    }

    /// Whether the knob's value is a count (written as an integer, at least 1) rather than a share.
    pub fn counts(self) -> bool {
        matches!(self, Knob::Policy | Knob::Rollout)
    }

    /// Whether an action moves the knob only at an epoch's start: k, which MBPO reads there.
    pub fn per_epoch(self) -> bool {
        self == Knob::Rollout
    }

    /// Applies head action `action` to `knobs`; returns the model decision (true: train now).
    /// Model: 0 = skip, 1 = train. β: ÷ `ratio_factor`, keep, × `ratio_factor` up to 1. G: −1,
    /// keep, +1 within [`policy_updates_min`, `policy_updates_max`]. k: −1, keep, +1 within
    /// [1, `rollout_max`].
    pub fn apply(self, hyper: &HyperConfig, action: u32, knobs: &mut Knobs) -> bool {
        let step = |value: u32| match action {
            0 => value.saturating_sub(1),
            2 => value + 1,
            _ => value,
        };
        match self {
            Knob::Model => return action == 1,
            Knob::Ratio => {
                knobs.real_ratio = match action {
                    0 => knobs.real_ratio / hyper.ratio_factor,
                    2 => (knobs.real_ratio * hyper.ratio_factor).min(1.0),
                    _ => knobs.real_ratio,
                }
            }
            Knob::Policy => {
                knobs.policy_updates =
                    step(knobs.policy_updates).clamp(hyper.policy_updates_min, hyper.policy_updates_max)
            }
            Knob::Rollout => knobs.rollout_length = step(knobs.rollout_length).clamp(1, hyper.rollout_max),
        }
        false
    }

    /// The knob's feature in a hyper-state: β raw, G / `policy_updates_max`, k / `rollout_max`;
    /// none for the model decision.
    pub fn feature(self, hyper: &HyperConfig, knobs: &Knobs) -> Option<f32> {
        match self {
            Knob::Model => None,
            Knob::Ratio => Some(knobs.real_ratio),
            Knob::Policy => Some(knobs.policy_updates as f32 / hyper.policy_updates_max as f32),
            Knob::Rollout => Some(knobs.rollout_length as f32 / hyper.rollout_max as f32),
        }
    }
}

impl Knobs {
    /// The value of `knob` (`None` for the model decision, which has none).
    pub fn get(&self, knob: Knob) -> Option<f64> {
        match knob {
            Knob::Model => None,
            Knob::Ratio => Some(self.real_ratio as f64),
            Knob::Policy => Some(self.policy_updates as f64),
            Knob::Rollout => Some(self.rollout_length as f64),
        }
    }

    /// Sets `knob` to `value` (a count is truncated to an integer); the model decision has no
    /// value to set.
    pub fn set(&mut self, knob: Knob, value: f64) {
        match knob {
            Knob::Model => {}
            Knob::Ratio => self.real_ratio = value as f32,
            Knob::Policy => self.policy_updates = value as u32,
            Knob::Rollout => self.rollout_length = value as u32,
        }
    }

    /// Plain MBPO's values of the default schedule at its first epoch, but for the `values`
    /// given: a fixture that names only the knobs it is about, so that a new knob leaves it be.
    pub fn with(values: &[(Knob, f64)]) -> Knobs {
        let mut knobs = Knobs::fixed(&FixedSchedule::default(), 0);
        for &(knob, value) in values {
            knobs.set(knob, value);
        }
        knobs
    }

    /// The hyper-MDP's starting values (`hyper.initial_*`), those of the scheduled knobs at a
    /// run's start.
    pub fn initial(hyper: &HyperConfig) -> Knobs {
        Knobs {
            real_ratio: hyper.initial_real_ratio,
            policy_updates: hyper.initial_policy_updates,
            rollout_length: hyper.initial_rollout_length,
        }
    }

    /// Plain MBPO's values in `epoch` (`mbpo.fixed`).
    pub fn fixed(fixed: &FixedSchedule, epoch: u32) -> Knobs {
        Knobs {
            real_ratio: fixed.real_ratio,
            policy_updates: fixed.policy_updates,
            rollout_length: fixed.rollout_length(epoch),
        }
    }

    /// Makes `fixed` a schedule that holds these values throughout (a PBT member's); the
    /// rest of it stays.
    pub fn hold(&self, fixed: &mut FixedSchedule) {
        fixed.real_ratio = self.real_ratio;
        fixed.policy_updates = self.policy_updates;
        fixed.rollout_min = self.rollout_length;
        fixed.rollout_max = self.rollout_length;
    }

    /// The rule for every knob that `scheduled` leaves out: it follows plain MBPO's schedule,
    /// taking `fixed`'s value for `epoch` (called at a run's start and at each epoch's start).
    pub fn follow_fixed(&mut self, fixed: &FixedSchedule, epoch: u32, scheduled: impl Fn(Knob) -> bool) {
        let plain = Knobs::fixed(fixed, epoch);
        for knob in Knob::ALL.into_iter().filter(|k| !scheduled(*k)) {
            if let Some(value) = plain.get(knob) {
                self.set(knob, value);
            }
        }
    }
}

/// [`Knobs`] laid out inline, as fields of the message that carries them (a hyper-step, a PBT
/// member's knobs), where the wire has always had them: `serde(flatten)` does not serve bincode,
/// whose structs are positional. A message's own `Serialize` and `Deserialize` call these.
pub(crate) mod inline {
    use serde::de::{self, MapAccess, SeqAccess};
    use serde::ser::SerializeStruct;

    use super::Knobs;

    /// Every layout the knobs have had on the wire, oldest first: each the fields in wire order.
    /// A knob added to the table is a new layout appended here, which moves the run frames'
    /// format version (`codec::RUN_FORMAT_VERSION`, 2 for the first).
    pub const LAYOUTS: &[&[&str]] = &[&["real_ratio", "policy_updates", "rollout_length"]];

    /// The knobs' field names, in wire order: the newest layout.
    pub const FIELDS: &[&str] = LAYOUTS[LAYOUTS.len() - 1];

    /// A message's field names: `before`, the knobs', `after`.
    pub const fn fields<const N: usize>(before: &[&'static str], after: &[&'static str]) -> [&'static str; N] {
        let mut out = [""; N];
        let mut i = 0;
        while i < N {
            out[i] = if i < before.len() {
                before[i]
            } else if i < before.len() + FIELDS.len() {
                FIELDS[i - before.len()]
            } else {
                after[i - before.len() - FIELDS.len()]
            };
            i += 1;
        }
        out
    }

    pub fn serialize<S: SerializeStruct>(knobs: &Knobs, s: &mut S) -> Result<(), S::Error> {
        s.serialize_field(FIELDS[0], &knobs.real_ratio)?;
        s.serialize_field(FIELDS[1], &knobs.policy_updates)?;
        s.serialize_field(FIELDS[2], &knobs.rollout_length)
    }

    /// The knobs from a positional format, their first field the message's `at`th.
    pub fn from_seq<'de, A: SeqAccess<'de>>(
        seq: &mut A,
        at: usize,
        expected: &dyn de::Expected,
    ) -> Result<Knobs, A::Error> {
        fn next<'de, T: de::Deserialize<'de>, A: SeqAccess<'de>>(
            seq: &mut A,
            at: usize,
            expected: &dyn de::Expected,
        ) -> Result<T, A::Error> {
            seq.next_element()?.ok_or_else(|| de::Error::invalid_length(at, expected))
        }
        Ok(Knobs {
            real_ratio: next(seq, at, expected)?,
            policy_updates: next(seq, at + 1, expected)?,
            rollout_length: next(seq, at + 2, expected)?,
        })
    }

    /// Takes a message field's value from a map, refusing a second one.
    pub fn put<'de, T: de::Deserialize<'de>, A: MapAccess<'de>>(
        slot: &mut Option<T>,
        key: &'static str,
        map: &mut A,
    ) -> Result<(), A::Error> {
        if slot.is_some() {
            return Err(de::Error::duplicate_field(key));
        }
        *slot = Some(map.next_value()?);
        Ok(())
    }

    /// The knobs from a map, gathered as its keys come.
    #[derive(Default)]
    pub struct Partial {
        real_ratio: Option<f32>,
        policy_updates: Option<u32>,
        rollout_length: Option<u32>,
    }

    impl Partial {
        /// Takes the value of `key` when it names a knob; false when it does not.
        pub fn read<'de, A: MapAccess<'de>>(&mut self, key: &str, map: &mut A) -> Result<bool, A::Error> {
            match key {
                "real_ratio" => put(&mut self.real_ratio, FIELDS[0], map)?,
                "policy_updates" => put(&mut self.policy_updates, FIELDS[1], map)?,
                "rollout_length" => put(&mut self.rollout_length, FIELDS[2], map)?,
                _ => return Ok(false),
            }
            Ok(true)
        }

        pub fn finish<E: de::Error>(self) -> Result<Knobs, E> {
            Ok(Knobs {
                real_ratio: self.real_ratio.ok_or_else(|| E::missing_field(FIELDS[0]))?,
                policy_updates: self.policy_updates.ok_or_else(|| E::missing_field(FIELDS[1]))?,
                rollout_length: self.rollout_length.ok_or_else(|| E::missing_field(FIELDS[2]))?,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunConfig;

    #[test]
    fn a_knobs_name_is_its_serde_name() {
        for knob in Knob::ALL {
            assert_eq!(serde_json::to_string(&knob).unwrap(), format!("\"{}\"", knob.name()));
        }
    }

    #[test]
    fn unscheduled_knobs_follow_the_fixed_schedule() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let fixed = &config.mbpo.fixed;
        let mut knobs = Knobs::initial(&config.hyper);
        knobs.follow_fixed(fixed, 200, |k| k == Knob::Ratio);
        assert_eq!(knobs.real_ratio, config.hyper.initial_real_ratio);
        assert_eq!((knobs.policy_updates, knobs.rollout_length), (fixed.policy_updates, fixed.rollout_length(200)));
        let mut held = fixed.clone();
        knobs.hold(&mut held);
        assert_eq!(Knobs::fixed(&held, 0), knobs);
        assert_eq!(Knobs::fixed(&held, 300), knobs);
    }

    #[test]
    fn the_wire_layout_is_the_tables_valued_knobs_in_order() {
        let fields: Vec<&str> = Knob::ALL.into_iter().filter_map(Knob::field).collect();
        assert_eq!(fields, inline::FIELDS);
        assert_eq!(Knob::ALL.into_iter().filter(|k| k.valued()).count(), fields.len());
        let mut knobs = Knobs::with(&[(Knob::Ratio, 0.25), (Knob::Policy, 7.0)]);
        assert_eq!((knobs.real_ratio, knobs.policy_updates, knobs.rollout_length), (0.25, 7, 1));
        for knob in Knob::ALL {
            let value = knobs.get(knob);
            assert_eq!(value.is_some(), knob.valued());
            knobs.set(knob, value.unwrap_or(0.0));
        }
        assert_eq!(knobs, Knobs::with(&[(Knob::Ratio, 0.25), (Knob::Policy, 7.0)]));
    }

    #[test]
    fn inline_knobs_are_the_messages_own_fields_in_every_format() {
        use crate::{codec, PbtKnobs};
        let member = PbtKnobs {
            knobs: Knobs { real_ratio: 0.1, policy_updates: 12, rollout_length: 3 },
            model_train_every: 250,
        };
        let json = serde_json::to_string(&member).unwrap();
        assert_eq!(json, r#"{"real_ratio":0.1,"policy_updates":12,"rollout_length":3,"model_train_every":250}"#);
        assert_eq!(serde_json::from_str::<PbtKnobs>(&json).unwrap(), member);
        let shuffled = r#"{"model_train_every":250,"rollout_length":3,"extra":1,"real_ratio":0.1,"policy_updates":12}"#;
        assert_eq!(serde_json::from_str::<PbtKnobs>(shuffled).unwrap(), member);
        assert!(serde_json::from_str::<PbtKnobs>(r#"{"real_ratio":0.1,"model_train_every":250}"#).is_err());
        let bytes = codec::encode_blob(&member);
        assert_eq!(bytes.len(), 16, "four 4-byte fields, nothing between them");
        assert_eq!(codec::decode_blob::<PbtKnobs>(&bytes, "knobs").unwrap(), member);
    }
}
