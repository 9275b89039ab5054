# Read by every snakemake run of workflow/Snakefile (its workflow profile).
# A unit reruns only when what it reads changed as Snakemake recorded it, never for a file's
# time: a fresh checkout's times are the checkout's, and the results are evidence.
rerun-triggers: [input]
# An interrupted unit resumes from its run dir; its result lands whole or not at all.
rerun-incomplete: true
# A failed unit does not stop the others; retried once before it counts as failed.
keep-going: true
retries: 1
