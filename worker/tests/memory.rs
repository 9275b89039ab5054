//! Peak memory of a paper-hopper-sized MBPO instance with a full model pool at k = 15.
//!
//! `cargo test --release -p autombpo-worker --test memory -- --ignored --nocapture` (`make bench`
//! runs it and puts its JSON line in BENCHMARKS.md)

use std::time::Instant;

use autombpo_proto::config::RunConfig;
use autombpo_proto::usage::Usage;
use autombpo_worker::mbpo::agent::pool_capacity;
use autombpo_worker::mbpo::rng::Rng;
use autombpo_worker::mbpo::{Agent, Compute};

fn peak_rss_mib() -> f64 {
    Usage::of_self().map_or(f64::NAN, |u| u.peak_rss_mib)
}

/// paper-hopper config and shapes (obs 11, act 3, 55 000 real transitions = a 50-epoch run,
/// ensemble 7×4×200, SAC 256×256, 8 rollouts of 50 000 states at k = 15 = one epoch, the pool's
/// whole 6 000 000 capacity), then a value-loss evaluation on 100 000 samples, the policy shift
/// and SAC updates. The env name selects a never-terminating function so that every rollout
/// runs all 15 steps and the pool really fills. Target: peak RSS below 2 GiB.
#[test]
#[ignore = "minutes of compute: run explicitly"]
fn paper_hopper_peak_rss_with_a_full_pool() {
    let mut config = RunConfig::preset("paper-hopper").unwrap();
    config.model.max_train_epochs = 2;
    let start = Instant::now();
    let mut agent = Agent::new(&config, 11, 3, "HalfCheetah-v5", Compute::cpu(1), 0).unwrap();
    let mut rng = Rng::new(1);
    for _ in 0..55_000 {
        let obs = rng.normal(11);
        let next: Vec<f32> = obs.iter().zip(rng.normal(11)).map(|(o, n)| o + 0.05 * n).collect();
        let (act, logp) = agent.random_action();
        agent.store(&obs, &act, rng.normal(1)[0], &next, false, logp).unwrap();
    }
    let rss_data = peak_rss_mib();
    agent.train_model().unwrap();
    let rss_train = peak_rss_mib();
    let mut transitions = 0;
    for _ in 0..8 {
        transitions += agent.rollout(15).unwrap().transitions;
    }
    assert_eq!(agent.model_pool().capacity(), pool_capacity(&config, 15));
    let rss_pool = peak_rss_mib();
    let value_loss = agent.value_loss(0.05).unwrap();
    let shift = agent.policy_shift().unwrap();
    for _ in 0..20 {
        agent.update_policy(0.05).unwrap();
    }
    let peak = peak_rss_mib();
    eprintln!(
        "pool {} / {} transitions ({transitions} written); value loss {value_loss:.3}, policy shift {shift:.3}; \
         peak RSS: after data {rss_data:.0} MiB, after training {rss_train:.0} MiB, full pool {rss_pool:.0} MiB, \
         final {peak:.0} MiB; {:.0} s",
        agent.model_pool().len(),
        agent.model_pool().capacity(),
        start.elapsed().as_secs_f64()
    );
    // The line `make bench` puts in BENCHMARKS.md.
    println!(
        "{{\"figure\": \"peak_rss_full_pool\", \"peak_mib\": {peak:.0}, \"after_data_mib\": {rss_data:.0}, \
         \"after_training_mib\": {rss_train:.0}, \"full_pool_mib\": {rss_pool:.0}, \"pool_transitions\": {}, \
         \"seconds\": {:.0}}}",
        agent.model_pool().capacity(),
        start.elapsed().as_secs_f64()
    );
    assert_eq!(agent.model_pool().len(), agent.model_pool().capacity());
    assert!(peak < 2048.0, "peak RSS {peak:.0} MiB");
}
