# make study: the protocols at their scale, run dirs and logs under `out` (not committed),
# results into `study` (committed). Paths are relative to the repository root.
study: docs/study
out: study-results
preset: study-pendulum
bin: target/release
# Worker slots a unit, each on one libtorch thread (a run's returns are then the same bits on
# any number of slots).
slots: 2
protocols: [workflow/protocols/protocol-1.yaml, workflow/protocols/protocol-2.yaml]
# Headroom first: fixed schedules on the preset's first seeds (docs/study/grid.md).
grid: {seeds: 3, real_ratio: [0.05, 0.5], policy_updates: [1, 5, 20], model_train_every: [25, 100]}
