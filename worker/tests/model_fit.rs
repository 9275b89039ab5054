//! The ensemble learns a known nonlinear system; elites are the best members on holdout.

use autombpo_proto::config::ModelConfig;
use autombpo_worker::mbpo::model::TransitionModel;
use autombpo_worker::mbpo::rng::Rng;
use autombpo_worker::mbpo::trainer::{Trainer, TrainingData};
use autombpo_worker::mbpo::Compute;
use tch::{Device, Tensor};

/// A damped-free pendulum-like map: θ' = θ + 0.05·ω', ω' = ω + 0.05·(−10·sin θ + 2a),
/// reward cos θ − 0.1a².
fn system(theta: f32, omega: f32, a: f32) -> ([f32; 2], f32) {
    let omega2 = omega + 0.05 * (-10.0 * theta.sin() + 2.0 * a);
    ([theta + 0.05 * omega2, omega2], theta.cos() - 0.1 * a * a)
}

fn dataset(n: usize, rng: &mut Rng) -> (Tensor, Tensor, Tensor, Tensor) {
    let (mut obs, mut act, mut rew, mut next) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let th = rng.uniform(n, -std::f32::consts::PI, std::f32::consts::PI);
    let om = rng.uniform(n, -3.0, 3.0);
    let a = rng.uniform(n, -1.0, 1.0);
    for i in 0..n {
        let (s, r) = system(th[i], om[i], a[i]);
        obs.extend([th[i], om[i]]);
        act.push(a[i]);
        rew.push(r);
        next.extend(s);
    }
    let n = n as i64;
    (
        Tensor::from_slice(&obs).view([n, 2]),
        Tensor::from_slice(&act).view([n, 1]),
        Tensor::from_slice(&rew).view([n, 1]),
        Tensor::from_slice(&next).view([n, 2]),
    )
}

/// Bound: mean holdout MSE of the elites below 1e-3, 0.5% of the targets' variance (0.21
/// averaged over Δθ, Δω and reward). Measured: 4.0e-4 (members 4e-5 … 1.9e-3) after 64 epochs
/// on 2400 training samples, 3–17 s on one thread (machine load).
#[test]
fn ensemble_fits_a_nonlinear_map() {
    Compute::cpu(1).apply();
    let mut rng = Rng::new(11);
    let config = ModelConfig {
        ensemble_size: 5,
        elites: 3,
        hidden: 64,
        hidden_layers: 3,
        weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 1e-4],
        batch_size: 64,
        max_train_epochs: 200,
        ..ModelConfig::default()
    };
    let mut model = TransitionModel::new(2, 1, &config, &mut rng, Device::Cpu).unwrap();
    let (obs, act, reward, next_obs) = dataset(3000, &mut rng);
    let variance = f64::try_from(
        TransitionModel::targets(&obs, &reward, &next_obs).var_dim(0, true, false).mean(tch::Kind::Float),
    )
    .unwrap();
    let data = TrainingData { obs: &obs, act: &act, reward: &reward, next_obs: &next_obs };
    let stats = Trainer::from_config(&config).train(&mut model, &data, &mut rng).unwrap();
    eprintln!("target variance {variance:.4}, {stats:?}");
    assert!(stats.model_loss < 1e-3, "elite holdout MSE {} (target variance {variance})", stats.model_loss);

    // Elites: the `elites` lowest holdout MSEs, best first, and the model uses them.
    assert_eq!(stats.elites.len(), 3);
    assert_eq!(model.elites(), stats.elites.as_slice());
    let worst_elite = stats.elites.iter().map(|&i| stats.holdout_mse[i]).fold(f64::MIN, f64::max);
    for m in (0..5).filter(|m| !stats.elites.contains(m)) {
        assert!(stats.holdout_mse[m] >= worst_elite, "member {m} beats an elite: {:?}", stats.holdout_mse);
    }
    assert!(stats.elites.windows(2).all(|w| stats.holdout_mse[w[0]] <= stats.holdout_mse[w[1]]));
    let mean: f64 = stats.elites.iter().map(|&i| stats.holdout_mse[i]).sum::<f64>() / 3.0;
    assert!((mean - stats.model_loss).abs() < 1e-12);

    // Fresh test points: the best member's noiseless prediction is close to the true map.
    let (obs, act, reward, next_obs) = dataset(500, &mut rng);
    let zero = Tensor::zeros([500, 3], (tch::Kind::Float, Device::Cpu));
    let (pred_next, pred_reward) = model.sample_member(stats.elites[0], &obs, &act, &zero).unwrap();
    let err = f64::try_from((pred_next - next_obs).square().mean(tch::Kind::Float)).unwrap();
    let err_r = f64::try_from((pred_reward - reward).square().mean(tch::Kind::Float)).unwrap();
    assert!(err < 1e-3 && err_r < 1e-3, "test MSE next_obs {err}, reward {err_r}");
}

/// The holdout is 20 % of the data up to 5000 rows (the MBPO code's cap), the rest is trained on.
#[test]
fn holdout_is_capped_at_5000_rows() {
    Compute::cpu(1).apply();
    let mut rng = Rng::new(12);
    let config = ModelConfig {
        ensemble_size: 2,
        elites: 1,
        hidden: 8,
        hidden_layers: 1,
        weight_decay: vec![0.0, 0.0],
        batch_size: 4096,
        max_train_epochs: 1,
        ..ModelConfig::default()
    };
    for (n, holdout) in [(1000, 200), (25_000, 5000), (40_000, 5000)] {
        let mut model = TransitionModel::new(2, 1, &config, &mut rng, Device::Cpu).unwrap();
        let (obs, act, reward, next_obs) = dataset(n, &mut rng);
        let data = TrainingData { obs: &obs, act: &act, reward: &reward, next_obs: &next_obs };
        let stats = Trainer::from_config(&config).train(&mut model, &data, &mut rng).unwrap();
        assert_eq!((stats.holdout_samples, stats.train_samples), (holdout, n - holdout));
    }
}
