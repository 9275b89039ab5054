//! PPO's objective on its own (Lai et al. 2021, §4.1; Schulman et al. 2017, §3): the advantage
//! of a hyper-step's action and the clipped surrogate, free of the controller that uses them.

use tch::Tensor;

/// Each hyper-step's undiscounted return-to-go, Σ_{t' ≥ t} r_t', the advantage of its action
/// (the authors' PPO on hyper-episodes, no discount and no learned baseline by default).
pub fn returns_to_go(rewards: &[f32]) -> Vec<f32> {
    let mut to_go = 0.0f32;
    let mut returns: Vec<f32> = rewards
        .iter()
        .rev()
        .map(|r| {
            to_go += r;
            to_go
        })
        .collect();
    returns.reverse();
    returns
}

/// PPO's clipped surrogate per element: min(r·A, clip(r, 1 ± ε)·A), r = exp(new − old); with
/// `[n, heads]` log-probs and an `[n, 1]` advantage, one term per head (`controller.py`).
pub fn clipped_surrogate(new_logp: &Tensor, old_logp: &Tensor, advantage: &Tensor, clip: f64) -> Tensor {
    let ratio = (new_logp - old_logp).exp();
    let unclipped = &ratio * advantage;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantage;
    unclipped.minimum(&clipped)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn returns_to_go_sum_every_later_reward_undiscounted() {
        // An epoch term of 1.0 on the last hyper-step, ±0.05 model decisions before it.
        let got = returns_to_go(&[0.05, -0.05, 1.05]);
        let want = [1.05, 1.0, 1.05];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        assert!(returns_to_go(&[]).is_empty());
    }

    #[test]
    fn clipped_objective_and_gradient_match_hand_values() {
        // ratios e^0.1 ≈ 1.105 (inside the clip), e^0.5 ≈ 1.649 and e^-0.5 ≈ 0.607 (outside).
        let new = Tensor::from_slice(&[0.1f32, 0.5, -0.5, 0.5]).set_requires_grad(true);
        let old = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0]);
        let adv = Tensor::from_slice(&[2.0f32, 1.0, 1.0, -1.0]);
        let surrogate = clipped_surrogate(&new, &old, &adv, 0.2);
        let values: Vec<f32> = Vec::try_from(&surrogate).unwrap();
        let r0 = 0.1f32.exp();
        let expected = [2.0 * r0, 1.2, (-0.5f32).exp(), -(0.5f32).exp()];
        for (v, e) in values.iter().zip(expected) {
            assert!((v - e).abs() < 1e-5, "{values:?} vs {expected:?}");
        }
        surrogate.sum(Kind::Float).backward();
        let grad: Vec<f32> = Vec::try_from(new.grad()).unwrap();
        // d/dnew of r·A is r·A where the unclipped term is the min; zero where the clipped one is.
        let expected_grad = [2.0 * r0, 0.0, (-0.5f32).exp(), -(0.5f32).exp()];
        for (g, e) in grad.iter().zip(expected_grad) {
            assert!((g - e).abs() < 1e-5, "{grad:?} vs {expected_grad:?}");
        }
    }
}
