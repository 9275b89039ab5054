# The study's workflow on Slurm (snakemake --profile workflow/profiles/slurm): each unit a Slurm
# job of its rule's threads and runtime, its log under .snakemake/slurm_logs/RULE/WILDCARDS/.
executor: slurm
# The throttle: units queued or running at once.
jobs: 16
# Job states from squeue, not sacct: a cluster without an accounting database (the test cluster
# keeps none) answers sacct with nothing. squeue forgets a job MinJobAge seconds after it ended
# (the test cluster's is 3600), far beyond the status checks' interval here.
slurm-status-command: squeue
slurm-no-account: true
slurm-init-seconds-before-status-checks: 5
seconds-between-status-checks: 5
# A unit's learner listens on its node's loopback without credentials, as `make study`'s do:
# whole nodes, so that no other user's process shares that loopback.
default-resources:
  slurm_extra: "'--exclusive'"
# A failed or timed-out unit is retried once, resuming from its run dir; the others go on.
retries: 1
keep-going: true
