//! [`Population`]: the pure PBT decision state, the knobs drawn for members and the config a
//! member is assigned.

use std::collections::BTreeMap;

use autombpo_proto::config::{Knob, RunConfig};
use autombpo_proto::{Knobs, PbtAction, PbtKnobs, PbtReply, PbtReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// One decision, as logged in `pbt.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PbtEvent {
    pub epoch: u32,
    pub member: u64,
    pub action: PbtAction,
    pub knobs: PbtKnobs,
    /// An exploit whose copied knobs were perturbed (`pbt.perturb_probability`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub perturbed: bool,
    /// An exploit that took the networks but re-drew the knobs (`pbt.redraw_after_copy`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub redrawn: bool,
}

/// A member's report of one epoch: its return and the attempt that made it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Reported {
    eval_return: f32,
    attempt: u64,
}

/// Why a report was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReportError {
    #[error("member {0} is not in this population")]
    UnknownMember(u64),
    #[error("epoch {epoch} is beyond the run's {n_epochs}")]
    BadEpoch { epoch: u32, n_epochs: u32 },
    #[error("evaluation return {0} is not finite")]
    NonFinite(f32),
}

/// The population's decision state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Population {
    seed: u64,
    n_epochs: u32,
    initial: Vec<PbtKnobs>,
    knobs: Vec<PbtKnobs>,
    /// `[member][epoch]`
    reports: Vec<Vec<Option<Reported>>>,
    /// Per decided epoch, per member: action and the knobs for the next epoch.
    decisions: BTreeMap<u32, Vec<(PbtAction, PbtKnobs)>>,
    events: Vec<PbtEvent>,
    #[serde(skip)]
    config: Option<RunConfig>,
}

impl Population {
    /// A population of `config.pbt.population` members with freshly drawn knobs.
    pub fn new(config: &RunConfig, seed: u64) -> Self {
        let members = config.pbt.population as usize;
        let mut rng = StdRng::seed_from_u64(seed);
        let initial: Vec<PbtKnobs> = (0..members).map(|_| draw_knobs(config, &mut rng)).collect();
        let n_epochs = config.mbpo.n_epochs;
        Population {
            seed,
            n_epochs,
            knobs: initial.clone(),
            initial,
            reports: vec![vec![None; n_epochs as usize]; members],
            decisions: BTreeMap::new(),
            events: Vec::new(),
            config: Some(config.clone()),
        }
    }

    /// A population saved by [`Population::to_json`], for `config`; refused unless every
    /// per-member and per-epoch table has the population's and the run's size, so no handler
    /// can index out of bounds after a resume.
    pub fn from_json(text: &str, config: &RunConfig) -> Result<Self> {
        let mut p: Population = serde_json::from_str(text).map_err(|e| Error::Corrupt(format!("pbt state: {e}")))?;
        if p.initial.len() != config.pbt.population as usize || p.n_epochs != config.mbpo.n_epochs {
            return Err(Error::Corrupt("pbt state is for another population size or run length".into()));
        }
        p.check().map_err(|why| Error::Corrupt(format!("pbt state: {why}")))?;
        p.config = Some(config.clone());
        Ok(p)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let (members, epochs) = (self.initial.len(), self.n_epochs as usize);
        if self.knobs.len() != members {
            return Err(format!("{} current knob sets for {members} members", self.knobs.len()));
        }
        if self.reports.len() != members || self.reports.iter().any(|r| r.len() != epochs) {
            return Err(format!("the reports are not {members} members × {epochs} epochs"));
        }
        if self.reports.iter().flatten().flatten().any(|r| !r.eval_return.is_finite()) {
            return Err("a reported return is not finite".into());
        }
        if let Some((epoch, d)) = self.decisions.iter().find(|(e, d)| **e as usize >= epochs || d.len() != members) {
            return Err(format!("the decision of epoch {epoch} has {} members or is beyond the run", d.len()));
        }
        if let Some(e) = self.events.iter().find(|e| e.member as usize >= members || e.epoch as usize >= epochs) {
            return Err(format!("an event names member {} at epoch {}", e.member, e.epoch));
        }
        Ok(())
    }

    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string_pretty(self).map_err(|e| Error::serialize("the pbt state", e))
    }

    pub fn members(&self) -> usize {
        self.initial.len()
    }

    pub fn initial_knobs(&self) -> &[PbtKnobs] {
        &self.initial
    }

    pub fn knobs(&self, member: u64) -> Option<PbtKnobs> {
        self.knobs.get(member as usize).copied()
    }

    pub fn events(&self) -> &[PbtEvent] {
        &self.events
    }

    /// Reported returns per member, epoch by epoch (a gap ends a member's curve).
    pub fn curves(&self) -> Vec<Vec<f32>> {
        self.reports.iter().map(|r| r.iter().map_while(|x| x.map(|x| x.eval_return)).collect()).collect()
    }

    /// The population's curve: the best member's return at each epoch every member reached.
    pub fn best_curve(&self) -> Vec<f32> {
        let curves = self.curves();
        let epochs = curves.iter().map(Vec::len).min().unwrap_or(0);
        (0..epochs).map(|e| curves.iter().map(|c| c[e]).fold(f32::NEG_INFINITY, f32::max)).collect()
    }

    /// Records a member's end-of-epoch report and answers it.
    pub fn report(&mut self, r: &PbtReport) -> std::result::Result<PbtReply, ReportError> {
        let m = r.episode as usize;
        if m >= self.members() {
            return Err(ReportError::UnknownMember(r.episode));
        }
        if r.epoch >= self.n_epochs {
            return Err(ReportError::BadEpoch { epoch: r.epoch, n_epochs: self.n_epochs });
        }
        if !r.eval_return.is_finite() {
            return Err(ReportError::NonFinite(r.eval_return));
        }
        let slot = &mut self.reports[m][r.epoch as usize];
        let first = *slot.get_or_insert(Reported { eval_return: r.eval_return, attempt: r.attempt });
        if r.epoch + 1 == self.n_epochs {
            return Ok(self.go(r.epoch, PbtAction::Continue, self.knobs[m]));
        }
        if !self.decisions.contains_key(&r.epoch) {
            if self.reports.iter().any(|member| member[r.epoch as usize].is_none()) {
                return Ok(PbtReply::Wait { retry_after_ms: 250 });
            }
            self.decide(r.epoch);
        }
        let (action, knobs) = self.decisions[&r.epoch][m];
        if first.attempt != r.attempt {
            // A re-run of an epoch decided for an earlier attempt: its snapshot exchange is
            // over, so only the knobs carry over.
            return Ok(self.go(r.epoch, PbtAction::Continue, knobs));
        }
        Ok(self.go(r.epoch, action, knobs))
    }

    fn go(&self, epoch: u32, action: PbtAction, knobs: PbtKnobs) -> PbtReply {
        PbtReply::Go { epoch, action, knobs }
    }

    /// Ranks the population on `epoch` and decides every member's next step.
    fn decide(&mut self, epoch: u32) {
        let config = self.config.clone().expect("population has its config");
        let n = self.members();
        let mut rng = StdRng::seed_from_u64(self.seed ^ (u64::from(epoch) + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let ret = |m: usize| self.reports[m][epoch as usize].map(|x| x.eval_return).unwrap_or(f32::NEG_INFINITY);
        let mut ranked: Vec<usize> = (0..n).collect();
        ranked.sort_by(|&a, &b| ret(b).total_cmp(&ret(a)).then(a.cmp(&b)));
        let group = ((config.pbt.truncation * n as f32).floor() as usize).clamp(1, n / 2);
        let top = &ranked[..group];
        let bottom = &ranked[n - group..];
        let mut decisions: Vec<(PbtAction, PbtKnobs)> = self.knobs.iter().map(|k| (PbtAction::Continue, *k)).collect();
        let mut marks = vec![(false, false); n];
        let checkpoint = config.pbt.checkpoint_every > 0 && (epoch + 1).is_multiple_of(config.pbt.checkpoint_every);
        if checkpoint {
            for d in decisions.iter_mut() {
                d.0 = PbtAction::Upload;
            }
        }
        let p = &config.pbt;
        for &b in bottom {
            let redraw = rng.random::<f32>() < p.resample_probability;
            if redraw && !p.redraw_after_copy {
                decisions[b] = (PbtAction::Explore, draw_knobs(&config, &mut rng));
                continue;
            }
            let t = top[rng.random_range(0..top.len())];
            // No draw for a rule that is off, so today's rules consume the same random numbers.
            let perturb = !redraw && p.perturb_probability > 0.0 && rng.random::<f32>() < p.perturb_probability;
            let knobs = if redraw {
                draw_knobs(&config, &mut rng)
            } else if perturb {
                perturbed(&config, &self.knobs[t], &mut rng)
            } else {
                self.knobs[t]
            };
            decisions[b] = (PbtAction::Exploit { from: t as u64 }, knobs);
            decisions[t].0 = PbtAction::Upload;
            marks[b] = (perturb, redraw);
        }
        for (m, (action, knobs)) in decisions.iter().enumerate() {
            if *action != PbtAction::Continue {
                let (perturbed, redrawn) = marks[m];
                self.events.push(PbtEvent {
                    epoch,
                    member: m as u64,
                    action: *action,
                    knobs: *knobs,
                    perturbed,
                    redrawn,
                });
            }
            self.knobs[m] = *knobs;
        }
        tracing::info!(epoch, ranked = ?ranked, events = ?&self.events[self.events.len().saturating_sub(2 * group)..], "pbt decisions");
        self.decisions.insert(epoch, decisions);
    }
}

/// Knobs drawn for a member (at the start, or re-drawn): searched where a controller schedules
/// the knob, from the `pbt.start_*` set where one is given, else over the knob's whole range;
/// the preset's where no controller schedules it.
pub fn draw_knobs(config: &RunConfig, rng: &mut StdRng) -> PbtKnobs {
    let (p, h) = (&config.pbt, &config.hyper);
    // A scheduled knob PBT does not search keeps its starting value; the knobs no controller
    // schedules are not drawn: they follow plain MBPO's schedule.
    let mut knobs = Knobs::initial(h);
    if h.scheduled(Knob::Ratio) {
        let range = p.start_real_ratio.unwrap_or(p.real_ratio_range);
        let [lo, hi] = range.map(f32::ln);
        knobs.real_ratio = (lo + (hi - lo) * rng.random::<f32>()).exp().clamp(range[0], range[1]);
    }
    if h.scheduled(Knob::Policy) {
        let [lo, hi] = p.start_policy_updates.unwrap_or(p.policy_updates_range);
        knobs.policy_updates = rng.random_range(lo..=hi);
    }
    if h.scheduled(Knob::Rollout) {
        knobs.rollout_length = rng.random_range(p.rollout_range[0]..=p.rollout_range[1]);
    }
    knobs.follow_fixed(&config.mbpo.fixed, 0, |knob| h.scheduled(knob));
    let model_train_every = if h.scheduled(Knob::Model) {
        let list = p.start_model_train_every.as_ref().unwrap_or(&p.model_train_every);
        list[rng.random_range(0..list.len())]
    } else {
        config.mbpo.fixed_model_train_every
    };
    PbtKnobs { knobs, model_train_every }
}

/// A copy of `knobs` perturbed as Jaderberg et al. do (`pbt.perturb_probability`): each knob a
/// controller schedules moved by a random one of `pbt.perturb_factors` (the model-training
/// interval one step down or up `pbt.model_train_every`), clamped to its range.
pub fn perturbed(config: &RunConfig, knobs: &PbtKnobs, rng: &mut StdRng) -> PbtKnobs {
    let (p, h) = (&config.pbt, &config.hyper);
    let mut all = *knobs;
    let k = &mut all.knobs;
    let factor = |rng: &mut StdRng| p.perturb_factors[rng.random_range(0..2)];
    if h.scheduled(Knob::Ratio) {
        k.real_ratio = (k.real_ratio * factor(rng)).clamp(p.real_ratio_range[0], p.real_ratio_range[1]);
    }
    let scaled = |x: u32, f: f32, [lo, hi]: [u32; 2]| ((x as f32 * f).round() as u32).clamp(lo, hi);
    if h.scheduled(Knob::Policy) {
        k.policy_updates = scaled(k.policy_updates, factor(rng), p.policy_updates_range);
    }
    if h.scheduled(Knob::Rollout) {
        k.rollout_length = scaled(k.rollout_length, factor(rng), p.rollout_range);
    }
    if h.scheduled(Knob::Model) {
        if let Some(at) = p.model_train_every.iter().position(|&n| n == all.model_train_every) {
            let step = if rng.random::<bool>() { at + 1 } else { at.saturating_sub(1) };
            all.model_train_every = p.model_train_every[step.min(p.model_train_every.len() - 1)];
        }
    }
    all
}

/// The config a member is assigned: the run's, with the member's knobs as its fixed schedule
/// (the worker reads them back with `autombpo_worker::schedulers::pbt::assigned_knobs`).
pub fn member_config(base: &RunConfig, knobs: &PbtKnobs) -> RunConfig {
    let mut c = base.clone();
    knobs.knobs.hold(&mut c.mbpo.fixed);
    c.mbpo.fixed_model_train_every = knobs.model_train_every;
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(population: u32) -> RunConfig {
        let mut c = RunConfig::preset("smoke").unwrap();
        c.pbt.population = population;
        c.pbt.truncation = 0.2;
        c.pbt.resample_probability = 0.0;
        c.mbpo.n_epochs = 3;
        c
    }

    fn report(p: &mut Population, member: u64, epoch: u32, ret: f32) -> PbtReply {
        p.report(&PbtReport { episode: member, attempt: 7, epoch, eval_return: ret }).unwrap()
    }

    #[test]
    fn the_bottom_fifth_copies_the_top_fifth_once_everyone_reported() {
        let mut p = Population::new(&config(10), 1);
        for m in 0..9 {
            assert_eq!(report(&mut p, m, 0, m as f32), PbtReply::Wait { retry_after_ms: 250 });
        }
        let decided: Vec<PbtReply> = (0..10).rev().map(|m| report(&mut p, m, 0, m as f32)).collect();
        let action = |m: u64| match decided[9 - m as usize] {
            PbtReply::Go { action, .. } => action,
            PbtReply::Wait { .. } => panic!("member {m} still waits"),
        };
        for m in [0u64, 1] {
            let PbtAction::Exploit { from } = action(m) else { panic!("member {m} should exploit") };
            assert!(from == 8 || from == 9);
            assert_eq!(action(from), PbtAction::Upload, "the copied member stores its snapshot");
            assert_eq!(p.knobs(m), Some(p.initial_knobs()[from as usize]));
        }
        for m in 2..8 {
            assert_eq!(action(m), PbtAction::Continue);
        }
        // A report of the last epoch never waits and exchanges nothing.
        assert!(matches!(report(&mut p, 3, 2, 1.0), PbtReply::Go { action: PbtAction::Continue, .. }));
    }

    #[test]
    fn decisions_survive_a_restart_and_new_attempts_only_take_knobs() {
        let c = config(3);
        let mut p = Population::new(&c, 5);
        report(&mut p, 0, 0, 1.0);
        report(&mut p, 1, 0, 5.0);
        let third = report(&mut p, 2, 0, 3.0);
        let mut back = Population::from_json(&p.to_json().unwrap(), &c).unwrap();
        assert_eq!(report(&mut back, 2, 0, 3.0), third);
        let PbtReply::Go { action, knobs, .. } = report(&mut back, 0, 0, 1.0) else { panic!() };
        assert_eq!(action, PbtAction::Exploit { from: 1 });
        let again = back.report(&PbtReport { episode: 0, attempt: 99, epoch: 0, eval_return: 2.0 }).unwrap();
        assert_eq!(again, PbtReply::Go { epoch: 0, action: PbtAction::Continue, knobs });
        assert_eq!(back.curves()[1], vec![5.0]);
        assert!(Population::from_json(&p.to_json().unwrap(), &config(4)).is_err());
        // A state whose tables do not fit the population is refused, naming what is wrong.
        let spoiled = |spoil: &dyn Fn(&mut serde_json::Value)| {
            let mut v: serde_json::Value = serde_json::from_str(&p.to_json().unwrap()).unwrap();
            spoil(&mut v);
            match Population::from_json(&v.to_string(), &c) {
                Err(Error::Corrupt(why)) => why,
                other => panic!("{other:?}"),
            }
        };
        assert!(spoiled(&|v| drop(v["knobs"].as_array_mut().unwrap().pop())).contains("knob sets"));
        assert!(spoiled(&|v| drop(v["reports"].as_array_mut().unwrap().pop())).contains("reports"));
        assert!(spoiled(&|v| drop(v["reports"][0].as_array_mut().unwrap().pop())).contains("reports"));
        let stray_event = |v: &mut serde_json::Value| {
            let knobs = v["initial"][0].clone();
            let event = serde_json::json!({"epoch": 0, "member": 99, "action": "Continue", "knobs": knobs});
            v["events"].as_array_mut().unwrap().push(event);
        };
        assert!(spoiled(&stray_event).contains("member 99"));
    }

    #[test]
    fn bad_reports_are_refused() {
        let mut p = Population::new(&config(3), 0);
        let bad = |episode, epoch, eval_return| PbtReport { episode, attempt: 1, epoch, eval_return };
        assert_eq!(p.report(&bad(3, 0, 1.0)), Err(ReportError::UnknownMember(3)));
        assert!(matches!(p.report(&bad(0, 3, 1.0)), Err(ReportError::BadEpoch { .. })));
        assert!(matches!(p.report(&bad(0, 0, f32::NAN)), Err(ReportError::NonFinite(_))));
    }

    /// Protocol 3's rules (docs/study/PROTOCOL-3.md, "PBT") on the study preset.
    fn protocol_three() -> RunConfig {
        let mut c = RunConfig::preset("study-pendulum").unwrap();
        let p = &mut c.pbt;
        (p.population, p.resample_probability, p.perturb_probability, p.redraw_after_copy) = (10, 0.25, 1.0, true);
        p.start_real_ratio = Some([0.025, 0.1]);
        p.start_policy_updates = Some([16, 20]);
        p.start_model_train_every = Some(vec![25, 50, 100]);
        c.mbpo.n_epochs = 3;
        c
    }

    #[test]
    fn protocol_three_starts_near_the_schedule_and_perturbs_or_redraws_every_copy() {
        let c = protocol_three();
        c.validate().unwrap();
        let near = |k: &PbtKnobs| {
            (0.025..=0.1).contains(&k.knobs.real_ratio)
                && (16..=20).contains(&k.knobs.policy_updates)
                && [25, 50, 100].contains(&k.model_train_every)
                && k.knobs.rollout_length == 1
        };
        let (mut perturbed, mut redrawn) = (0, 0);
        for seed in 0..40 {
            let mut p = Population::new(&c, seed);
            assert!(p.initial_knobs().iter().all(near), "seed {seed}: {:?}", p.initial_knobs());
            for m in 0..10 {
                report(&mut p, m, 0, m as f32);
            }
            let events = p.events().to_vec();
            let copies: Vec<&PbtEvent> =
                events.iter().filter(|e| matches!(e.action, PbtAction::Exploit { .. })).collect();
            assert_eq!(copies.len(), 2, "the bottom 2 of 10 take a top member's state, re-drawn or not");
            for e in copies {
                let PbtAction::Exploit { from } = e.action else { unreachable!() };
                assert!(from == 8 || from == 9, "copied from the top 2");
                assert!(e.perturbed != e.redrawn, "each copy is perturbed or re-drawn: {e:?}");
                let top = p.initial_knobs()[from as usize];
                if e.redrawn {
                    redrawn += 1;
                    assert!(near(&e.knobs));
                    continue;
                }
                perturbed += 1;
                let ratio = e.knobs.knobs.real_ratio / top.knobs.real_ratio;
                assert!((ratio - 0.8).abs() < 1e-5 || (ratio - 1.2).abs() < 1e-5, "β × 0.8 or 1.2: {ratio}");
                let g = [0.8f32, 1.2].map(|f| ((top.knobs.policy_updates as f32 * f).round() as u32).clamp(1, 20));
                assert!(
                    g.contains(&e.knobs.knobs.policy_updates),
                    "G {} from {}",
                    e.knobs.knobs.policy_updates,
                    top.knobs.policy_updates
                );
                let list = [25, 50, 100, 200];
                let at = list.iter().position(|&n| n == top.model_train_every).unwrap();
                let step = list.iter().position(|&n| n == e.knobs.model_train_every).unwrap();
                assert!(step.abs_diff(at) == 1 || (at == 0 && step == 0), "one step along the intervals");
                assert_eq!(e.knobs.knobs.rollout_length, 1, "k is not searched");
            }
        }
        // 80 copies at 0.25: both kinds happen (the chance of either count being 0 is < 1e-9).
        assert!(perturbed > 0 && redrawn > 0 && perturbed + redrawn == 80, "{perturbed} perturbed, {redrawn} re-drawn");
    }

    #[test]
    fn rules_left_at_their_defaults_stay_out_of_the_resolved_config() {
        let text = RunConfig::preset("study-pendulum").unwrap().to_toml();
        assert!(!["perturb", "redraw", "start_", "member_seeds"].iter().any(|f| text.contains(f)), "{text}");
        let text = protocol_three().to_toml();
        assert!(["perturb_probability", "redraw_after_copy", "start_model_train_every"]
            .iter()
            .all(|f| text.contains(f)));
        let back = RunConfig::resolve_over(RunConfig::default(), Some(&text), &[]).unwrap();
        assert_eq!(back.pbt, protocol_three().pbt);
    }

    #[test]
    fn bad_protocol_rules_are_refused_by_name() {
        let refused = |spoil: &dyn Fn(&mut RunConfig)| {
            let mut c = protocol_three();
            spoil(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(refused(&|c| c.pbt.perturb_probability = 1.5).contains("pbt.perturb_probability"));
        assert!(refused(&|c| c.pbt.perturb_factors = [0.0, 1.2]).contains("pbt.perturb_factors"));
        assert!(refused(&|c| c.pbt.start_real_ratio = Some([0.001, 0.1])).contains("pbt.start_real_ratio"));
        assert!(refused(&|c| c.pbt.start_policy_updates = Some([16, 30])).contains("pbt.start_policy_updates"));
        assert!(refused(&|c| c.pbt.start_model_train_every = Some(vec![30])).contains("pbt.start_model_train_every"));
        assert!(refused(&|c| c.pbt.member_seeds = vec![1, 2]).contains("pbt.member_seeds"));
    }

    #[test]
    fn drawn_knobs_stay_in_range_and_unscheduled_ones_keep_the_preset() {
        let mut c = RunConfig::preset("paper-hopper").unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        for _ in 0..200 {
            let k = draw_knobs(&c, &mut rng);
            assert!((0.01..=1.0).contains(&k.knobs.real_ratio));
            assert!((1..=20).contains(&k.knobs.policy_updates) && (1..=15).contains(&k.knobs.rollout_length));
            assert!(c.pbt.model_train_every.contains(&k.model_train_every));
        }
        c.hyper.controllers = vec![vec![Knob::Policy]];
        let k = draw_knobs(&c, &mut rng);
        assert_eq!((k.knobs.real_ratio, k.knobs.rollout_length, k.model_train_every), (0.05, 1, 250));
        let mc = member_config(&c, &k);
        assert_eq!((mc.mbpo.fixed.policy_updates, mc.mbpo.fixed.rollout_max), (k.knobs.policy_updates, 1));
    }
}
