//! Plain MBPO (fixed schedule) learns Pendulum swing-up.

mod common;

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use autombpo_worker::mbpo::{driver, Agent, Compute, LocalEnvSet};
use autombpo_worker::schedulers::fixed::FixedScheduler;
use common::{pendulum_config, Pendulum};

/// Plain MBPO (β 0.5, G 10, k 1, model trained every 200 steps with patience 20, rollouts of
/// 1000 states every 50 steps; SAC 64×64, ensemble 5×2×64) on the Rust Pendulum-v1: 400
/// exploration steps + 12 epochs of 200 steps = 2800 real steps, one libtorch thread.
///
/// Bound: the mean evaluation return of the last three epochs is at least −400 (a random policy
/// scores about −1200 to −1600; a swing-up policy −100 to −200). Measured with seed 1: −130
/// (last epochs −179, −94, −119), about 60 s on the 2-core machine; seeds 2 and 3 gave −172 and
/// −210.
#[test]
fn mbpo_learns_pendulum() {
    let config = pendulum_config();
    let epochs = 12;
    let mut agent = Agent::new(&config, 3, 1, "Pendulum-v1", Compute::cpu(1), 1).unwrap();
    let mut env = Pendulum::new();
    let mut eval = LocalEnvSet::new((0..4).map(|_| Pendulum::new()).collect()).unwrap();
    let mut scheduler = FixedScheduler::new(&config.mbpo);
    let start = Instant::now();
    let summary =
        driver::run(&mut agent, &mut env, &mut eval, &mut scheduler, epochs, &AtomicBool::new(false)).unwrap();
    let returns: Vec<f64> = summary.epochs.iter().map(|e| e.eval_return).collect();
    eprintln!("eval returns {returns:?} in {:.1} s", start.elapsed().as_secs_f64());
    assert!(summary.complete);
    assert_eq!(summary.env_steps, 400 + 12 * 200);
    let last3 = returns[returns.len() - 3..].iter().sum::<f64>() / 3.0;
    assert!(last3 >= -400.0, "mean return of the last three epochs {last3:.1}: {returns:?}");
}
