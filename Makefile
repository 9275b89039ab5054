# The two commands of the README: `make demo` and `make test`.
SHELL := /bin/bash
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
VENV := $(ROOT)/.venv
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(VENV)/bin:$(PATH)

.PHONY: setup demo test test-rust test-python lint test-cluster bench bench-learning study study-eval study-check

setup:
	@scripts/setup.sh

demo: setup
	@scripts/demo.sh

# Every test binary runs even when one fails; the failures are listed together at the end.
test: setup lint
	@scripts/test.sh

# The import check (no circles between source files, no crate using one filed above it) takes
# about a second.
lint:
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --quiet -- -D warnings
	python3 scripts/check_imports.py

test-rust:
	cargo test --workspace --no-fail-fast

test-python:
	cd py-env-server && $(VENV)/bin/python -m pytest -q tests ../scripts/tests ../py-study/tests

# The Slurm recipe on a one-node Slurm of this machine (installs slurm-wlm and munge; root).
test-cluster: setup
	@scripts/test_cluster.sh

bench: setup
	@scripts/bench.sh

# Long (hours) and resumable: plain MBPO against the published learning curves.
bench-learning: setup
	@scripts/bench_learning.sh

# The study (docs/study/README.md) is a Snakemake workflow (workflow/Snakefile): what is committed
# is skipped, what is missing runs, an interrupted unit resumes. STUDY_CORES: the cores its
# units share (default: the machine's); STUDY_ARGS: more of snakemake's options.
STUDY_CORES ?= $(shell nproc)
SNAKEMAKE = $(VENV)/bin/snakemake -s workflow/Snakefile --cores $(STUDY_CORES) $(STUDY_ARGS)

# Hours, resumable: does the trained controller beat MBPO's schedule on the study problem?
# (docs/study/PROTOCOL.md)
study: setup
	cargo build --release --quiet -p autombpo-learner -p autombpo-worker
	$(SNAKEMAKE)

# The shipped controllers (docs/study/protocol-1/) on the protocol's seeds again, checked bit for
# bit against the committed results; no training. STUDY_TARGETS: some chunks' verdict files only.
study-eval: setup
	cargo build --release --quiet -p autombpo-learner -p autombpo-worker
	$(SNAKEMAKE) --forcerun reeval_chunk -- $(or $(STUDY_TARGETS),reeval)

# The whole workflow at smoke scale into target/study-check (workflow/check.yaml), then its
# chunks evaluated again, bit for bit: run it after changing workflow/ or py-study/. Not the
# protocol.
study-check: setup
	cargo build --release --quiet -p autombpo-learner -p autombpo-worker
	rm -rf target/study-check
	$(SNAKEMAKE) --configfile workflow/check.yaml
	$(SNAKEMAKE) --configfile workflow/check.yaml -- reeval
