# Protocol 1 (docs/study/PROTOCOL.md, frozen at commit bad01fc) as the workflow runs it: every
# arm on the evaluation seeds 3000-3031 in chunks of 8, the long-horizon arms on 4000-4015.
# Arms run in this order where the cores allow: the primary test's arms first.
name: protocol-1
report: protocol1
runs: p1
chunk: 8
training:
  train-s1: {seed: 10000}
  train-s2: {seed: 20000}
  train-s3: {seed: 30000}
  train-ror: {seed: 40000, set: [learner.algorithm=ror]}
arms:
  mbpo: {seeds: [3000, 32]}
  best-fixed: {seeds: [3000, 32], set: [mbpo.fixed_model_train_every=25]}
  autombpo-s1: {seeds: [3000, 32], controller: protocol-1/train-s1/best}
  autombpo-s2: {seeds: [3000, 32], controller: protocol-1/train-s2/best}
  autombpo-s3: {seeds: [3000, 32], controller: protocol-1/train-s3/best}
  untrained-s1: {seeds: [3000, 32], controller: protocol-1/train-s1/initial}
  untrained-s2: {seeds: [3000, 32], controller: protocol-1/train-s2/initial}
  untrained-s3: {seeds: [3000, 32], controller: protocol-1/train-s3/initial}
  ror: {seeds: [3000, 32], controller: protocol-1/train-ror/best}
  long-mbpo: {seeds: [4000, 16], set: [mbpo.n_epochs=12]}
  long-best-fixed: {seeds: [4000, 16], set: [mbpo.n_epochs=12, mbpo.fixed_model_train_every=25]}
  long-autombpo-s1: {seeds: [4000, 16], controller: protocol-1/train-s1/best, set: [mbpo.eval_epochs=12]}
  long-autombpo-s2: {seeds: [4000, 16], controller: protocol-1/train-s2/best, set: [mbpo.eval_epochs=12]}
  long-autombpo-s3: {seeds: [4000, 16], controller: protocol-1/train-s3/best, set: [mbpo.eval_epochs=12]}
  pbt: {seeds: [3000, 32], population: 8}
# make study-eval: the shipped controllers on their seeds again.
reeval: [autombpo-s1, autombpo-s2, autombpo-s3]
# A unit's name in machines.tsv ({unit}: ARM/cK or the training run) and durations.tsv ({name}:
# its arm or training run).
tables: {machines: "{unit}", durations: "{name}"}
