//! Model rollouts of a trained model follow the real dynamics.

mod common;

use autombpo_worker::mbpo::{Agent, Compute, Env};
use common::{pendulum_config, Pendulum};

/// Pendulum-v1's dynamics and reward from an observation and an action in [-1, 1].
fn truth(obs: &[f32], a: f32) -> ([f32; 3], f32) {
    let (th, dot) = (obs[1].atan2(obs[0]), obs[2]);
    let u = 2.0 * a;
    let new_dot = (dot + (15.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
    let new_th = th + new_dot * 0.05;
    ([new_th.cos(), new_th.sin(), new_dot], -(th * th + 0.1 * dot * dot + 0.001 * u * u))
}

/// After one training on 2000 random-action transitions (up to 300 epochs), a k = 3 rollout of
/// 2000 states writes 6000 transitions (Pendulum never terminates) whose sampled next states
/// are within MSE 2e-3 of the true dynamics and whose sampled rewards have an MSE below 10%
/// of the reward variance. Measured: next-state MSE ≈ 5e-4, reward MSE ≈ 0.35 of variance ≈ 9.
#[test]
fn rollouts_follow_the_true_dynamics() {
    let mut config = pendulum_config();
    config.mbpo.rollout_batch_size = 2000;
    config.model.patience = 300;
    config.model.max_train_epochs = 300;
    let mut agent = Agent::new(&config, 3, 1, "Pendulum-v1", Compute::cpu(1), 3).unwrap();
    let mut env = Pendulum::new();
    let mut obs = env.reset(Some(1)).unwrap();
    for _ in 0..2000 {
        let (a, logp) = agent.random_action();
        let t = env.step(&env.spec().scale_action(&a).unwrap()).unwrap();
        agent.store(&obs, &a, t.reward, &t.obs, t.terminated, logp).unwrap();
        obs = if t.done() { env.reset(None).unwrap() } else { t.obs };
    }
    agent.train_model().unwrap();
    let stats = agent.rollout(3).unwrap();
    assert_eq!((stats.start_states, stats.transitions, stats.steps, stats.non_finite), (2000, 6000, 3, 0));

    let pool = agent.model_pool().stored();
    let host = |t: tch::Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
    let (o, a, r, n, d) =
        (host(pool.obs()), host(pool.act()), host(pool.reward()), host(pool.next_obs()), host(pool.done()));
    assert!(d.iter().all(|&x| x == 0.0));
    let m = r.len();
    let (mut err_next, mut err_reward) = (0.0f64, 0.0f64);
    let mut rewards = Vec::with_capacity(m);
    for i in 0..m {
        let (next, reward) = truth(&o[3 * i..3 * i + 3], a[i]);
        err_next += (0..3).map(|k| ((next[k] - n[3 * i + k]) as f64).powi(2)).sum::<f64>() / 3.0;
        err_reward += ((reward - r[i]) as f64).powi(2);
        rewards.push(reward as f64);
    }
    let (err_next, err_reward) = (err_next / m as f64, err_reward / m as f64);
    let mean = rewards.iter().sum::<f64>() / m as f64;
    let var = rewards.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / m as f64;
    eprintln!("sampled next-state MSE {err_next:.2e}, reward MSE {err_reward:.3} (reward variance {var:.2})");
    assert!(err_next < 2e-3, "next-state MSE {err_next}");
    assert!(err_reward < 0.1 * var, "reward MSE {err_reward}, variance {var}");
}
