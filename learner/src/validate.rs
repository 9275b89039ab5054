//! What a worker submits is checked before it is stored or can reach a gradient: a trajectory
//! with a non-finite or out-of-range value, or a decision that does not fit this run's
//! controllers, is refused whole (one bad value makes the whole episode suspect). A step holds
//! one state and one action per controller; an action without heads is no decision.

use autombpo_proto::{RunConfig, RunMode, Trajectory};

/// No per-hyper-step reward of a sane run comes near this: it is an eval return's gap to the
/// baseline over `reward_scale` (≥ 1) plus a small bonus.
pub const MAX_ABS_REWARD: f32 = 1e6;

/// Why `trajectory` cannot be accepted from a worker of this run, if it cannot.
pub fn check_trajectory(config: &RunConfig, t: &Trajectory) -> Result<(), String> {
    let epochs = match t.mode {
        RunMode::Eval => config.mbpo.eval_epochs,
        _ => config.mbpo.n_epochs,
    } as usize;
    if t.epoch_returns.len() > epochs {
        return Err(format!("{} epoch returns, the run has {epochs} epochs", t.epoch_returns.len()));
    }
    if let Some(e) = t.epoch_returns.0.iter().position(|r| !r.is_finite()) {
        return Err(format!("epoch {e}'s return is not finite"));
    }
    if t.model_errors.0.iter().any(|e| !e.is_finite() || *e < 0.0) {
        return Err("a model error is negative or not finite".into());
    }
    let controllers = &config.hyper.controllers;
    for (i, s) in t.steps.iter().enumerate() {
        let bad = |what: String| Err(format!("hyper-step {i}: {what}"));
        if !s.reward.is_finite() || s.reward.abs() > MAX_ABS_REWARD {
            return bad(format!("reward {} is not finite or beyond ±{MAX_ABS_REWARD}", s.reward));
        }
        if !(s.knobs.real_ratio.is_finite() && (0.0..=1.0).contains(&s.knobs.real_ratio)) {
            return bad(format!("real ratio {} is outside [0, 1]", s.knobs.real_ratio));
        }
        if s.actions.len() != controllers.len() || s.states.len() != controllers.len() {
            return bad(format!(
                "{} actions and {} states for {} controllers",
                s.actions.len(),
                s.states.len(),
                controllers.len()
            ));
        }
        for (c, (action, state)) in s.actions.iter().zip(&s.states).enumerate() {
            if state.len() != config.hyper.state_dim(c) || state.0.iter().any(|x| !x.is_finite()) {
                return bad(format!("controller {c}'s state has {} features or a non-finite one", state.len()));
            }
            let knobs = &controllers[c];
            // No decision: an unanswered step, or a controller that acts only at epoch starts.
            if action.heads.is_empty() && action.logps.is_empty() {
                continue;
            }
            if action.heads.len() != knobs.len() || action.logps.len() != knobs.len() {
                return bad(format!(
                    "controller {c}: {} heads and {} log-probs for {} knobs",
                    action.heads.len(),
                    action.logps.len(),
                    knobs.len()
                ));
            }
            if let Some((h, k)) = action.heads.iter().zip(knobs).find(|(h, k)| **h as usize >= k.n_actions()) {
                return bad(format!("controller {c}: action {h} of {k:?} is beyond its {} choices", k.n_actions()));
            }
            if let Some(l) = action.logps.iter().find(|l| !(l.is_finite() && **l <= 0.0)) {
                return bad(format!("controller {c}: log-prob {l} is not a finite log-probability"));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use autombpo_proto::messages::ControllerAction;
    use autombpo_proto::{F32s, HyperStep, Knob, Knobs};

    use super::*;

    fn trajectory(config: &RunConfig) -> Trajectory {
        let step = HyperStep {
            epoch: 0,
            env_steps: 0,
            states: vec![F32s(vec![0.5; config.hyper.state_dim(0)])],
            actions: vec![ControllerAction { heads: vec![1; config.hyper.controllers[0].len()], logps: vec![-0.7; 3] }],
            answered: true,
            policy_version: 0,
            reward: 0.1,
            knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 20.0), (Knob::Rollout, 1.0)]),
            model_trained: true,
        };
        Trajectory {
            run: "r".into(),
            episode: 0,
            attempt: 0,
            worker: "w".into(),
            mode: RunMode::Train,
            env: config.env.name.clone(),
            seed: 0,
            complete: true,
            steps: vec![step],
            epoch_returns: F32s(vec![-300.0]),
            env_failovers: 0,
            model_errors: F32s(vec![0.1]),
        }
    }

    /// What a refusal must name, and how to spoil a good trajectory.
    type Case = (&'static str, fn(&mut Trajectory));

    #[test]
    fn every_non_finite_or_out_of_range_value_is_refused_with_its_place() {
        let config = RunConfig::preset("study-pendulum").unwrap();
        let good = trajectory(&config);
        assert_eq!(check_trajectory(&config, &good), Ok(()));
        let cases: Vec<Case> = vec![
            ("reward", |t| t.steps[0].reward = f32::NAN),
            ("reward", |t| t.steps[0].reward = 1e9),
            ("log-prob", |t| t.steps[0].actions[0].logps[1] = 0.5),
            ("log-prob", |t| t.steps[0].actions[0].logps[0] = f32::NEG_INFINITY),
            ("log-probs", |t| t.steps[0].actions[0].logps.pop().map(drop).unwrap_or(())),
            ("beyond", |t| t.steps[0].actions[0].heads[0] = 99),
            ("state", |t| t.steps[0].states[0].0[0] = f32::INFINITY),
            ("state", |t| t.steps[0].states[0].0.push(0.0)),
            ("controllers", |t| t.steps[0].states.clear()),
            ("real ratio", |t| t.steps[0].knobs.real_ratio = 1.5),
            ("return", |t| t.epoch_returns.0[0] = f32::NAN),
            ("epoch returns", |t| t.epoch_returns.0 = vec![0.0; 50]),
            ("model error", |t| t.model_errors.0[0] = -1.0),
        ];
        for (what, spoil) in cases {
            let mut bad = good.clone();
            spoil(&mut bad);
            let refused = check_trajectory(&config, &bad).expect_err(what);
            assert!(refused.contains(what), "{what}: {refused}");
        }
        // An unanswered step carries its states and no decision.
        let mut unanswered = good.clone();
        unanswered.steps[0].answered = false;
        unanswered.steps[0].actions[0] = ControllerAction { heads: vec![], logps: vec![] };
        assert_eq!(check_trajectory(&config, &unanswered), Ok(()));
    }
}
