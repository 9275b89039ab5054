//! Model training as MBPO does it (Janner et al. 2019, appendix C; `BNN.train` of the MBPO code):
//! on all real data with a random holdout split of at most 5000 rows, the normaliser fitted on
//! the training split, each member on its own bootstrap of the training split reshuffled every
//! epoch, minibatches over the whole split; after each epoch the holdout MSE of every member, a
//! member's weights kept when it improves by more than 1% relative, training stopped once more
//! than `patience` epochs in a row improved no member (the MBPO code's `epochs_since_update >
//! max_epochs_since_update`; or at the epoch cap); at the end each member gets its best weights
//! back and the elites are the members with the lowest holdout MSE.

use std::time::Instant;

use autombpo_proto::config::ModelConfig;
use tch::Tensor;

use super::error::{Error, Result};
use super::model::TransitionModel;
use super::rng::Rng;

/// Minimum relative holdout improvement that counts (MBPO: 1%).
const IMPROVEMENT: f64 = 0.01;
/// Most holdout rows: the MBPO code holds out `min(ratio·N, 5000)`, so past 25 000 real
/// transitions everything else is trained on.
const MAX_HOLDOUT: usize = 5000;
/// Rows per holdout evaluation chunk: MBPO's training batch, so the evaluation runs in the
/// training steps' workspace, whose activations (7 × 256 × 200 floats, 1.4 MB a layer) stay in
/// cache between layers. Holdout evaluation of 1000 rows took 16.5 ms at 256 rows a chunk
/// against 18.2 ms at 1024 (and 22.7 ms at 1024 through freshly allocated activations).
const EVAL_CHUNK: i64 = 256;

/// Real transitions to train on, tensors on the model's device.
#[derive(Debug)]
pub struct TrainingData<'a> {
    /// `[N, obs]`
    pub obs: &'a Tensor,
    /// `[N, act]`
    pub act: &'a Tensor,
    /// `[N, 1]`
    pub reward: &'a Tensor,
    /// `[N, obs]`
    pub next_obs: &'a Tensor,
}

/// Outcome of one model training.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainStats {
    /// Epochs run.
    pub epochs: u32,
    pub train_samples: usize,
    pub holdout_samples: usize,
    /// Holdout MSE of every member at its kept weights.
    pub holdout_mse: Vec<f64>,
    /// The elite members, best first.
    pub elites: Vec<usize>,
    /// Mean holdout MSE of the elites (the hyper-state's model loss).
    pub model_loss: f64,
    /// Mean training loss (NLL) of the last epoch.
    pub train_loss: f64,
    pub seconds: f64,
}

/// MBPO's model trainer.
#[derive(Debug, Clone, PartialEq)]
pub struct Trainer {
    pub holdout_ratio: f32,
    pub batch_size: usize,
    pub patience: u32,
    /// 0 = no cap.
    pub max_epochs: u32,
    pub elites: usize,
}

impl Trainer {
    pub fn from_config(config: &ModelConfig) -> Self {
        Trainer {
            holdout_ratio: config.holdout_ratio,
            batch_size: config.batch_size as usize,
            patience: config.patience,
            max_epochs: config.max_train_epochs,
            elites: config.elites as usize,
        }
    }

    /// Trains `model` on `data` until the holdout loss stops improving.
    pub fn train(&self, model: &mut TransitionModel, data: &TrainingData<'_>, rng: &mut Rng) -> Result<TrainStats> {
        let start = Instant::now();
        let n = data.obs.size()[0] as usize;
        if n < 2 {
            return Err(Error::NotEnoughData { what: "model training", needed: 2, have: n });
        }
        let members = model.ensemble().spec().members;
        if self.elites == 0 || self.elites > members || self.batch_size == 0 || self.patience == 0 {
            return Err(Error::invalid("model trainer", "needs 1 <= elites <= members, batch >= 1, patience >= 1"));
        }
        let device = model.device();
        let n_hold = ((n as f64 * self.holdout_ratio as f64) as usize).min(MAX_HOLDOUT).clamp(1, n - 1);
        let n_train = n - n_hold;
        let perm = rng.permutation(n, device);
        let (hold_idx, train_idx) = (perm.narrow(0, 0, n_hold as i64), perm.narrow(0, n_hold as i64, n_train as i64));
        let inputs = Tensor::cat(&[data.obs, data.act], 1);
        let targets = TransitionModel::targets(data.obs, data.reward, data.next_obs);
        let train_inputs = inputs.index_select(0, &train_idx);
        model.fit_normalizer(&train_inputs);
        let x_train = model.normalize(&train_inputs);
        let y_train = targets.index_select(0, &train_idx);
        let x_hold = model.normalize(&inputs.index_select(0, &hold_idx));
        let y_hold = targets.index_select(0, &hold_idx);

        let mut bootstrap: Vec<Vec<i64>> =
            (0..members).map(|_| (0..n_train).map(|_| rng.below(n_train) as i64).collect()).collect();
        let (in_dim, out_dim) = (x_train.size()[1], y_train.size()[1]);
        let mut snapshot = model.ensemble().snapshot();
        let mut best = vec![f64::INFINITY; members];
        let mut since_improved = 0;
        let mut epochs = 0;
        let train_loss = loop {
            for row in bootstrap.iter_mut() {
                rng.shuffle(row);
            }
            let idx = Tensor::from_slice(&bootstrap.concat()).view([members as i64, n_train as i64]).to_device(device);
            let (mut sum, mut batches) = (0.0, 0);
            let mut offset = 0;
            while offset < n_train {
                let len = self.batch_size.min(n_train - offset) as i64;
                let cols = idx.narrow(1, offset as i64, len).reshape([-1]);
                let x = x_train.index_select(0, &cols).view([members as i64, len, in_dim]);
                let y = y_train.index_select(0, &cols).view([members as i64, len, out_dim]);
                sum += model.ensemble_mut().train_step(&x, &y)?;
                batches += 1;
                offset += len as usize;
            }
            let train_loss = sum / batches as f64;
            epochs += 1;
            let mse = model.ensemble_mut().mse(&x_hold, &y_hold, EVAL_CHUNK)?;
            let mut improved = false;
            for (m, &loss) in mse.iter().enumerate() {
                if best[m].is_infinite() || (best[m] - loss) / best[m] > IMPROVEMENT {
                    best[m] = loss;
                    model.ensemble().save_member(&mut snapshot, m);
                    improved = true;
                }
            }
            since_improved = if improved { 0 } else { since_improved + 1 };
            tracing::trace!(epoch = epochs, train_loss, holdout = ?mse, "model epoch");
            if since_improved > self.patience || (self.max_epochs > 0 && epochs >= self.max_epochs) {
                break train_loss;
            }
        };
        for m in 0..members {
            model.ensemble_mut().restore_member(&snapshot, m);
        }
        let mut order: Vec<usize> = (0..members).collect();
        order.sort_by(|&a, &b| best[a].total_cmp(&best[b]));
        order.truncate(self.elites);
        model.set_elites(order.clone());
        let model_loss = model.elite_mean(&best);
        let stats = TrainStats {
            epochs,
            train_samples: n_train,
            holdout_samples: n_hold,
            holdout_mse: best,
            elites: order,
            model_loss,
            train_loss,
            seconds: start.elapsed().as_secs_f64(),
        };
        tracing::debug!(epochs, model_loss, train_loss, samples = n, seconds = stats.seconds, "model trained");
        Ok(stats)
    }
}
