//! The policy thread: it owns the controller, batches act queries into one forward pass and
//! runs the stage updates (by the run's rule) and checkpoint saves between them.

use std::path::PathBuf;
use std::sync::mpsc;

use autombpo_proto::codec;
use autombpo_proto::*;
use tokio::sync::oneshot;
use zenoh::query::Query;

use super::wire::reply_frame;
use crate::controller::{DrawKey, HyperController, UpdateStats};
use crate::error::{Error, Result};

pub(super) enum PolicyMsg {
    Act { query: Query, request: ActRequest, epsilon: f32, draw: DrawKey },
    Learn { trajectories: Vec<Trajectory>, steps: usize, minibatch: usize, done: oneshot::Sender<Result<UpdateStats>> },
    Save { path: PathBuf, done: oneshot::Sender<Result<()>> },
}

pub(super) fn policy_loop(mut controller: HyperController, rx: mpsc::Receiver<PolicyMsg>, threads: usize) {
    // OpenMP's thread count is per calling thread: set it where the ops run.
    tch::set_num_threads(i32::try_from(threads.max(1)).unwrap_or(i32::MAX));
    while let Ok(first) = rx.recv() {
        let mut acts = Vec::new();
        let mut others = Vec::new();
        for msg in std::iter::once(first).chain(rx.try_iter()) {
            match msg {
                PolicyMsg::Act { query, request, epsilon, draw } => acts.push((query, request, epsilon, draw)),
                other => others.push(other),
            }
        }
        if !acts.is_empty() {
            answer_acts(&mut controller, acts);
        }
        for msg in others {
            match msg {
                PolicyMsg::Learn { trajectories, steps, minibatch, done } => {
                    let refs: Vec<&Trajectory> = trajectories.iter().collect();
                    let _ = done.send(controller.learn(&refs, steps, minibatch));
                }
                PolicyMsg::Save { path, done } => {
                    let _ = done.send(controller.save(&path));
                }
                PolicyMsg::Act { .. } => {}
            }
        }
    }
}

fn answer_acts(controller: &mut HyperController, acts: Vec<(Query, ActRequest, f32, DrawKey)>) {
    let states: Vec<Vec<Vec<f32>>> =
        acts.iter().map(|(_, r, _, _)| r.states.iter().map(|s| s.0.clone()).collect()).collect();
    let epsilon: Vec<f32> = acts.iter().map(|(_, _, e, _)| *e).collect();
    let draws: Vec<DrawKey> = acts.iter().map(|(_, _, _, d)| *d).collect();
    match controller.act_batch(&states, &epsilon, &draws) {
        Ok(actions) => {
            for ((query, _, _, _), actions) in acts.into_iter().zip(actions) {
                let reply = ActReply { actions, policy_version: controller.version() };
                reply_frame(&query, codec::encode(&reply));
            }
        }
        Err(_) => {
            // One bad state must not fail the others: answer one by one.
            for (query, request, epsilon, draw) in acts {
                let states = vec![request.states.iter().map(|s| s.0.clone()).collect()];
                let frame = match controller.act_batch(&states, &[epsilon], &[draw]) {
                    Ok(mut actions) => codec::encode(&ActReply {
                        actions: actions.pop().unwrap_or_default(),
                        policy_version: controller.version(),
                    }),
                    Err(e) => codec::encode(&ErrorReply { code: ErrorCode::InvalidArgument, message: e.to_string() }),
                };
                reply_frame(&query, frame);
            }
        }
    }
}

/// Asks the policy thread behind `policy` for what `make` builds, and waits for its answer.
pub(super) async fn call_policy<T>(
    policy: &mpsc::Sender<PolicyMsg>,
    make: impl FnOnce(oneshot::Sender<Result<T>>) -> PolicyMsg,
) -> Result<T> {
    let (tx, rx) = oneshot::channel();
    policy.send(make(tx)).map_err(|_| Error::Usage("policy thread is gone".into()))?;
    rx.await.map_err(|_| Error::Usage("policy thread dropped a request".into()))?
}
