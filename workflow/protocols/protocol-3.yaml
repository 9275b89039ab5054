# Protocol 3 (docs/study/PROTOCOL-3.md, frozen 2026-12-24) as the workflow runs it: every arm on
# the fresh evaluation seeds 6000-6063 (PBT 6000-6015, a population a seed), each phase in
# chunks of 8 seeds × every arm of the phase, one unit on one machine (phase B: 56 runs), in the
# phases' order: a unit of an earlier phase goes first wherever one is ready.
name: protocol-3
report: protocol3
runs: p3
chunk: 8
# Every run of it on the worker's own kernels (issue 46), training and evaluation alike.
kernels: own
training:
  # Phase A: PPO seeds 4 and 5 (seeds 1-3 are protocol 1's, shipped).
  train-s4: {seed: 50000}
  train-s5: {seed: 60000}
  # Phase C: PPO seeds 1-3 again, their learner seeds on purpose, without the model-decision bonus.
  train-nobonus-s1: {seed: 10000, set: [hyper.model_decision_bonus=0]}
  train-nobonus-s2: {seed: 20000, set: [hyper.model_decision_bonus=0]}
  train-nobonus-s3: {seed: 30000, set: [hyper.model_decision_bonus=0]}
  # Phases D1 and D2: RoR runs 2-6 (run 1 is protocol 1's train-ror).
  train-r2: {seed: 40100, set: [learner.algorithm=ror]}
  train-r3: {seed: 40200, set: [learner.algorithm=ror]}
  train-r4: {seed: 40300, set: [learner.algorithm=ror]}
  train-r5: {seed: 40400, set: [learner.algorithm=ror]}
  train-r6: {seed: 40500, set: [learner.algorithm=ror]}
arms:
  mbpo: {seeds: [6000, 64]}
  best-fixed: {seeds: [6000, 64], set: [mbpo.fixed_model_train_every=25]}
  # The PPO controllers sample their actions (protocol 2's finding).
  autombpo-s1: {seeds: [6000, 64], controller: protocol-1/train-s1/best, act: sample}
  autombpo-s2: {seeds: [6000, 64], controller: protocol-1/train-s2/best, act: sample}
  autombpo-s3: {seeds: [6000, 64], controller: protocol-1/train-s3/best, act: sample}
  autombpo-s4: {seeds: [6000, 64], controller: protocol-3/train-s4/best, act: sample}
  autombpo-s5: {seeds: [6000, 64], controller: protocol-3/train-s5/best, act: sample}
  nobonus-s1: {seeds: [6000, 64], controller: protocol-3/train-nobonus-s1/best, act: sample}
  nobonus-s2: {seeds: [6000, 64], controller: protocol-3/train-nobonus-s2/best, act: sample}
  nobonus-s3: {seeds: [6000, 64], controller: protocol-3/train-nobonus-s3/best, act: sample}
  # RoR acts greedily by its rule, whatever --act.
  ror-r1: {seeds: [6000, 64], controller: protocol-1/train-ror/best}
  ror-r2: {seeds: [6000, 64], controller: protocol-3/train-r2/best}
  ror-r3: {seeds: [6000, 64], controller: protocol-3/train-r3/best}
  ror-r4: {seeds: [6000, 64], controller: protocol-3/train-r4/best}
  ror-r5: {seeds: [6000, 64], controller: protocol-3/train-r5/best}
  ror-r6: {seeds: [6000, 64], controller: protocol-3/train-r6/best}
  # A population of 10 a seed (its own result file, results/pbt/cK.json for population pK): member
  # 0 on the seed itself, member m = 1..9 on 7000 + 16 (m - 1) + K. Its rules (PROTOCOL-3.md,
  # "PBT"; the [pbt] options of f9ff674): a bottom member copies a top one's networks, buffers and
  # knobs, then re-draws them with probability 0.25 or else perturbs them; starting and re-drawn
  # knobs around MBPO's schedule. The preset's [pbt] holds the rest (10 members, truncation 0.2,
  # the ranges, k at 1, the intervals 25-200).
  pbt:
    seeds: [6000, 16]
    chunk: 1
    population: 10
    member_seeds: 7000
    set: [pbt.resample_probability=0.25, pbt.redraw_after_copy=true, pbt.perturb_probability=1.0,
          "pbt.start_real_ratio=[0.025, 0.1]", "pbt.start_policy_updates=[16, 20]",
          "pbt.start_model_train_every=[25, 50, 100]"]
# PROTOCOL-3.md's phases A, B, C, D1, E, D2, in order: the training runs each trains and the arms
# each evaluates.
phases:
  train: {training: [train-s4, train-s5]}
  primary: {arms: [mbpo, best-fixed, autombpo-s1, autombpo-s2, autombpo-s3, autombpo-s4, autombpo-s5]}
  ablation: {training: [train-nobonus-s1, train-nobonus-s2, train-nobonus-s3], arms: [nobonus-s1, nobonus-s2, nobonus-s3]}
  ror-3: {training: [train-r2, train-r3], arms: [ror-r1, ror-r2, ror-r3]}
  pbt: {arms: [pbt]}
  ror-6: {training: [train-r4, train-r5, train-r6], arms: [ror-r4, ror-r5, ror-r6]}
tables: {machines: "{unit}", durations: "{name}"}
