# make study: the protocols at their scale, run dirs and logs under `out` (not committed),
# results into `study` (committed). Paths are relative to the repository root.
study: docs/study
out: study-results
preset: study-pendulum
bin: target/release
# Worker slots a unit, each on one libtorch thread (a run's returns are then the same bits on
# any number of slots).
slots: 2
# Minutes a unit may take on Slurm (a training run of 100 hyper-episodes takes 2-3.5 h on 2 slots).
runtime: {record: 240, train: 720, chunk: 180}
protocols: [workflow/protocols/protocol-1.yaml, workflow/protocols/protocol-2.yaml, workflow/protocols/protocol-3.yaml]
# Headroom first: fixed schedules on the preset's first seeds (docs/study/grid.md).
grid: {seeds: 3, real_ratio: [0.05, 0.5], policy_updates: [1, 5, 20], model_train_every: [25, 100]}
