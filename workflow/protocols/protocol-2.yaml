# Protocol 2 (docs/study/PROTOCOL-2.md): protocol 1's trained controllers acting by argmax and
# by sampling, the best fixed schedule and MBPO's, on the fresh seeds 5000-5015 in chunks of 8.
name: protocol-2
report: protocol2
runs: p2
chunk: 8
arms:
  argmax-s1: {seeds: [5000, 16], controller: protocol-1/train-s1/best, act: argmax}
  sample-s1: {seeds: [5000, 16], controller: protocol-1/train-s1/best, act: sample}
  argmax-s2: {seeds: [5000, 16], controller: protocol-1/train-s2/best, act: argmax}
  sample-s2: {seeds: [5000, 16], controller: protocol-1/train-s2/best, act: sample}
  argmax-s3: {seeds: [5000, 16], controller: protocol-1/train-s3/best, act: argmax}
  sample-s3: {seeds: [5000, 16], controller: protocol-1/train-s3/best, act: sample}
  best-fixed: {seeds: [5000, 16], set: [mbpo.fixed_model_train_every=25]}
  mbpo: {seeds: [5000, 16]}
reeval: [sample-s1, sample-s2, sample-s3]
tables: {machines: "{unit}", durations: "p2-{name}"}
