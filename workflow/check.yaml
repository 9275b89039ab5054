# make study-check: the whole workflow at smoke scale into target/study-check (over
# workflow/study.yaml): preset smoke, one chunk of 8 seeds an arm, no grid; the record and the
# protocols' config hashes are written for the smoke preset. A check of the workflow, its
# numbers mean nothing.
study: target/study-check/study
out: target/study-check/study-results
preset: smoke
max_seeds: 8
grid: null
check: true
