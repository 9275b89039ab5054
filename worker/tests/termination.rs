//! The Rust static termination functions agree with the real environments on recorded
//! transitions (`fixtures/transitions/<Env>.json`, written by the env server's fixture tool).

use autombpo_worker::mbpo::termination;
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    env: String,
    obs_dim: usize,
    act_dim: usize,
    transitions: Vec<Recorded>,
}

#[derive(Deserialize)]
struct Recorded {
    obs: Vec<f32>,
    act: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: bool,
}

const ENVS: &[&str] = &["Hopper", "Ant", "Humanoid", "HopperBullet", "Walker2dBullet", "HalfCheetahBullet"];

#[test]
fn termination_matches_recorded_transitions() {
    for env in ENVS {
        let path = format!("{}/tests/fixtures/transitions/{env}.json", env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        let fixture: Fixture = serde_json::from_str(&text).unwrap();
        assert_eq!(fixture.env, *env);
        let f = termination::for_env(env).unwrap();
        let terminal = fixture.transitions.iter().filter(|t| t.terminated).count();
        for (i, t) in fixture.transitions.iter().enumerate() {
            assert_eq!(
                (t.obs.len(), t.act.len(), t.next_obs.len()),
                (fixture.obs_dim, fixture.act_dim, fixture.obs_dim)
            );
            assert_eq!(f(&t.obs, &t.act, &t.next_obs), t.terminated, "{env} transition {i}: next_obs {:?}", t.next_obs);
        }
        eprintln!("{env}: {} transitions, {terminal} terminal, all agree", fixture.transitions.len());
        if *env != "HalfCheetahBullet" {
            assert!(terminal > 0, "{env}: the fixture should contain terminal transitions");
        }
    }
}
