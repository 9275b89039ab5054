//! The SAC update against PyTorch's fixtures, and the fused kernel against the autograd one.

use super::*;
use crate::mbpo::testutil::assert_close;
use std::collections::HashMap;

fn fixture() -> HashMap<String, Tensor> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/torch/sac.npz");
    Tensor::read_npz(path).expect("run tests/fixtures/torch/make_fixtures.py").into_iter().collect()
}

/// Loads the fixture's networks into a SAC agent of the fixture's shapes.
fn agent(f: &HashMap<String, Tensor>) -> Sac {
    let dims: Vec<i64> = Vec::try_from(&f["dims"]).unwrap();
    let (obs_dim, act_dim, hidden) = (dims[0] as usize, dims[1] as usize, dims[2] as u32);
    let hyper: Vec<f64> = Vec::try_from(&f["hyper"]).unwrap();
    let config = SacConfig {
        hidden: vec![hidden, hidden],
        lr: hyper[0],
        batch_size: 32,
        gamma: hyper[1] as f32,
        tau: hyper[2] as f32,
        target_entropy: hyper[3] as f32,
        init_alpha: 1.0,
    };
    let mut sac = Sac::new(&config, obs_dim, act_dim, &mut Rng::new(0), Device::Cpu).unwrap();
    sac.policy.assign(&f["policy"]);
    sac.critic.assign(&f["critic"]);
    sac.target = f["target"].copy();
    sac.log_alpha = f["log_alpha"].copy();
    sac
}

fn batch(f: &HashMap<String, Tensor>) -> Batch {
    Batch::from_parts(&f["obs"], &f["act"], &f["reward"], &f["next_obs"], &f["done"]).unwrap()
}

#[test]
fn losses_and_gradients_match_pytorch() {
    let f = fixture();
    let mut sac = agent(&f);
    let batch = batch(&f);
    let alpha = sac.alpha();
    let (q_losses, critic_grad) = sac.critic_grad(&batch, &f["noise_next"], alpha).unwrap();
    assert_close("q losses", &q_losses, &f["q_losses"]);
    assert_close("critic grad", &critic_grad, &f["critic_grad"]);
    let (policy_loss, logp, policy_grad) = sac.actor_grad(&batch.obs(), &f["noise"], alpha).unwrap();
    assert_close("policy loss", &policy_loss, &f["policy_loss"]);
    assert_close("log pi", &logp, &f["logp"]);
    assert_close("policy grad", &policy_grad, &f["policy_grad"]);
    sac.apply_critic(critic_grad);
    assert_close("critic after adam", sac.critic.flat(), &f["critic_after"]);
    sac.apply_actor(policy_grad);
    assert_close("policy after adam", sac.policy.flat(), &f["policy_after"]);
    let (alpha_loss, alpha_grad) = sac.alpha_step(&logp);
    assert_close("alpha loss", &alpha_loss, &f["alpha_loss"]);
    assert_close("alpha grad", &alpha_grad, &f["alpha_grad"]);
    assert_close("log alpha after adam", &sac.log_alpha, &f["log_alpha_after"]);
    sac.soft_update();
    assert_close("target after soft update", &sac.target, &f["target_after"]);
}

#[test]
fn value_loss_is_the_mean_q_loss() {
    let f = fixture();
    let sac = agent(&f);
    let batch = batch(&f);
    let mean = sac.q_loss_sum_with_noise(&batch, &f["noise_next"]).unwrap() / batch.len() as f64;
    let q_loss = f64::try_from(f["q_losses"].mean(tch::Kind::Double)).unwrap();
    assert!((mean - q_loss).abs() < 1e-5 * q_loss, "{mean} against {q_loss}");
}

#[test]
fn two_full_updates_match_pytorch() {
    let f = fixture();
    let mut sac = agent(&f);
    let batch = batch(&f);
    let first = sac.update_with_noise(&batch, &f["noise_next"], &f["noise"]).unwrap();
    assert!((first.q_loss - f64::try_from(f["q_losses"].mean(KIND)).unwrap()).abs() < 1e-5 * first.q_loss.abs());
    sac.update_with_noise(&batch, &f["noise_next2"], &f["noise2"]).unwrap();
    assert_close("policy after two updates", sac.policy.flat(), &f["policy_after2"]);
    assert_close("critic after two updates", sac.critic.flat(), &f["critic_after2"]);
    assert_close("target after two updates", &sac.target, &f["target_after2"]);
    assert_close("log alpha after two updates", &sac.log_alpha, &f["log_alpha_after2"]);
}

fn assert_near(name: &str, a: f64, b: f64) {
    assert!((a - b).abs() <= 1e-5 * b.abs().max(1e-3), "{name}: {a} against {b}");
}

#[test]
fn fused_updates_match_pytorch() {
    let f = fixture();
    let mut sac = agent(&f);
    sac.set_kernel(SacKernel::Fused).unwrap();
    let batch = batch(&f);
    let first = sac.update_fused(&batch, &f["noise_next"], &f["noise"]).unwrap();
    assert_near("q loss", first.q_loss, f64::try_from(f["q_losses"].mean(KIND)).unwrap());
    assert_near("policy loss", first.policy_loss, f64::try_from(&f["policy_loss"]).unwrap());
    assert_near("alpha loss", first.alpha_loss, f64::try_from(&f["alpha_loss"]).unwrap());
    assert_near("entropy", first.entropy, -f64::try_from(f["logp"].mean(KIND)).unwrap());
    assert_close("policy after one update", sac.policy.flat(), &f["policy_after"]);
    assert_close("critic after one update", sac.critic.flat(), &f["critic_after"]);
    assert_close("target after one update", &sac.target, &f["target_after"]);
    assert_close("log alpha after one update", &sac.log_alpha, &f["log_alpha_after"]);
    sac.update_fused(&batch, &f["noise_next2"], &f["noise2"]).unwrap();
    assert_close("policy after two updates", sac.policy.flat(), &f["policy_after2"]);
    assert_close("critic after two updates", sac.critic.flat(), &f["critic_after2"]);
    assert_close("target after two updates", &sac.target, &f["target_after2"]);
    assert_close("log alpha after two updates", &sac.log_alpha, &f["log_alpha_after2"]);
}

#[test]
fn fused_updates_follow_the_autograd_path() {
    let f = fixture();
    let (mut plain, mut fused) = (agent(&f), agent(&f));
    fused.set_kernel(SacKernel::Fused).unwrap();
    let batch = batch(&f);
    let mut rng = Rng::new(11);
    let shape = [batch.len() as i64, plain.act_dim as i64];
    for step in 0..6 {
        let (noise_next, noise) = (rng.normal_tensor(&shape, Device::Cpu), rng.normal_tensor(&shape, Device::Cpu));
        let a = plain.update_with_noise(&batch, &noise_next, &noise).unwrap();
        let b = fused.update_fused(&batch, &noise_next, &noise).unwrap();
        assert_near(&format!("q loss {step}"), b.q_loss, a.q_loss);
        assert_near(&format!("policy loss {step}"), b.policy_loss, a.policy_loss);
        assert_near(&format!("entropy {step}"), b.entropy, a.entropy);
    }
    assert_close("policy after six updates", fused.policy.flat(), plain.policy.flat());
    assert_close("critic after six updates", fused.critic.flat(), plain.critic.flat());
    assert_close("target after six updates", &fused.target, &plain.target);
    assert_close("log alpha after six updates", &fused.log_alpha, &plain.log_alpha);
}

#[test]
fn fused_updates_repeat_bit_for_bit() {
    let f = fixture();
    let batch = batch(&f);
    let run = || {
        let mut sac = agent(&f);
        sac.set_kernel(SacKernel::Fused).unwrap();
        let mut rng = Rng::new(5);
        let stats: Vec<SacStats> = (0..4).map(|_| sac.update(&batch, &mut rng).unwrap()).collect();
        (stats, sac.policy.flat().copy(), sac.critic.flat().copy(), sac.target.copy())
    };
    let (first, second) = (run(), run());
    assert_eq!(first.0, second.0);
    assert!(first.1.equal(&second.1) && first.2.equal(&second.2) && first.3.equal(&second.3));
}

#[test]
fn log_prob_scores_sampled_actions() {
    let f = fixture();
    let sac = agent(&f);
    let obs = f["obs"].shallow_clone();
    let (mean, log_std) = sac.distribution(&sac.policy.views(), &obs);
    let (act, logp) = Sac::squashed_sample(&mean.detach(), &log_std.detach(), &f["noise"]);
    // Rows whose actions are not saturated in f32 (atanh recovers the pre-tanh sample).
    let rows = act.abs().amax(1, false).lt(0.99).nonzero().reshape([-1]);
    assert!(rows.size()[0] > 5, "too few unsaturated rows");
    let scored = sac.log_prob(&obs.index_select(0, &rows), &act.index_select(0, &rows));
    assert_close("log prob of sampled actions", &scored, &logp.index_select(0, &rows));
    let det = sac.mean_actions(&obs);
    assert_close("deterministic action", &det, &mean.tanh());
}
