//! `[pbt]`: the population-based training baseline.

use serde::{Deserialize, Serialize};

use super::validate::{in_ratio, require};
use crate::error::Result;

/// Population-based training baseline (the paper's Appendix E, after Zhang et al. 2021):
/// after every epoch the bottom `truncation` of the members by evaluation return take a top
/// member's hyperparameters, networks and buffers, or re-draw their hyperparameters.
///
/// The fields from `perturb_probability` on choose protocol 3's rules (docs/study/PROTOCOL-3.md,
/// "PBT": perturbed exploits, re-draws that follow an exploit, starting knobs around MBPO's
/// schedule, given member seeds). At their defaults they are today's rules and are left out of
/// the resolved config, so a config written before them (protocol 1's, named by its hash)
/// resolves to the same text (the binary wire format, whose fields are positional, always
/// carries them).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PbtConfig {
    /// Members trained side by side (the paper: 10).
    pub population: u32,
    /// Share of the population in the top and in the bottom group (the paper: 0.2).
    pub truncation: f32,
    /// Probability that a bottom member re-draws its hyperparameters instead of copying.
    pub resample_probability: f32,
    /// β is drawn log-uniformly from this range.
    pub real_ratio_range: [f32; 2],
    /// G is drawn uniformly from this inclusive range.
    pub policy_updates_range: [u32; 2],
    /// k is drawn uniformly from this inclusive range.
    pub rollout_range: [u32; 2],
    /// Real steps between model trainings, drawn from these.
    pub model_train_every: Vec<u32>,
    /// Every member also stores a snapshot every this many epochs, from which a re-assigned
    /// member resumes (0: snapshots only when a member is copied).
    pub checkpoint_every: u32,
    /// Bytes per snapshot chunk on the wire (every snapshot, PBT's and plain MBPO's).
    pub chunk_bytes: u32,
    /// Probability that an exploiting member then perturbs each copied knob (Jaderberg et al.
    /// 2017): β and G times a random one of `perturb_factors` (G rounded), the model-training
    /// interval one step down or up `model_train_every`, each clamped to its range. In [0, 1];
    /// default 0 (the copy is exact).
    pub perturb_probability: f32,
    /// The two factors a perturbed β or G is multiplied by, each with equal chance; each in
    /// (0, 4]. Default [0.8, 1.2].
    pub perturb_factors: [f32; 2],
    /// Whether a re-drawing member first takes a top member's networks and buffers, as an
    /// exploiting one does (protocol 3), instead of keeping its own. Default false.
    pub redraw_after_copy: bool,
    /// Where starting and re-drawn β are drawn (log-uniformly) instead of `real_ratio_range`;
    /// within `real_ratio_range`. Default none.
    pub start_real_ratio: Option<[f32; 2]>,
    /// Where starting and re-drawn G are drawn (uniformly, inclusive) instead of
    /// `policy_updates_range`; within it. Default none.
    pub start_policy_updates: Option<[u32; 2]>,
    /// The model-training intervals starting and re-drawn members draw from instead of
    /// `model_train_every`; each one of `model_train_every`. Default none.
    pub start_model_train_every: Option<Vec<u32>>,
    /// Member m's MBPO seed (one per member); empty: the learner's seed + m. Default empty.
    pub member_seeds: Vec<u64>,
}

const DEFAULT_FACTORS: [f32; 2] = [0.8, 1.2];

/// The fields left out of the text form at their defaults, which `--set pbt.FIELD=...` may
/// still set.
pub(super) const OMITTED_AT_DEFAULT: [&str; 7] = [
    "perturb_probability",
    "perturb_factors",
    "redraw_after_copy",
    "start_real_ratio",
    "start_policy_updates",
    "start_model_train_every",
    "member_seeds",
];

impl Serialize for PbtConfig {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let d = PbtConfig::default();
        let all = !serializer.is_human_readable();
        let shown = [
            all || self.perturb_probability != d.perturb_probability,
            all || self.perturb_factors != d.perturb_factors,
            all || self.redraw_after_copy != d.redraw_after_copy,
            all || self.start_real_ratio.is_some(),
            all || self.start_policy_updates.is_some(),
            all || self.start_model_train_every.is_some(),
            all || !self.member_seeds.is_empty(),
        ];
        let mut s = serializer.serialize_struct("PbtConfig", 9 + shown.iter().filter(|x| **x).count())?;
        s.serialize_field("population", &self.population)?;
        s.serialize_field("truncation", &self.truncation)?;
        s.serialize_field("resample_probability", &self.resample_probability)?;
        s.serialize_field("real_ratio_range", &self.real_ratio_range)?;
        s.serialize_field("policy_updates_range", &self.policy_updates_range)?;
        s.serialize_field("rollout_range", &self.rollout_range)?;
        s.serialize_field("model_train_every", &self.model_train_every)?;
        s.serialize_field("checkpoint_every", &self.checkpoint_every)?;
        s.serialize_field("chunk_bytes", &self.chunk_bytes)?;
        macro_rules! optional {
            ($($i:literal $field:ident),*) => {$(
                if shown[$i] {
                    s.serialize_field(OMITTED_AT_DEFAULT[$i], &self.$field)?;
                } else {
                    s.skip_field(OMITTED_AT_DEFAULT[$i])?;
                }
            )*};
        }
        optional!(0 perturb_probability, 1 perturb_factors, 2 redraw_after_copy, 3 start_real_ratio,
            4 start_policy_updates, 5 start_model_train_every, 6 member_seeds);
        s.end()
    }
}

impl Default for PbtConfig {
    fn default() -> Self {
        Self {
            population: 10,
            truncation: 0.2,
            resample_probability: 0.25,
            real_ratio_range: [0.01, 1.0],
            policy_updates_range: [1, 20],
            rollout_range: [1, 15],
            model_train_every: vec![125, 250, 500, 1000],
            checkpoint_every: 5,
            chunk_bytes: 4 << 20,
            perturb_probability: 0.0,
            perturb_factors: DEFAULT_FACTORS,
            redraw_after_copy: false,
            start_real_ratio: None,
            start_policy_updates: None,
            start_model_train_every: None,
            member_seeds: Vec::new(),
        }
    }
}

impl PbtConfig {
    /// Rejects out-of-range values of this section, naming the field.
    pub(super) fn check(&self) -> Result<()> {
        let p = self;
        require(p.population >= 2, "pbt.population", "must be at least 2")?;
        require(p.truncation > 0.0 && p.truncation <= 0.5, "pbt.truncation", "must be in (0, 0.5]")?;
        require((0.0..=1.0).contains(&p.resample_probability), "pbt.resample_probability", "must be in [0, 1]")?;
        require(
            in_ratio(p.real_ratio_range[0])
                && in_ratio(p.real_ratio_range[1])
                && p.real_ratio_range[0] <= p.real_ratio_range[1],
            "pbt.real_ratio_range",
            "needs 0 < lo <= hi <= 1",
        )?;
        for (name, [lo, hi]) in
            [("pbt.policy_updates_range", p.policy_updates_range), ("pbt.rollout_range", p.rollout_range)]
        {
            require(lo >= 1 && lo <= hi, name, "needs 1 <= lo <= hi")?;
        }
        require(
            !p.model_train_every.is_empty() && p.model_train_every.iter().all(|&n| n >= 1),
            "pbt.model_train_every",
            "needs at least one value, each >= 1",
        )?;
        require(p.chunk_bytes >= 1024 && p.chunk_bytes <= 8 << 20, "pbt.chunk_bytes", "must be in [1 KiB, 8 MiB]")?;
        require((0.0..=1.0).contains(&p.perturb_probability), "pbt.perturb_probability", "must be in [0, 1]")?;
        require(
            p.perturb_factors.iter().all(|f| *f > 0.0 && *f <= 4.0),
            "pbt.perturb_factors",
            "each must be in (0, 4]",
        )?;
        if let Some([lo, hi]) = p.start_real_ratio {
            require(
                p.real_ratio_range[0] <= lo && lo <= hi && hi <= p.real_ratio_range[1],
                "pbt.start_real_ratio",
                "needs real_ratio_range's lo <= lo <= hi <= its hi",
            )?;
        }
        if let Some([lo, hi]) = p.start_policy_updates {
            require(
                p.policy_updates_range[0] <= lo && lo <= hi && hi <= p.policy_updates_range[1],
                "pbt.start_policy_updates",
                "needs policy_updates_range's lo <= lo <= hi <= its hi",
            )?;
        }
        if let Some(list) = &p.start_model_train_every {
            require(
                !list.is_empty() && list.iter().all(|n| p.model_train_every.contains(n)),
                "pbt.start_model_train_every",
                "needs at least one value, each one of pbt.model_train_every",
            )?;
        }
        require(
            p.member_seeds.is_empty() || p.member_seeds.len() == p.population as usize,
            "pbt.member_seeds",
            "needs one seed per member (pbt.population), or none",
        )?;
        Ok(())
    }
}
