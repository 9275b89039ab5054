//! Snapshot and restore of a whole MBPO instance (PBT's exploit step, crash recovery): the
//! restored agent continues exactly as the original, and a snapshot of other shapes is refused.

mod common;

use autombpo_proto::config::{FixedSchedule, RunConfig};
use autombpo_worker::mbpo::{Agent, AgentState, Compute, Env};
use common::{tiny_config, Pendulum};

fn tiny() -> RunConfig {
    let mut c = tiny_config();
    c.mbpo.fixed = FixedSchedule { rollout_min: 2, rollout_max: 2, ..c.mbpo.fixed };
    c
}

fn agent(config: &RunConfig, seed: u64) -> Agent {
    Agent::new(config, 3, 1, "Pendulum-v1", Compute::cpu(1), seed).unwrap()
}

/// An agent in the middle of a run: real data, a trained model, a model pool and SAC updates
/// behind it, so that every part of the state differs from a fresh agent's.
fn trained(config: &RunConfig, seed: u64) -> Agent {
    let mut a = agent(config, seed);
    let mut env = Pendulum::new();
    let mut obs = env.reset(Some(seed)).unwrap();
    for step in 0..300 {
        let (action, logp) = if step < 100 { a.random_action() } else { a.act(&obs).unwrap() };
        let t = env.step(&env.spec().scale_action(&action).unwrap()).unwrap();
        a.store(&obs, &action, t.reward, &t.obs, t.terminated, logp).unwrap();
        obs = if t.done() { env.reset(None).unwrap() } else { t.obs };
        if step == 150 {
            a.train_model().unwrap();
        }
        if step > 150 && step % 50 == 0 {
            a.rollout(2).unwrap();
        }
        if step >= 100 {
            a.update_policy(0.5).unwrap();
        }
    }
    a
}

/// What the next steps of an agent produce: SAC stats, an action, a rollout, model loss.
fn next_steps(a: &mut Agent) -> (Vec<String>, Vec<f32>) {
    let mut log = Vec::new();
    for _ in 0..3 {
        log.push(format!("{:?}", a.update_policy(0.5).unwrap()));
    }
    log.push(format!("{:?}", a.rollout(2).unwrap().transitions));
    log.push(format!("{:?}", a.model_loss()));
    log.push(format!("{} {} {}", a.sac_updates(), a.model_trainings(), a.model_pool().capacity()));
    let (action, _) = a.act(&[0.3, -0.2, 0.9]).unwrap();
    (log, action)
}

#[test]
fn snapshot_restore_continue_gives_the_same_next_sac_update() {
    let config = tiny();
    let mut original = trained(&config, 3);
    let bytes = original.snapshot().unwrap().to_bytes();
    // A different seed and no history: everything must come from the snapshot.
    let mut restored = agent(&config, 99);
    restored.restore(&AgentState::from_bytes(&bytes).unwrap()).unwrap();
    assert_eq!(restored.real_buffer().len(), original.real_buffer().len());
    assert_eq!(restored.model_pool().len(), original.model_pool().len());
    assert_eq!(restored.model().elites(), original.model().elites());
    let (expected, expected_action) = next_steps(&mut original);
    let (got, got_action) = next_steps(&mut restored);
    assert_eq!(got, expected);
    assert_eq!(got_action, expected_action);
}

#[test]
fn a_snapshot_of_other_shapes_is_refused_and_leaves_the_agent_as_it_was() {
    let config = tiny();
    let source = trained(&config, 4);
    let state = source.snapshot().unwrap();
    let mut wider = config.clone();
    wider.sac.hidden = vec![32, 32];
    let mut other = agent(&wider, 5);
    let before = format!("{:?}", other.update_policy_probe());
    let err = other.restore(&state).unwrap_err().to_string();
    assert!(err.contains("shape"), "{err}");
    assert_eq!(format!("{:?}", other.update_policy_probe()), before);

    let mut other_env = Agent::new(&config, 4, 1, "Pendulum-v1", Compute::cpu(1), 0).unwrap();
    assert!(other_env.restore(&state).unwrap_err().to_string().contains("obs_dim"));

    let mut truncated = state.to_bytes();
    truncated.truncate(truncated.len() / 2);
    assert!(AgentState::from_bytes(&truncated).is_err());
}

/// A deterministic read of an agent's networks that changes no state.
trait Probe {
    fn update_policy_probe(&self) -> Vec<f32>;
}

impl Probe for Agent {
    fn update_policy_probe(&self) -> Vec<f32> {
        self.act_deterministic(&[0.1, 0.2, 0.3], 1).unwrap()
    }
}
