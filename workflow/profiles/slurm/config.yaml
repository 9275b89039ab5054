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
# Run through `python -m autombpo_study.router`: every unit logs in to the study's one router
# (TLS, a password per role, the ACL), so units share nodes, each a job of its rule's threads.
# Memory a CPU: a unit of 2 slots at study-pendulum peaked at 390 MiB in all (learner 128,
# worker 185, env server 75 MiB; deploy/README.md, "The study on Slurm").
default-resources:
  mem_mb_per_cpu: 1024
# A failed or timed-out unit is retried once, resuming from its run dir; the others go on.
retries: 1
keep-going: true
