//! The controllers' networks: one tanh MLP per head, initialised as the authors' `controller.py`.

use autombpo_proto::config::{Algorithm, ControllerInit, HyperConfig, LearnerConfig};
use tch::nn;

/// One controller's heads (and optional value baseline), one network per knob.
pub(crate) struct ControllerNet {
    pub(crate) heads: Vec<nn::Sequential>,
    pub(crate) n_actions: Vec<i64>,
    pub(crate) value: Option<nn::Sequential>,
}

/// One network per head of every controller (their outputs are logits for PPO, action
/// values for RoR).
pub(crate) fn build_nets(vs: &nn::VarStore, hyper: &HyperConfig, learner: &LearnerConfig) -> Vec<ControllerNet> {
    hyper
        .controllers
        .iter()
        .enumerate()
        .map(|(c, knobs)| {
            let root = vs.root() / format!("controller{c}");
            let state_dim = hyper.state_dim(c) as i64;
            ControllerNet {
                heads: knobs
                    .iter()
                    .map(|knob| mlp(&root / knob.name(), state_dim, knob.n_actions() as i64, learner))
                    .collect(),
                n_actions: knobs.iter().map(|k| k.n_actions() as i64).collect(),
                value: (learner.value_baseline && learner.algorithm == Algorithm::Ppo)
                    .then(|| mlp(&root / "value", state_dim, 1, learner)),
            }
        })
        .collect()
}

fn mlp(path: nn::Path, input: i64, output: i64, learner: &LearnerConfig) -> nn::Sequential {
    let hidden = learner.hidden as i64;
    nn::seq().add(linear(&path / "hidden", input, hidden, learner)).add_fn(|x| x.tanh()).add(linear(
        &path / "out",
        hidden,
        output,
        learner,
    ))
}

/// A dense layer initialised as the authors' `controller.py` does on this env.
fn linear(path: nn::Path, input: i64, output: i64, learner: &LearnerConfig) -> nn::Linear {
    let ws_init = match learner.init {
        ControllerInit::Normal => nn::Init::Randn { mean: 0.0, stdev: learner.init_std as f64 },
        ControllerInit::GlorotUniform => {
            let bound = (6.0 / (input + output) as f64).sqrt();
            nn::Init::Uniform { lo: -bound, up: bound }
        }
    };
    nn::linear(path, input, output, nn::LinearConfig { ws_init, bs_init: Some(nn::Init::Const(0.0)), bias: true })
}

#[cfg(test)]
mod tests {
    use crate::controller::HyperController;
    use autombpo_proto::RunConfig;

    #[test]
    fn layers_are_initialised_as_the_authors_per_env() {
        let std_of = |preset: &str, name: &str| {
            let config = RunConfig::preset(preset).unwrap();
            let controller = HyperController::new(&config.hyper, &config.learner, 2).unwrap();
            let vars = controller.networks.vs.variables();
            let w = &vars[name];
            (
                w.std(true).double_value(&[]),
                w.abs().max().double_value(&[]),
                vars[&name.replace("weight", "bias")].abs().max().double_value(&[]),
            )
        };
        // Hopper: N(0, 0.04) on both layers.
        for name in ["controller0.ratio.hidden.weight", "controller0.ratio.out.weight"] {
            let (std, _, bias) = std_of("paper-hopper", name);
            assert!((std - 0.04).abs() < 0.006, "{name}: std {std}");
            assert_eq!(bias, 0.0);
        }
        // Ant: Glorot-uniform, bound sqrt(6 / (6 + 256)) on the hidden layer.
        let (std, max, bias) = std_of("paper-ant", "controller0.ratio.hidden.weight");
        let bound = (6.0f64 / 262.0).sqrt();
        assert!(max <= bound && max > 0.9 * bound, "max {max} vs bound {bound}");
        assert!((std - bound / 3f64.sqrt()).abs() < 0.01, "std {std}");
        assert_eq!(bias, 0.0);
    }
}
