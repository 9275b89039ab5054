//! The wire form of the two messages that carry [`Knobs`](crate::Knobs): a hyper-step and a
//! PBT member's knobs, the knobs' fields inline among the message's own (`config::knob::inline`),
//! where the wire has always had them. `serde(flatten)` would not do: bincode's structs are
//! positional.

use serde::de::{self, IgnoredAny, MapAccess, SeqAccess};
use serde::ser::SerializeStruct;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::{HyperStep, PbtKnobs};
use crate::config::knob::inline::{self, put};

const HYPER_STEP_OWN: [&str; 7] = ["epoch", "env_steps", "states", "actions", "answered", "policy_version", "reward"];
const HYPER_STEP_FIELDS: [&str; HYPER_STEP_OWN.len() + inline::FIELDS.len() + 1] =
    inline::fields(&HYPER_STEP_OWN, &["model_trained"]);

impl Serialize for HyperStep {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut s = serializer.serialize_struct("HyperStep", HYPER_STEP_FIELDS.len())?;
        s.serialize_field("epoch", &self.epoch)?;
        s.serialize_field("env_steps", &self.env_steps)?;
        s.serialize_field("states", &self.states)?;
        s.serialize_field("actions", &self.actions)?;
        s.serialize_field("answered", &self.answered)?;
        s.serialize_field("policy_version", &self.policy_version)?;
        s.serialize_field("reward", &self.reward)?;
        inline::serialize(&self.knobs, &mut s)?;
        s.serialize_field("model_trained", &self.model_trained)?;
        s.end()
    }
}

impl<'de> Deserialize<'de> for HyperStep {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Fields;
        impl<'de> de::Visitor<'de> for Fields {
            type Value = HyperStep;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("struct HyperStep")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<HyperStep, A::Error> {
                let missing = |i| de::Error::invalid_length(i, &self);
                Ok(HyperStep {
                    epoch: seq.next_element()?.ok_or_else(|| missing(0))?,
                    env_steps: seq.next_element()?.ok_or_else(|| missing(1))?,
                    states: seq.next_element()?.ok_or_else(|| missing(2))?,
                    actions: seq.next_element()?.ok_or_else(|| missing(3))?,
                    answered: seq.next_element()?.ok_or_else(|| missing(4))?,
                    policy_version: seq.next_element()?.ok_or_else(|| missing(5))?,
                    reward: seq.next_element()?.ok_or_else(|| missing(6))?,
                    knobs: inline::from_seq(&mut seq, HYPER_STEP_OWN.len(), &self)?,
                    model_trained: seq.next_element()?.ok_or_else(|| missing(HYPER_STEP_FIELDS.len() - 1))?,
                })
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<HyperStep, A::Error> {
                let (mut epoch, mut env_steps, mut states, mut actions) = (None, None, None, None);
                let (mut answered, mut policy_version, mut reward, mut model_trained) = (None, None, None, None);
                let mut knobs = inline::Partial::default();
                while let Some(key) = map.next_key::<String>()? {
                    match key.as_str() {
                        "epoch" => put(&mut epoch, "epoch", &mut map)?,
                        "env_steps" => put(&mut env_steps, "env_steps", &mut map)?,
                        "states" => put(&mut states, "states", &mut map)?,
                        "actions" => put(&mut actions, "actions", &mut map)?,
                        "answered" => put(&mut answered, "answered", &mut map)?,
                        "policy_version" => put(&mut policy_version, "policy_version", &mut map)?,
                        "reward" => put(&mut reward, "reward", &mut map)?,
                        "model_trained" => put(&mut model_trained, "model_trained", &mut map)?,
                        other => {
                            if !knobs.read(other, &mut map)? {
                                map.next_value::<IgnoredAny>()?;
                            }
                        }
                    }
                }
                Ok(HyperStep {
                    epoch: epoch.ok_or_else(|| de::Error::missing_field("epoch"))?,
                    env_steps: env_steps.ok_or_else(|| de::Error::missing_field("env_steps"))?,
                    states: states.ok_or_else(|| de::Error::missing_field("states"))?,
                    actions: actions.ok_or_else(|| de::Error::missing_field("actions"))?,
                    answered: answered.ok_or_else(|| de::Error::missing_field("answered"))?,
                    policy_version: policy_version.ok_or_else(|| de::Error::missing_field("policy_version"))?,
                    reward: reward.ok_or_else(|| de::Error::missing_field("reward"))?,
                    knobs: knobs.finish()?,
                    model_trained: model_trained.ok_or_else(|| de::Error::missing_field("model_trained"))?,
                })
            }
        }
        deserializer.deserialize_struct("HyperStep", &HYPER_STEP_FIELDS, Fields)
    }
}

const PBT_KNOBS_FIELDS: [&str; inline::FIELDS.len() + 1] = inline::fields(&[], &["model_train_every"]);

impl Serialize for PbtKnobs {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut s = serializer.serialize_struct("PbtKnobs", PBT_KNOBS_FIELDS.len())?;
        inline::serialize(&self.knobs, &mut s)?;
        s.serialize_field("model_train_every", &self.model_train_every)?;
        s.end()
    }
}

impl<'de> Deserialize<'de> for PbtKnobs {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Fields;
        impl<'de> de::Visitor<'de> for Fields {
            type Value = PbtKnobs;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("struct PbtKnobs")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<PbtKnobs, A::Error> {
                Ok(PbtKnobs {
                    knobs: inline::from_seq(&mut seq, 0, &self)?,
                    model_train_every: seq
                        .next_element()?
                        .ok_or_else(|| de::Error::invalid_length(PBT_KNOBS_FIELDS.len() - 1, &self))?,
                })
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<PbtKnobs, A::Error> {
                let mut model_train_every = None;
                let mut knobs = inline::Partial::default();
                while let Some(key) = map.next_key::<String>()? {
                    match key.as_str() {
                        "model_train_every" => put(&mut model_train_every, "model_train_every", &mut map)?,
                        other => {
                            if !knobs.read(other, &mut map)? {
                                map.next_value::<IgnoredAny>()?;
                            }
                        }
                    }
                }
                Ok(PbtKnobs {
                    knobs: knobs.finish()?,
                    model_train_every: model_train_every
                        .ok_or_else(|| de::Error::missing_field("model_train_every"))?,
                })
            }
        }
        deserializer.deserialize_struct("PbtKnobs", &PBT_KNOBS_FIELDS, Fields)
    }
}
