//! Property tests: round trips, and no decoder panics on any input.

mod samples;

use autombpo_proto::codec::{decode_with_limit, KINDS};
use autombpo_proto::*;
use proptest::collection::vec;
use proptest::prelude::*;

fn f32s() -> impl Strategy<Value = F32s> {
    vec(any::<f32>().prop_filter("NaN never equals itself", |x| !x.is_nan()), 0..40).prop_map(F32s)
}

fn error_code() -> impl Strategy<Value = ErrorCode> {
    prop_oneof![
        Just(ErrorCode::Malformed),
        Just(ErrorCode::BadAction),
        Just(ErrorCode::Full),
        Just(ErrorCode::NeedsReset),
        Just(ErrorCode::Unavailable),
    ]
}

fn step_reply() -> impl Strategy<Value = EnvStepReply> {
    (any::<u64>(), f32s(), any::<f32>().prop_filter("finite", |x| x.is_finite()), any::<bool>(), any::<bool>())
        .prop_map(|(handle, obs, reward, terminated, truncated)| EnvStepReply {
            handle,
            obs,
            reward,
            terminated,
            truncated,
        })
}

fn action() -> impl Strategy<Value = ControllerAction> {
    vec((0u32..3, -10.0f32..0.0), 1..4).prop_map(|heads| ControllerAction {
        logps: heads.iter().map(|h| h.1).collect(),
        heads: heads.into_iter().map(|h| h.0).collect(),
    })
}

fn hyper_step() -> impl Strategy<Value = HyperStep> {
    (any::<u32>(), any::<u64>(), vec(f32s(), 1..4), vec(action(), 1..4), any::<bool>(), any::<u64>(), -5.0f32..5.0)
        .prop_map(|(epoch, env_steps, states, actions, answered, policy_version, reward)| HyperStep {
            epoch,
            env_steps,
            states,
            actions,
            answered,
            policy_version,
            reward,
            knobs: Knobs::with(&[(Knob::Ratio, 0.05), (Knob::Policy, 10.0), (Knob::Rollout, 1.0)]),
            model_trained: answered,
        })
}

fn round_trip<M: Message + PartialEq + std::fmt::Debug>(message: &M) {
    let frame = encode(message);
    assert_eq!(&decode::<M>(&frame).unwrap(), message);
    for cut in 0..frame.len() {
        assert!(decode::<M>(&frame[..cut]).is_err(), "{} decoded from {cut} of {} bytes", M::NAME, frame.len());
    }
}

proptest! {
    #[test]
    fn step_messages_round_trip(handle in any::<u64>(), action in f32s(), reply in step_reply()) {
        round_trip(&EnvStepRequest { handle, action: action.clone() });
        round_trip(&reply);
        round_trip(&EnvStepManyRequest { steps: vec![EnvStepRequest { handle, action }] });
        round_trip(&EnvStepManyReply { results: vec![StepResult::Ok(reply)] });
    }

    #[test]
    fn env_control_messages_round_trip(
        handle in any::<u64>(), name in "[A-Za-z0-9-]{0,24}", seed in proptest::option::of(any::<u64>()),
        obs in f32s(), dims in (any::<u32>(), any::<u32>(), any::<u32>()), code in error_code(), message in ".{0,40}",
    ) {
        round_trip(&EnvMakeRequest { client: name.clone(), env: name.clone(), seed });
        round_trip(&EnvMakeReply {
            handle, env: name.clone(), obs_dim: dims.0, act_dim: dims.1,
            act_low: obs.clone(), act_high: obs.clone(), max_episode_steps: dims.2,
        });
        round_trip(&EnvResetRequest { handle, seed });
        round_trip(&EnvResetReply { handle, obs });
        round_trip(&EnvCloseRequest { handle });
        round_trip(&EnvCloseReply { handle });
        round_trip(&EnvStatusRequest {});
        round_trip(&EnvStatusReply { server: name, envs_open: dims.0, max_envs: dims.1, steps_network: u64::from(dims.0), steps_local: u64::MAX });
        round_trip(&ErrorReply { code, message });
    }

    #[test]
    fn learner_messages_round_trip(
        worker in "[a-z0-9-]{1,16}", slot in any::<u32>(), episode in any::<u64>(), attempt in any::<u64>(),
        states in vec(f32s(), 0..4), actions in vec(action(), 0..4), steps in vec(hyper_step(), 0..6),
        returns in f32s(), seed in any::<u64>(), epsilon in 0.0f32..1.0,
    ) {
        round_trip(&AssignRequest { worker: worker.clone(), slot });
        round_trip(&AssignReply::Wait { retry_after_ms: slot });
        round_trip(&AssignReply::Finished);
        round_trip(&AssignReply::Assigned(Box::new(Assignment {
            run: worker.clone(), episode, attempt, mode: RunMode::Fixed, seed, epsilon, n_epochs: slot,
            config: RunConfig::preset("paper-hopperbullet").unwrap(), baseline: returns.clone(),
        })));
        round_trip(&ActRequest { episode, attempt, hyper_step: slot, states });
        round_trip(&ActReply { actions, policy_version: attempt });
        round_trip(&SubmitRequest { trajectory: Trajectory {
            run: worker.clone(), episode, attempt, worker: worker.clone(), mode: RunMode::Train, env: "Hopper".into(), seed,
            complete: slot % 2 == 0, steps, epoch_returns: returns.clone(), env_failovers: slot, model_errors: returns,
        }});
        round_trip(&SubmitAck { episode, attempt, status: SubmitStatus::Stale });
        round_trip(&FailureReport {
            episode, attempt, worker: worker.clone(), slot, fatal: slot % 2 == 1, message: worker,
        });
        round_trip(&FailureAck { episode, attempt, alike: slot, run_stopped: slot % 2 == 0 });
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in vec(any::<u8>(), 0..512)) {
        decode_everything(&bytes);
    }

    #[test]
    fn corrupted_frames_never_panic(index in any::<prop::sample::Index>(), flips in vec((any::<prop::sample::Index>(), any::<u8>()), 1..8)) {
        let all = samples::all();
        let mut frame = all[index.index(all.len())].frame.clone();
        for (at, byte) in flips {
            let i = at.index(frame.len());
            frame[i] = byte;
        }
        decode_everything(&frame);
    }
}

/// Runs every decoder on `bytes`: each must return, Ok or Err.
fn decode_everything(bytes: &[u8]) {
    let _ = decode::<ErrorReply>(bytes);
    let _ = decode::<AssignRequest>(bytes);
    let _ = decode::<AssignReply>(bytes);
    let _ = decode::<ActRequest>(bytes);
    let _ = decode::<ActReply>(bytes);
    let _ = decode::<SubmitRequest>(bytes);
    let _ = decode::<SubmitAck>(bytes);
    let _ = decode::<FailureReport>(bytes);
    let _ = decode::<FailureAck>(bytes);
    let _ = decode::<EnvMakeRequest>(bytes);
    let _ = decode::<EnvMakeReply>(bytes);
    let _ = decode::<EnvResetRequest>(bytes);
    let _ = decode::<EnvResetReply>(bytes);
    let _ = decode::<EnvStepRequest>(bytes);
    let _ = decode::<EnvStepReply>(bytes);
    let _ = decode::<EnvStepManyRequest>(bytes);
    let _ = decode::<EnvStepManyReply>(bytes);
    let _ = decode::<EnvCloseRequest>(bytes);
    let _ = decode::<EnvCloseReply>(bytes);
    let _ = decode::<EnvStatusRequest>(bytes);
    let _ = decode::<EnvStatusReply>(bytes);
    let _ = decode_reply::<EnvStepReply>(bytes);
    let _ = decode::<PbtReport>(bytes);
    let _ = decode::<PbtReply>(bytes);
    let _ = decode::<SnapshotRequest>(bytes);
    let _ = decode::<SnapshotReply>(bytes);
}

/// Each family's frames: every truncation, garbage tail, wrong version and
/// oversized frame is a typed error.
#[test]
fn every_family_refuses_truncated_oversized_and_garbage_frames() {
    for s in samples::all() {
        for cut in 0..s.frame.len() {
            assert!((s.reencode)(&s.frame[..cut]).is_err(), "{}: truncated to {cut} decoded", s.name);
        }
        let mut tail = s.frame.clone();
        tail.extend_from_slice(&[0xde, 0xad]);
        assert!(matches!((s.reencode)(&tail), Err(DecodeError::Malformed { .. })), "{}: trailing garbage", s.name);
        let mut version = s.frame.clone();
        version[0] = s.frame[0].wrapping_add(1);
        assert!(matches!((s.reencode)(&version), Err(DecodeError::VersionMismatch { .. })), "{}", s.name);
        assert!(matches!(decode_with_limit::<ErrorReply>(&s.frame, 3), Err(DecodeError::TooLarge { .. })));
    }
    assert_eq!(KINDS.len(), 25);
}
