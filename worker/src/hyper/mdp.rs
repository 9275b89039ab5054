//! AutoMBPO's hyper-MDP (Lai et al. 2021, §3 and Appendix C): the hyper-state, the action heads
//! and how each moves MBPO's knobs, and both terms of the reward, as pure functions of numbers.
//! [`super::HyperScheduler`] gathers the measurements, asks the learner and applies what these
//! return; the learner's half, the return-to-go PPO uses as each action's advantage, is
//! `autombpo_learner::controller::returns_to_go`.
//!
//! State features, in order: training progress N_real (optional), model loss (optional), value
//! loss, policy-shift error, latest evaluation return, then the current values of the knobs the
//! controller sees ([`HyperConfig::state_knobs`], each its [`Knob::feature`]: β raw, G / G_max,
//! k / k_max, in head order).
//! The four measured features are min-max scaled by the env's ranges, (x − lo) / (hi − lo), and
//! clipped to [−1, 1].
//!
//! Reward: at each hyper-step whose action decides on model training, −bonus for training and
//! +bonus for skipping (the authors' `mbpo.py`); at an epoch's end, (eval_return −
//! baseline[epoch]) / reward_scale, added to that epoch's last hyper-step.
//!
//! Knobs that no controller schedules follow plain MBPO's schedule ([`Knobs::follow_fixed`]): β
//! and G stay at its values, k follows its ramp, and the model is trained every
//! `fixed_model_train_every` steps.

use autombpo_proto::config::HyperConfig;
use autombpo_proto::{ControllerAction, Knob};

use crate::mbpo::{Error, Knobs, Result, StepContext};
use crate::schedulers::fixed::FixedScheduler;

/// The measured quantities behind a hyper-state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measurements {
    /// Training progress in [0, 1].
    pub progress: f32,
    pub model_loss: f32,
    pub value_loss: f32,
    pub policy_shift: f32,
    pub eval_return: f32,
}

fn scale(x: f32, range: [f32; 2]) -> f32 {
    if !x.is_finite() {
        return if x > 0.0 { 1.0 } else { -1.0 };
    }
    ((x - range[0]) / (range[1] - range[0])).clamp(-1.0, 1.0)
}

/// Controller `c`'s hyper-state vector.
pub fn hyper_state(hyper: &HyperConfig, c: usize, m: &Measurements, knobs: &Knobs) -> Vec<f32> {
    let mut state = Vec::with_capacity(hyper.state_dim(c));
    if hyper.feature_progress {
        state.push(m.progress.clamp(0.0, 1.0));
    }
    if hyper.feature_model_loss {
        state.push(scale(m.model_loss, hyper.model_loss_range));
    }
    state.push(scale(m.value_loss, hyper.value_loss_range));
    state.push(scale(m.policy_shift, hyper.policy_shift_range));
    state.push(scale(m.eval_return, hyper.return_range));
    state.extend(hyper.state_knobs(c).into_iter().filter_map(|knob| knob.feature(hyper, knobs)));
    state
}

/// N_real: epoch/n_epochs + step_in_epoch/(epoch_length·n_epochs).
pub fn progress(ctx: &StepContext) -> f32 {
    let n = ctx.n_epochs.max(1) as f32;
    ctx.epoch as f32 / n + ctx.step_in_epoch as f32 / (ctx.epoch_length.max(1) as f32 * n)
}

/// Whether the controllers act at this step: every τ real steps of an epoch, from its first.
pub fn is_hyper_step(hyper: &HyperConfig, ctx: &StepContext) -> bool {
    ctx.step_in_epoch.is_multiple_of(hyper.hyper_step)
}

/// The knobs at a run's start: a scheduled knob starts at the hyper-MDP's initial value,
/// the others at plain MBPO's (`fixed`).
pub fn initial_knobs(hyper: &HyperConfig, fixed: &FixedScheduler) -> Knobs {
    // The authors start G at 10 only when a controller schedules it (`mbpo.py`).
    fixed.start(Knobs::initial(hyper), |knob| hyper.scheduled(knob))
}

/// Applies one head's action to the knobs ([`Knob::apply`]); returns whether the model is to be
/// trained. A per-epoch knob (k) changes only at an epoch's start (`epoch_start`), where MBPO
/// reads it.
pub fn apply_head(hyper: &HyperConfig, knob: Knob, action: u32, knobs: &mut Knobs, epoch_start: bool) -> bool {
    if knob.per_epoch() && !epoch_start {
        return false;
    }
    knob.apply(hyper, action, knobs)
}

/// The reward of one model-training decision: training costs the bonus, skipping earns it.
pub fn model_decision_reward(hyper: &HyperConfig, train: bool) -> f32 {
    if train {
        -hyper.model_decision_bonus
    } else {
        hyper.model_decision_bonus
    }
}

/// The reward of an epoch: its evaluation return against the baseline's at the same epoch
/// (the baseline's last epoch past its end), scaled.
pub fn epoch_reward(hyper: &HyperConfig, eval_return: f32, baseline: &[f32], epoch: u32) -> f32 {
    let base = baseline.get(epoch as usize).or(baseline.last()).copied().unwrap_or(0.0);
    (eval_return - base) / hyper.reward_scale
}

/// What one hyper-action did.
#[derive(Debug, Clone, PartialEq)]
pub struct Applied {
    /// The model-training decision, where a head made one.
    pub train_model: Option<bool>,
    /// The hyper-step's reward so far: the model decisions' terms.
    pub reward: f32,
    /// The actions as recorded for PPO: an action with no effect is recorded empty.
    pub actions: Vec<ControllerAction>,
}

/// Checks every controller's action against its heads, then applies them to the knobs in
/// controller order: a malformed action changes nothing.
pub fn apply_actions(
    hyper: &HyperConfig,
    actions: Vec<ControllerAction>,
    knobs: &mut Knobs,
    epoch_start: bool,
) -> Result<Applied> {
    if actions.len() != hyper.controllers.len() {
        return Err(Error::invalid("hyper-action", "wrong number of controllers"));
    }
    for (knobs_of, action) in hyper.controllers.iter().zip(&actions) {
        if action.heads.len() != knobs_of.len() || action.logps.len() != knobs_of.len() {
            return Err(Error::invalid("hyper-action", "wrong number of heads"));
        }
        if knobs_of.iter().zip(&action.heads).any(|(knob, &head)| head as usize >= knob.n_actions()) {
            return Err(Error::invalid("hyper-action", "action index out of range"));
        }
    }
    let mut applied = Applied { train_model: None, reward: 0.0, actions: Vec::with_capacity(actions.len()) };
    for (knobs_of, action) in hyper.controllers.iter().zip(actions) {
        for (&knob, &head) in knobs_of.iter().zip(&action.heads) {
            let train = apply_head(hyper, knob, head, knobs, epoch_start);
            if knob == Knob::Model {
                applied.train_model = Some(train);
                applied.reward += model_decision_reward(hyper, train);
            }
        }
        // A controller of per-epoch knobs only (k) acts once per epoch; elsewhere its action has
        // no effect.
        let inert = !epoch_start && knobs_of.iter().all(|k| k.per_epoch());
        applied.actions.push(if inert { ControllerAction { heads: vec![], logps: vec![] } } else { action });
    }
    Ok(applied)
}

#[cfg(test)]
mod tests {
    use super::*;
    use autombpo_proto::RunConfig;

    fn knobs() -> Knobs {
        Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 10.0), (Knob::Rollout, 1.0)])
    }

    fn action(heads: &[u32]) -> ControllerAction {
        ControllerAction { heads: heads.to_vec(), logps: vec![-0.5; heads.len()] }
    }

    #[test]
    fn hyper_state_is_scaled_clipped_and_ordered() {
        let hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        let m = Measurements {
            progress: 0.25,
            model_loss: 0.005,
            value_loss: 250.0,
            policy_shift: -1.0,
            eval_return: 1500.0,
        };
        let state = hyper_state(&hyper, 0, &m, &knobs());
        // progress, model 0.005/0.01, value 250/100 → clipped 1, shift −0.1, return 0.5, then
        // the one knob the [model, ratio] controller schedules: β
        let expected = [0.25, 0.5, 1.0, -0.1, 0.5, 0.05];
        assert_eq!(state.len(), hyper.state_dim(0));
        for (got, want) in state.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{state:?} vs {expected:?}");
        }
        let ant = RunConfig::preset("paper-ant").unwrap().hyper;
        let state = hyper_state(&ant, 0, &Measurements { value_loss: 5.0, policy_shift: 200.0, ..m }, &knobs());
        assert!((state[2] - 0.25).abs() < 1e-6 && state[3] == 1.0);
        let nan = hyper_state(&hyper, 0, &Measurements { value_loss: f32::INFINITY, ..m }, &knobs());
        assert_eq!(nan[2], 1.0);
        // PyBullet's [model, policy, ratio]: G/20 then β, in head order.
        let bullet = RunConfig::preset("paper-hopperbullet").unwrap().hyper;
        assert_eq!(hyper_state(&bullet, 0, &m, &knobs())[5..], [0.5, 0.05]);
        // A later controller of the staged scheme sees controller 0's knobs, then its own.
        let staged =
            HyperConfig { controllers: vec![vec![Knob::Model, Knob::Ratio], vec![Knob::Rollout]], ..ant.clone() };
        let later = hyper_state(&staged, 1, &m, &knobs());
        assert_eq!(later.len(), 7);
        assert!((later[5] - 0.05).abs() < 1e-6 && (later[6] - 1.0 / 25.0).abs() < 1e-6, "{later:?}");
    }

    #[test]
    fn ablated_state_drops_progress_and_model_loss() {
        let mut hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        hyper.feature_progress = false;
        hyper.feature_model_loss = false;
        let state = hyper_state(&hyper, 0, &Measurements { eval_return: 3000.0, ..Default::default() }, &knobs());
        assert_eq!(state.len(), 4);
        assert_eq!(state[2], 1.0);
    }

    #[test]
    fn progress_counts_epochs_and_steps() {
        let ctx = StepContext { epoch: 3, step_in_epoch: 500, total_steps: 8500, n_epochs: 10, epoch_length: 1000 };
        assert!((progress(&ctx) - 0.35).abs() < 1e-6);
    }

    #[test]
    fn hyper_steps_and_the_fixed_cadence_follow_their_periods() {
        let config = RunConfig::preset("paper-hopper").unwrap();
        let at = |epoch, step_in_epoch| StepContext {
            epoch,
            step_in_epoch,
            total_steps: 0,
            n_epochs: 10,
            epoch_length: config.mbpo.epoch_length,
        };
        let tau = config.hyper.hyper_step;
        assert!(is_hyper_step(&config.hyper, &at(2, 0)) && is_hyper_step(&config.hyper, &at(2, tau)));
        assert!(!is_hyper_step(&config.hyper, &at(2, tau - 1)));
        let (every, fixed) = (config.mbpo.fixed_model_train_every, FixedScheduler::new(&config.mbpo));
        assert!(fixed.trains(&at(1, 0)) && fixed.trains(&at(0, every)));
        assert!(!fixed.trains(&at(0, every + 1)));
    }

    #[test]
    fn scheduled_knobs_start_at_the_hyper_mdps_values() {
        let config = RunConfig::preset("paper-hopperbullet").unwrap();
        let fixed = FixedScheduler::new(&config.mbpo);
        let start = initial_knobs(&config.hyper, &fixed);
        assert_eq!(start.real_ratio, config.hyper.initial_real_ratio);
        assert_eq!(start.policy_updates, config.hyper.initial_policy_updates);
        assert_eq!(start.rollout_length, config.mbpo.fixed.rollout_length(0), "k is not scheduled there");
        let mut plain = config.hyper.clone();
        plain.controllers = vec![vec![Knob::Model]];
        let start = initial_knobs(&plain, &fixed);
        assert_eq!(
            (start.real_ratio, start.policy_updates),
            (config.mbpo.fixed.real_ratio, config.mbpo.fixed.policy_updates)
        );
    }

    #[test]
    fn actions_move_knobs_within_bounds() {
        let hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        let mut k = Knobs::with(&[(Knob::Ratio, 0.9), (Knob::Policy, 20.0), (Knob::Rollout, 15.0)]);
        apply_head(&hyper, Knob::Ratio, 2, &mut k, true);
        assert_eq!(k.real_ratio, 1.0);
        apply_head(&hyper, Knob::Ratio, 0, &mut k, true);
        assert!((k.real_ratio - 1.0 / 1.2).abs() < 1e-6);
        apply_head(&hyper, Knob::Policy, 2, &mut k, true);
        assert_eq!(k.policy_updates, 20);
        apply_head(&hyper, Knob::Rollout, 2, &mut k, true);
        assert_eq!(k.rollout_length, 15);
        apply_head(&hyper, Knob::Rollout, 0, &mut k, false);
        assert_eq!(k.rollout_length, 15, "k changes only at an epoch's start");
        apply_head(&hyper, Knob::Rollout, 0, &mut k, true);
        assert_eq!(k.rollout_length, 14);
        let mut low = Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 1.0), (Knob::Rollout, 1.0)]);
        apply_head(&hyper, Knob::Policy, 0, &mut low, true);
        apply_head(&hyper, Knob::Rollout, 0, &mut low, true);
        assert_eq!((low.policy_updates, low.rollout_length), (1, 1));
        assert!(apply_head(&hyper, Knob::Model, 1, &mut low, false));
        assert!(!apply_head(&hyper, Knob::Model, 0, &mut low, false));
    }

    #[test]
    fn rewards_follow_the_authors_formulas() {
        let hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        assert_eq!(model_decision_reward(&hyper, true), -0.05);
        assert_eq!(model_decision_reward(&hyper, false), 0.05);
        let baseline = [100.0, 400.0];
        assert!((epoch_reward(&hyper, 700.0, &baseline, 1) - 300.0 / hyper.reward_scale).abs() < 1e-6);
        // Past the baseline's end its last epoch stands; with none, the return itself.
        assert!((epoch_reward(&hyper, 700.0, &baseline, 9) - 300.0 / hyper.reward_scale).abs() < 1e-6);
        assert!((epoch_reward(&hyper, 700.0, &[], 0) - 700.0 / hyper.reward_scale).abs() < 1e-6);
    }

    #[test]
    fn applied_actions_move_knobs_decide_training_and_earn_the_bonus() {
        let hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        let mut k = knobs();
        let applied = apply_actions(&hyper, vec![action(&[1, 2])], &mut k, false).unwrap();
        assert_eq!(applied.train_model, Some(true));
        assert_eq!(applied.reward, -hyper.model_decision_bonus);
        assert!((k.real_ratio - 0.05 * hyper.ratio_factor).abs() < 1e-6);
        assert_eq!(applied.actions, vec![action(&[1, 2])]);
        let skipped = apply_actions(&hyper, vec![action(&[0, 1])], &mut k, false).unwrap();
        assert_eq!((skipped.train_model, skipped.reward), (Some(false), hyper.model_decision_bonus));
        // A rollout-only controller's action counts only at an epoch's start.
        let staged = HyperConfig { controllers: vec![vec![Knob::Model, Knob::Ratio], vec![Knob::Rollout]], ..hyper };
        let mid = apply_actions(&staged, vec![action(&[0, 1]), action(&[2])], &mut k, false).unwrap();
        assert!(mid.actions[1].heads.is_empty() && k.rollout_length == 1);
        let start = apply_actions(&staged, vec![action(&[0, 1]), action(&[2])], &mut k, true).unwrap();
        assert_eq!((start.actions[1].heads.len(), k.rollout_length), (1, 2));
    }

    #[test]
    fn malformed_actions_are_refused_and_change_nothing() {
        let hyper = RunConfig::preset("paper-hopper").unwrap().hyper;
        let mut k = knobs();
        let staged =
            HyperConfig { controllers: vec![vec![Knob::Model, Knob::Ratio], vec![Knob::Rollout]], ..hyper.clone() };
        assert!(apply_actions(&staged, vec![action(&[1, 2]), action(&[3])], &mut k, true).is_err());
        for bad in [vec![], vec![action(&[1])], vec![action(&[1, 3])], vec![action(&[1, 1]), action(&[1, 1])]] {
            assert!(apply_actions(&hyper, bad.clone(), &mut k, true).is_err(), "{bad:?}");
        }
        let mut wrong_logps = action(&[1, 1]);
        wrong_logps.logps.pop();
        assert!(apply_actions(&hyper, vec![wrong_logps], &mut k, true).is_err());
        assert_eq!(k, knobs());
    }
}
